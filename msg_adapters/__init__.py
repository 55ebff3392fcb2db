"""ROS message <-> numpy conversions, validating what they read (and what they write).

One module per message type, one ``x_to_numpy`` / ``numpy_to_x`` pair each; every problem is
an :class:`AdapterError` (a ``ValueError``) naming the field, what was wrong and the rule broken
(:class:`AdapterReason`, set where it is raised).

This package imports numpy and the ROS message packages only, never ``startracker_align``: its
readers return plain numpy arrays or its own records (:class:`StarArrays`), which the shell
turns into its core types.

Each output builder has a serialized twin ``..._cdr`` (same arguments, same checks, one
validator function per kind of value) that writes the message's CDR bytes from numpy directly
(:mod:`msg_adapters.cdr`), for ``Publisher.publish(bytes)``: the live node's path.
"""

from msg_adapters._common import stamp_ns_to_time, time_to_stamp_ns
from msg_adapters.diagnostics import (
    diagnostic_array_stamp_ns,
    diagnostic_array_to_dicts,
    diagnostic_status_to_dict,
    format_diagnostic_value,
    make_diagnostic_array,
    numpy_to_diagnostic_status,
)
from msg_adapters.ellipsoid import (
    attitude_covariance_cdr,
    attitude_covariance_to_numpy,
    ellipsoid_cdr,
    ellipsoid_to_numpy,
    numpy_to_attitude_covariance,
    numpy_to_ellipsoid,
    numpy_to_spd_matrix,
    spd_matrix_cdr,
    spd_matrix_to_numpy,
)
from msg_adapters.errors import AdapterError, AdapterReason
from msg_adapters.feasible_set import (
    feasible_set_cdr,
    feasible_set_to_numpy,
    numpy_to_feasible_set,
)
from msg_adapters.markers import marker_array_cdr, marker_array_to_numpy, numpy_to_marker_array
from msg_adapters.quaternion_stamped import (
    numpy_to_quaternion_stamped,
    quaternion_stamped_cdr,
    quaternion_stamped_to_numpy,
)
from msg_adapters.star_cloud import (
    StarArrays,
    pointcloud2_to_stars,
    star_cloud_stamp_ns,
    stars_to_pointcloud2,
)

__all__ = [
    'AdapterError',
    'AdapterReason',
    'StarArrays',
    'attitude_covariance_cdr',
    'attitude_covariance_to_numpy',
    'diagnostic_array_stamp_ns',
    'feasible_set_cdr',
    'feasible_set_to_numpy',
    'marker_array_cdr',
    'marker_array_to_numpy',
    'numpy_to_feasible_set',
    'numpy_to_marker_array',
    'diagnostic_array_to_dicts',
    'diagnostic_status_to_dict',
    'ellipsoid_cdr',
    'ellipsoid_to_numpy',
    'format_diagnostic_value',
    'make_diagnostic_array',
    'numpy_to_attitude_covariance',
    'numpy_to_diagnostic_status',
    'numpy_to_ellipsoid',
    'numpy_to_quaternion_stamped',
    'numpy_to_spd_matrix',
    'pointcloud2_to_stars',
    'quaternion_stamped_cdr',
    'quaternion_stamped_to_numpy',
    'spd_matrix_cdr',
    'spd_matrix_to_numpy',
    'stamp_ns_to_time',
    'star_cloud_stamp_ns',
    'stars_to_pointcloud2',
    'time_to_stamp_ns',
]
