"""The one error type of the message adapters, and the reasons it carries."""

from __future__ import annotations

from enum import StrEnum, unique


@unique
class AdapterReason(StrEnum):
    """Which contract rule a message broke; set where the error is raised.

    The shell maps it to its own drop reason (``startracker_align.feed``): this package knows
    nothing of the shell.
    """

    WRONG_FRAME_ID = 'wrong_frame_id'
    """``header.frame_id`` is not the expected frame (or not a string)."""
    BAD_STAMP = 'bad_stamp'
    """``header`` / ``header.stamp`` missing, mistyped or out of range."""
    TOO_MANY_POINTS = 'too_many_points'
    """A cloud of more points than the reader's ``max_points``, refused before decoding."""
    NON_FINITE_VALUE = 'non_finite_value'
    """NaN or Inf where the contract forbids it."""
    NON_UNIT_VECTOR = 'non_unit_vector'
    """A star vector off unit norm by more than the tolerance."""
    NON_UNIT_QUATERNION = 'non_unit_quaternion'
    """A quaternion off unit norm by more than the tolerance."""
    DUPLICATE_STAR_ID = 'duplicate_star_id'
    """A non-zero ``star_id`` twice in one cloud."""
    MALFORMED = 'malformed'
    """Anything else: a missing or mistyped field, an inconsistent layout or size."""


class AdapterError(ValueError):
    """A ROS message (or the numpy data for one) does not meet the contract.

    The message names the offending field and the problem, e.g.
    ``"header.stamp.nanosec: expected an integer in [0, 999999999], got -1"``.

    Attributes:
        field: dotted path of the offending field (``"fields[x].datatype"``, ``"data"``, ...).
        problem: what was expected and what came.
        reason: the rule broken (:class:`AdapterReason`).
    """

    def __init__(self, field: str, problem: str,
                 reason: AdapterReason = AdapterReason.MALFORMED) -> None:
        super().__init__(f'{field}: {problem}')
        self.field = field
        self.problem = problem
        self.reason = reason
