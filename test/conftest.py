"""Test-session environment shared by the whole suite.

* ``AMENT_PREFIX_PATH`` includes the interpreter's prefix (the venv), where the ROS wheels and
  our own install put ``share/ament_index``; set in ``os.environ`` so subprocesses inherit it.
* ``ROS_AUTOMATIC_DISCOVERY_RANGE`` defaults to ``LOCALHOST`` and ``ROS_DOMAIN_ID`` to a random
  id in 1..100 (``make test`` picks one per run); tests that start several ROS processes ask for
  their own id with the ``ros_domain_id`` / ``private_ros_env`` fixtures (ids 101..232, handed
  out in turn from a random start, so no two of the first 132 such tests share one;
  ``STARTRACKER_ALIGN_TEST_DOMAINS=first-last`` sets another range).
* ``ROS_PYTHON_CHECK_FIELDS=1``: rclpy message classes check every field's type on assignment
  (off by default in Jazzy), so a wrongly typed message fails where it is built, not at publish.
* Hypothesis keeps no example database, and its other caches live in the system temp
  directory, not in the work tree; it has no deadline (the machine is shared; timing is never
  asserted); under ``CI`` it is derandomized so a CI run is repeatable.
"""

from __future__ import annotations

import itertools
import os
from pathlib import Path
import random
import sys
import tempfile

from hypothesis import settings
from hypothesis.configuration import set_hypothesis_home_dir
import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent


def _domain_ids(text: str) -> range:
    """``"101-232"`` -> ``range(101, 233)``."""
    first, _, last = text.partition('-')
    return range(int(first), int(last or first) + 1)


#: Domain ids handed to individual tests; the session-wide default lies in 1..100.
#: ``STARTRACKER_ALIGN_TEST_DOMAINS=63-69`` narrows them (several test runs side by side).
PRIVATE_DOMAIN_IDS = _domain_ids(  # Fast DDS port arithmetic allows ids up to 232
    os.environ.get('STARTRACKER_ALIGN_TEST_DOMAINS', '101-232'))


def _prepend_path(var: str, entry: str) -> None:
    parts = [p for p in os.environ.get(var, '').split(os.pathsep) if p]
    if entry not in parts:
        os.environ[var] = os.pathsep.join([entry] + parts)


_prepend_path('AMENT_PREFIX_PATH', sys.prefix)
# The work tree first, for this process and its Python subprocesses, also when the package is
# not installed into the interpreter running the tests.
_prepend_path('PYTHONPATH', str(REPO_ROOT))
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('ROS_DOMAIN_ID', str(random.randint(1, 100)))
# Read by the generated message modules at import time: set before any test imports them.
os.environ.setdefault('ROS_PYTHON_CHECK_FIELDS', '1')

_hypothesis_home = Path(tempfile.gettempdir()) / f'startracker_align-hypothesis-{os.getuid()}'
os.environ.setdefault('HYPOTHESIS_STORAGE_DIRECTORY', str(_hypothesis_home))
set_hypothesis_home_dir(os.environ['HYPOTHESIS_STORAGE_DIRECTORY'])
settings.register_profile(
    'startracker_align',
    database=None,
    deadline=None,
    derandomize=bool(os.environ.get('CI')),
    print_blob=True,
)
settings.load_profile('startracker_align')

_offset = random.randrange(len(PRIVATE_DOMAIN_IDS))
_private_ids = (
    PRIVATE_DOMAIN_IDS[(_offset + i) % len(PRIVATE_DOMAIN_IDS)] for i in itertools.count()
)


@pytest.fixture
def ros_domain_id() -> int:
    """A ROS domain id used by no other test of this session (101..232)."""
    return next(_private_ids)


@pytest.fixture
def private_ros_env(ros_domain_id: int) -> dict[str, str]:
    """``os.environ`` for a subprocess on its own ROS domain, discovery limited to localhost."""
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(ros_domain_id)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    return env
