"""``diagnostic_msgs`` <-> plain Python: statuses with deterministic value formatting.

``/diagnostics`` carries one ``DiagnosticStatus`` per pair ``<ref>-<name>``. Values are
``KeyValue`` strings; :func:`format_diagnostic_value` makes them deterministic: floats use
``repr`` (shortest string that round-trips, so ``float(s)`` gives the value back bit-exact),
integers ``str``, booleans ``true`` / ``false``, sequences ``[a, b, c]``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from numbers import Integral, Real
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import numpy as np

from msg_adapters._common import (
    as_int,
    as_str,
    get_field,
    make_header,
    read_header,
)
from msg_adapters.errors import AdapterError

OK = 0
WARN = 1
ERROR = 2
STALE = 3
LEVEL_NAMES = {OK: 'OK', WARN: 'WARN', ERROR: 'ERROR', STALE: 'STALE'}


def format_diagnostic_value(value: object, path: str = 'value') -> str:
    """Deterministic string for a diagnostic value.

    ``bool`` -> ``true`` / ``false``; integers (Python or numpy) -> ``str(int)``; floats
    (Python or numpy) -> ``repr(float)`` (``nan``, ``inf`` included); ``str`` as is;
    lists, tuples and numpy arrays -> ``[a, b, ...]`` of the formatted elements (nested).

    Raises:
        AdapterError: any other type (``None``, dicts, objects), so nothing ambiguous is sent.
    """
    if isinstance(value, (bool, np.bool_)):
        return 'true' if value else 'false'
    if isinstance(value, Integral):
        return str(int(value))
    if isinstance(value, Real):
        return repr(float(value))
    if isinstance(value, str):
        return value
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, (list, tuple)):
        return '[' + ', '.join(
            format_diagnostic_value(v, f'{path}[{i}]') for i, v in enumerate(value)) + ']'
    raise AdapterError(path, f'unsupported value type {type(value).__name__} ({value!r}); '
                       'expected bool, int, float, str or a sequence of them')


def _level_int(level: Any, path: str) -> int:
    if isinstance(level, (bytes, bytearray)):
        if len(level) != 1:
            raise AdapterError(path, f'expected one byte, got {bytes(level)!r}')
        level = level[0]
    value = as_int(level, path, 0, 255)
    if value not in LEVEL_NAMES:
        raise AdapterError(path, f'expected one of {LEVEL_NAMES}, got {value}')
    return value


def numpy_to_diagnostic_status(
    name: str,
    level: int | bytes,
    message: str,
    hardware_id: str,
    values: Mapping[str, object],
) -> DiagnosticStatus:
    """Build a ``DiagnosticStatus``.

    Args:
        name: status name, e.g. ``"alignment: st1-st2"`` (non-empty).
        level: ``OK`` (0), ``WARN`` (1), ``ERROR`` (2) or ``STALE`` (3), as int or one byte.
        message: human-readable summary.
        hardware_id: e.g. the pair ``"st1-st2"``.
        values: key -> value, in the order given; values formatted with
            :func:`format_diagnostic_value`.

    Raises:
        AdapterError: unknown level, empty name, non-string or empty key, unsupported value.
    """
    if not as_str(name, 'name'):
        raise AdapterError('name', 'expected a non-empty status name')
    lvl = _level_int(level, 'level')
    as_str(message, 'message')
    as_str(hardware_id, 'hardware_id')
    if not isinstance(values, Mapping):
        raise AdapterError('values', f'expected a mapping, got {type(values).__name__}')
    kvs = []
    for key, value in values.items():
        if not isinstance(key, str) or not key:
            raise AdapterError('values', f'expected non-empty string keys, got {key!r}')
        kvs.append(KeyValue(key=key, value=format_diagnostic_value(value, f'values[{key}]')))
    return DiagnosticStatus(level=bytes([lvl]), name=name, message=message,
                            hardware_id=hardware_id, values=kvs)


def make_diagnostic_array(
    stamp_ns: int, statuses: Sequence[DiagnosticStatus], frame_id: str = ''
) -> DiagnosticArray:
    """``DiagnosticArray`` of ``statuses`` stamped ``stamp_ns`` (frame may be empty)."""
    header = make_header(stamp_ns, frame_id, allow_empty_frame=True)
    statuses = list(statuses)
    for i, status in enumerate(statuses):
        if not isinstance(status, DiagnosticStatus):
            raise AdapterError(f'statuses[{i}]',
                               f'expected a DiagnosticStatus, got {type(status).__name__}')
    return DiagnosticArray(header=header, status=statuses)


def diagnostic_status_to_dict(status: Any, path: str = 'status') -> dict[str, Any]:
    """One ``DiagnosticStatus`` as ``{name, level, message, hardware_id, values}``.

    ``level`` is an ``int``; ``values`` is a ``dict[str, str]`` in message order.

    Raises:
        AdapterError: missing fields, unknown level, duplicate keys.
    """
    out: dict[str, Any] = {
        'name': as_str(get_field(status, 'name', f'{path}.name'), f'{path}.name'),
        'level': _level_int(get_field(status, 'level', f'{path}.level'), f'{path}.level'),
        'message': as_str(get_field(status, 'message', f'{path}.message'), f'{path}.message'),
        'hardware_id': as_str(get_field(status, 'hardware_id', f'{path}.hardware_id'),
                              f'{path}.hardware_id'),
    }
    values: dict[str, str] = {}
    for j, kv in enumerate(get_field(status, 'values', f'{path}.values')):
        kpath = f'{path}.values[{j}]'
        key = as_str(get_field(kv, 'key', f'{kpath}.key'), f'{kpath}.key')
        if key in values:
            raise AdapterError(f'{kpath}.key', f'duplicate key {key!r}')
        values[key] = as_str(get_field(kv, 'value', f'{kpath}.value'), f'{kpath}.value')
    out['values'] = values
    return out


def diagnostic_array_to_dicts(msg: Any) -> list[dict[str, Any]]:
    """Every status of a ``DiagnosticArray`` as a dict (see :func:`diagnostic_status_to_dict`).

    Raises:
        AdapterError: bad header stamp, or a malformed status.
    """
    read_header(msg, None)
    return [diagnostic_status_to_dict(s, f'status[{i}]')
            for i, s in enumerate(get_field(msg, 'status', 'status'))]


def diagnostic_array_stamp_ns(msg: Any) -> int:
    """``header.stamp`` of a ``DiagnosticArray`` in integer nanoseconds."""
    stamp_ns, _ = read_header(msg, None)
    return stamp_ns
