"""Why data was dropped, and what was counted that is not a drop: the engine's two enums.

Every drop of a message, an exposure or an output is counted under one :class:`DropReason`, in
``AlignmentEngine.counters[tracker]``; the node's diagnostics turn a non-zero drop count into a
WARN. :class:`InfoCount` counts what the screening did inside a used exposure (single pairs
rejected as outliers, ellipsoid inflations): information, never a WARN, kept apart in
``AlignmentEngine.info_counts[tracker]``. Both are ``StrEnum``: a member equals its value
(``DropReason.BAD_STAMP == "bad_stamp"``), which is the name diagnostics, the offline JSON and
the state file use.
"""

from __future__ import annotations

from enum import StrEnum, unique


@unique
class DropReason(StrEnum):
    """Why a message, an exposure or an output was dropped."""

    # -- a message refused by the adapters (the feed maps the adapter's reason) --
    WRONG_FRAME_ID = "wrong_frame_id"
    """``header.frame_id`` is not the contract's (``icrf`` / the tracker's name)."""
    BAD_STAMP = "bad_stamp"
    """``header.stamp`` is not a valid time."""
    TOO_MANY_STARS = "too_many_stars"
    """More stars than ``max_stars_per_frame`` (refused before decoding)."""
    NON_FINITE_VALUE = "non_finite_value"
    """NaN or Inf where the contract forbids it."""
    NON_UNIT_VECTOR = "non_unit_vector"
    """A star vector off unit norm by more than the contract's tolerance."""
    NON_UNIT_QUATERNION = "non_unit_quaternion"
    """An attitude quaternion off unit norm by more than ``UNIT_QUAT_TOLERANCE``."""
    DUPLICATE_STAR_ID = "duplicate_star_id"
    """A non-zero ``star_id`` twice in one cloud."""
    BAD_CLOUD_LAYOUT = "bad_cloud_layout"
    """A stars cloud whose fields, sizes or types break the contract."""
    BAD_ATTITUDE = "bad_attitude"
    """An attitude message whose fields or types break the contract."""
    # -- the synchroniser --
    UNKNOWN_TRACKER = "unknown_tracker"
    """A message of a tracker that is not configured."""
    STAMP_IN_FUTURE = "stamp_in_future"
    """Stamp later than receive time + ``stamp_future_tolerance_s``."""
    STAMP_TOO_OLD = "stamp_too_old"
    """Stamp older than receive time − ``stamp_max_age_s``."""
    STAMP_REPEATED = "stamp_repeated"
    """The same stamp as the last exposure used."""
    STAMP_OUT_OF_ORDER = "stamp_out_of_order"
    """A stamp older than the last exposure used."""
    STAMP_STALE = "stamp_stale"
    """Older than the newest stamp − ``sync_timeout_s``: it can no longer be matched."""
    DUPLICATE_MESSAGE = "duplicate_message"
    """A second message of the same kind for one exposure."""
    UNMATCHED_EXPOSURE = "unmatched_exposure"
    """A complete exposure that no pair could use (no partner within the tolerance)."""
    INCOMPLETE_EXPOSURE = "incomplete_exposure"
    """An exposure of which only one of the two messages arrived."""
    # -- the estimator --
    TOO_FEW_STARS = "too_few_stars"
    """A matched exposure with no star in one of the trackers."""
    NUMERICAL_FAILURE = "numerical_failure"
    """The estimator raised a numerical error; the estimate is unchanged."""
    NO_USABLE_PAIRS = "no_usable_pairs"
    """Every star pair of the exposure was rejected."""
    STARS_REJECTED = "stars_rejected"
    """Stars screened out as a whole (misidentified) in an exposure that was used; counted per
    star."""
    ATTITUDE_NOT_FUSED = "attitude_not_fused"
    """A reference exposure whose fused attitude could not be computed (counted on the
    reference; the alignment updates are unaffected)."""
    # -- the shell --
    UNDECODABLE_MESSAGE = "undecodable_message"
    """Bytes delivered on a tracker topic that rclpy cannot deserialize as the topic's type
    (a publisher of a different or corrupt layout under the same type name)."""
    INTERNAL_ERROR = "internal_error"
    """An unexpected exception while handling one message (a bug; the node goes on)."""
    NON_FINITE_OUTPUT = "non_finite_output"
    """An estimate with a non-finite number, not published."""
    INVALID_OUTPUT = "invalid_output"
    """An estimate the output adapters refused, not published."""


@unique
class InfoCount(StrEnum):
    """What the screening of a used exposure counted: information, not a drop."""

    PAIRS_REJECTED = "pairs_rejected"
    """Star pairs rejected one by one as inconsistent (outliers) in exposures that were used."""
    ELLIPSOID_INFLATIONS = "ellipsoid_inflations"
    """Inflations of an ellipsoid found inconsistent with the data."""
