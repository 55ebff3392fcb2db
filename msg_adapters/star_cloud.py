"""``sensor_msgs/msg/PointCloud2`` (the ``/<name>/stars`` contract) <-> :class:`StarArrays`.

Contract layout (``docs/interfaces.md``), little-endian, ``point_step = 56``:

==========  ======  ============  ===============================================
field       offset  datatype      meaning
==========  ======  ============  ===============================================
x, y, z     0,8,16  FLOAT64 (8)   measured unit vector, tracker frame
cat_x/y/z   24..40  FLOAT64 (8)   catalogue unit vector, ``icrf``
star_id     48      UINT32 (6)    catalogue id, 0 = unknown (optional)
magnitude   52      FLOAT32 (7)   visual magnitude, NaN = unknown (optional)
==========  ======  ============  ===============================================

The reader finds fields by name (any order, any offsets, extra fields ignored) and decodes
the whole cloud with one numpy structured dtype: no per-point Python loop.

Speed (the offline tools decode millions of clouds): the decoding layout of a field list of
plain values (``str`` names, ``int`` offsets / datatypes / counts, as rclpy and the bag reader
give) is cached, keyed by ``point_step`` and every field's ``(name, offset, datatype, count)``,
so that the field validation, the layout check and the dtype are done once per layout; x/y/z
and cat_x/cat_y/cat_z at consecutive offsets (the contract) are read as two ``(3,)``
sub-arrays; the value checks are one vectorised pass per array, the detail of an error being
computed only when there is one.
"""

from __future__ import annotations

import array
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray
from sensor_msgs.msg import PointCloud2, PointField

from msg_adapters._common import (
    CONTRACT_UNIT_TOLERANCE,
    UINT32_MAX,
    FloatArray,
    as_int,
    get_field,
    make_header,
    read_header,
)
from msg_adapters.errors import AdapterError, AdapterReason

#: Contract tolerance on ``| ||v|| - 1 |`` of the star unit vectors.
STAR_UNIT_TOLERANCE: float = CONTRACT_UNIT_TOLERANCE


@dataclass(frozen=True)
class StarArrays:
    """The stars of one cloud as plain arrays (this package's own record; the shell turns it
    into its core type).

    Attributes:
        measured_unit: ``(m, 3)`` float64 measured unit vectors, tracker frame.
        catalog_unit: ``(m, 3)`` float64 catalogue unit vectors, ``icrf``.
        star_id: ``(m,)`` uint32 catalogue ids (0 = unknown).
        magnitude: ``(m,)`` float32 visual magnitudes (NaN = unknown).
    """

    measured_unit: FloatArray
    catalog_unit: FloatArray
    star_id: NDArray[np.uint32]
    magnitude: NDArray[np.float32]

    @property
    def count(self) -> int:
        """Number of stars ``m``."""
        return int(self.measured_unit.shape[0])


class StarArraysLike(Protocol):
    """What :func:`stars_to_pointcloud2` writes: any object with the four arrays of
    :class:`StarArrays` (a :class:`StarArrays`, or the shell's own star record)."""

    @property
    def measured_unit(self) -> Any: ...

    @property
    def catalog_unit(self) -> Any: ...

    @property
    def star_id(self) -> Any: ...

    @property
    def magnitude(self) -> Any: ...


VECTOR_FIELDS = ('x', 'y', 'z', 'cat_x', 'cat_y', 'cat_z')
OPTIONAL_FIELDS = ('star_id', 'magnitude')

#: PointField datatype -> (name, little-endian numpy dtype) for the datatypes we read.
_DATATYPES: dict[int, tuple[str, np.dtype]] = {
    PointField.FLOAT64: ('FLOAT64', np.dtype('<f8')),
    PointField.UINT32: ('UINT32', np.dtype('<u4')),
    PointField.FLOAT32: ('FLOAT32', np.dtype('<f4')),
}
_DATATYPE_NAMES = {
    PointField.INT8: 'INT8', PointField.UINT8: 'UINT8', PointField.INT16: 'INT16',
    PointField.UINT16: 'UINT16', PointField.INT32: 'INT32', PointField.UINT32: 'UINT32',
    PointField.FLOAT32: 'FLOAT32', PointField.FLOAT64: 'FLOAT64',
}
_EXPECTED_DATATYPE = {
    **{name: PointField.FLOAT64 for name in VECTOR_FIELDS},
    'star_id': PointField.UINT32,
    'magnitude': PointField.FLOAT32,
}

#: The contract's layout, written by :func:`stars_to_pointcloud2`.
CONTRACT_DTYPE = np.dtype({
    'names': list(VECTOR_FIELDS) + list(OPTIONAL_FIELDS),
    'formats': ['<f8'] * 6 + ['<u4', '<f4'],
    'offsets': [0, 8, 16, 24, 32, 40, 48, 52],
    'itemsize': 56,
})
CONTRACT_POINT_STEP = 56
_CONTRACT_OFFSETS: dict[str, int] = dict(zip(VECTOR_FIELDS + OPTIONAL_FIELDS,
                                             (0, 8, 16, 24, 32, 40, 48, 52)))


def _datatype_name(code: int) -> str:
    return f"{_DATATYPE_NAMES.get(code, 'unknown')} ({code})"


def _field_list(msg: Any) -> list[Any]:
    """``msg.fields`` as a list."""
    fields = get_field(msg, 'fields', 'fields')
    try:
        return list(fields)
    except TypeError:
        raise AdapterError(
            'fields', f'expected a sequence of PointField, got {type(fields).__name__}'
        ) from None


def _read_fields(fields: list[Any]) -> dict[str, tuple[int, int]]:
    """Return ``{name: (offset, datatype)}`` of the fields we read, validated."""
    wanted = set(_EXPECTED_DATATYPE)
    found: dict[str, tuple[int, int]] = {}
    for i, f in enumerate(fields):
        name = get_field(f, 'name', f'fields[{i}].name')
        if not isinstance(name, str):
            raise AdapterError(f'fields[{i}].name',
                               f'expected a string, got {type(name).__name__} {name!r}')
        if name not in wanted:
            continue  # extra fields are ignored, whatever they hold
        path = f'fields[{name}]'
        if name in found:
            raise AdapterError(path, 'field appears more than once')
        offset = as_int(get_field(f, 'offset', f'{path}.offset'), f'{path}.offset',
                        0, UINT32_MAX)
        datatype = as_int(get_field(f, 'datatype', f'{path}.datatype'), f'{path}.datatype',
                          0, 255)
        count = as_int(get_field(f, 'count', f'{path}.count'), f'{path}.count', 0, UINT32_MAX)
        expected = _EXPECTED_DATATYPE[name]
        if datatype != expected:
            raise AdapterError(
                f'{path}.datatype',
                f'expected {_datatype_name(expected)}, got {_datatype_name(datatype)}',
            )
        if count != 1:
            raise AdapterError(f'{path}.count', f'expected 1, got {count}')
        found[name] = (offset, datatype)
    missing = [n for n in VECTOR_FIELDS if n not in found]
    if missing:
        raise AdapterError('fields', f'missing required field(s) {missing}')
    return found


def _check_layout(fields: dict[str, tuple[int, int]], point_step: int) -> None:
    """Fields must lie inside ``point_step`` and must not overlap one another."""
    spans = sorted(
        (offset, offset + _DATATYPES[datatype][1].itemsize, name)
        for name, (offset, datatype) in fields.items()
    )
    extent = max(end for _, end, _ in spans)
    if point_step < extent:
        raise AdapterError(
            'point_step', f'expected at least {extent} (extent of the fields), got {point_step}'
        )
    for (_, end_a, name_a), (start_b, _, name_b) in zip(spans, spans[1:]):
        if start_b < end_a:
            raise AdapterError(f'fields[{name_b}].offset',
                               f'field {name_b!r} overlaps field {name_a!r}')


@dataclass(frozen=True)
class _Layout:
    """How to decode a validated field layout (see :func:`_layout`)."""

    #: structured dtype of one point (``itemsize = point_step``); the vector fields are either
    #: two ``(3,)`` float64 sub-arrays ``'measured'`` / ``'catalog'`` (x, y, z and cat_x, cat_y,
    #: cat_z at consecutive offsets) or the six scalar fields by name.
    dtype: np.dtype
    vectors_as_subarrays: bool
    has_star_id: bool
    has_magnitude: bool


#: Layouts that passed :func:`_read_fields` and :func:`_check_layout`, by :func:`_layout_key`.
_LAYOUT_CACHE: dict[tuple[Any, ...], _Layout] = {}
#: Bound on :data:`_LAYOUT_CACHE` (a real system has one layout per tracker).
_LAYOUT_CACHE_MAX = 64


def _layout_key(fields: list[Any], point_step: int) -> tuple[Any, ...] | None:
    """Cache key of a field list: ``point_step`` and ``(name, offset, datatype, count)`` of every
    field, if all are plain values (``str`` names, ``int`` numbers, as rclpy and the bag reader
    give); ``None`` otherwise (no caching: the layout is validated every time).

    The key holds every value :func:`_read_fields` and :func:`_check_layout` read, so equal keys
    mean identical validation results: a cached layout is one that passed them.
    """
    key: list[Any] = [point_step]
    for f in fields:
        item = (getattr(f, 'name', None), getattr(f, 'offset', None),
                getattr(f, 'datatype', None), getattr(f, 'count', None))
        if type(item[0]) is not str or any(type(v) is not int for v in item[1:]):
            return None
        key.append(item)
    return tuple(key)


def _consecutive(fields: dict[str, tuple[int, int]], names: tuple[str, str, str]) -> int | None:
    """Offset of ``names[0]`` if the three float64 fields follow one another, else None."""
    first = fields[names[0]][0]
    if fields[names[1]][0] == first + 8 and fields[names[2]][0] == first + 16:
        return first
    return None


def _build_layout(fields: dict[str, tuple[int, int]], point_step: int) -> _Layout:
    """The decoding layout of validated ``fields``."""
    measured_at = _consecutive(fields, ('x', 'y', 'z'))
    catalog_at = _consecutive(fields, ('cat_x', 'cat_y', 'cat_z'))
    subarrays = measured_at is not None and catalog_at is not None
    if subarrays:
        optional = [name for name in fields if name in OPTIONAL_FIELDS]
        names = ['measured', 'catalog'] + optional
        formats: list[Any] = [('<f8', (3,)), ('<f8', (3,))]
        formats += [_DATATYPES[fields[name][1]][1] for name in optional]
        offsets = [measured_at, catalog_at] + [fields[name][0] for name in optional]
    else:  # as before: every field read, by name
        names = list(fields)
        formats = [_DATATYPES[datatype][1] for _, datatype in fields.values()]
        offsets = [offset for offset, _ in fields.values()]
    spec: Any = {'names': names, 'formats': formats, 'offsets': offsets, 'itemsize': point_step}
    dtype = np.dtype(spec)
    return _Layout(dtype=dtype, vectors_as_subarrays=subarrays,
                   has_star_id='star_id' in fields, has_magnitude='magnitude' in fields)


def _layout(msg: Any, point_step: int) -> _Layout:
    """Validate the fields of ``msg`` (:func:`_read_fields`, :func:`_check_layout`) and return
    the decoding layout; a plain layout seen before is looked up instead of re-validated."""
    fields = _field_list(msg)
    key = _layout_key(fields, point_step)
    if key is not None:
        layout = _LAYOUT_CACHE.get(key)
        if layout is not None:
            return layout
    found = _read_fields(fields)
    _check_layout(found, point_step)
    layout = _build_layout(found, point_step)
    if key is not None:
        if len(_LAYOUT_CACHE) >= _LAYOUT_CACHE_MAX:
            _LAYOUT_CACHE.clear()
        _LAYOUT_CACHE[key] = layout
    return layout


def _data_bytes(data: Any) -> NDArray[np.uint8]:
    """The cloud's ``data`` as a 1-D uint8 array (a view where the buffer allows it)."""
    if isinstance(data, np.ndarray):
        if data.dtype != np.uint8 or data.ndim != 1:
            raise AdapterError(
                'data', f'expected a 1-D uint8 array, got {data.dtype} with shape {data.shape}'
            )
        return np.ascontiguousarray(data)
    if isinstance(data, (bytes, bytearray, memoryview)) or (
            isinstance(data, array.array) and data.typecode == 'B'):
        return np.frombuffer(data, dtype=np.uint8)
    raise AdapterError(
        'data', f'expected bytes, array.array(\'B\') or a uint8 array, got {type(data).__name__}'
    )


def _check_stars(
    measured: np.ndarray,
    catalog: np.ndarray,
    star_id: np.ndarray,
    magnitude: np.ndarray,
    unit_tolerance: float,
    prefix: str,
) -> None:
    """The contract's value checks of the stars (reader and writer), each with its own error.

    One vectorised pass per array; the per-point detail is computed only for the error. A NaN
    or Inf component makes its row norm NaN or Inf, which fails the tolerance test, so the
    non-finite test runs only on failure (and decides which of the two errors it is).
    """
    for name, vectors in (('x/y/z', measured), ('cat_x/cat_y/cat_z', catalog)):
        # a huge component overflows to norm inf, a signalling NaN is invalid: both are
        # rejected below and must not warn
        with np.errstate(over='ignore', invalid='ignore'):
            norm = np.sqrt(np.einsum('ij,ij->i', vectors, vectors))
            bad = ~(np.abs(norm - 1.0) <= unit_tolerance)
        if not bad.any():
            continue
        non_finite = ~np.all(np.isfinite(vectors), axis=1)
        if non_finite.any():
            i = int(np.flatnonzero(non_finite)[0])
            raise AdapterError(
                f'{prefix}{name}',
                f'non-finite value in {int(non_finite.sum())} point(s), first at point {i}: '
                f'{vectors[i].tolist()}',
                AdapterReason.NON_FINITE_VALUE,
            )
        i = int(np.flatnonzero(bad)[0])
        raise AdapterError(
            f'{prefix}{name}',
            f'not a unit vector in {int(bad.sum())} point(s), first at point {i}: norm '
            f'{float(norm[i]):.12g} (tolerance {unit_tolerance:g})',
            AdapterReason.NON_UNIT_VECTOR,
        )
    inf = np.isinf(magnitude)
    if inf.any():
        i = int(np.flatnonzero(inf)[0])
        raise AdapterError(f'{prefix}magnitude',
                           f'infinite value at point {i} (NaN means unknown, Inf is invalid)',
                           AdapterReason.NON_FINITE_VALUE)
    known = star_id[star_id != 0]
    if known.size > 1:
        ids, counts = np.unique(known, return_counts=True)
        dup = ids[counts > 1]
        if dup.size:
            raise AdapterError(
                f'{prefix}star_id',
                f'non-zero id(s) {dup[:10].tolist()} appear more than once '
                '(only 0 = unknown may repeat)',
                AdapterReason.DUPLICATE_STAR_ID,
            )


def star_columns(points: NDArray[Any], layout: _Layout, n_points: int
                 ) -> tuple[FloatArray, FloatArray, NDArray[np.uint32], NDArray[np.float32]]:
    """``(measured (n, 3), catalog (n, 3), star_id (n,), magnitude (n,))`` of structured
    ``points`` decoded with ``layout``: fresh C-contiguous native arrays, whatever the layout
    (the buffer may be read-only); absent ids are 0 (unknown), absent magnitudes NaN. One place
    for the per-message adapter and the batch decoder (``msg_adapters.batch``)."""
    if layout.vectors_as_subarrays:
        measured = np.array(points['measured'], dtype=np.float64, order='C')
        catalog = np.array(points['catalog'], dtype=np.float64, order='C')
    else:
        measured = np.stack([points['x'], points['y'], points['z']], axis=1).astype(np.float64)
        catalog = np.stack([points['cat_x'], points['cat_y'], points['cat_z']],
                           axis=1).astype(np.float64)
    star_id = (points['star_id'].astype(np.uint32) if layout.has_star_id
               else np.zeros(n_points, np.uint32))
    magnitude = (points['magnitude'].astype(np.float32) if layout.has_magnitude
                 else np.full(n_points, np.nan, np.float32))
    return measured, catalog, star_id, magnitude


def pointcloud2_to_stars(
    msg: Any,
    expected_frame_id: str | None = None,
    max_points: int | None = None,
    unit_tolerance: float = STAR_UNIT_TOLERANCE,
) -> StarArrays:
    """Decode a stars ``PointCloud2`` into :class:`StarArrays`.

    Args:
        msg: a ``sensor_msgs/msg/PointCloud2`` (rclpy, or an object with the same attributes
            whose ``data`` is bytes, ``array.array('B')`` or a 1-D uint8 array).
        expected_frame_id: if given, ``header.frame_id`` must equal it (the tracker's name).
        max_points: if given, a cloud of more than this many points is refused before any
            decoding or allocation.
        unit_tolerance: largest accepted ``| ||v|| - 1 |`` of both vectors of every star.

    Returns:
        The ``height * width`` stars, in row-major point order: ``measured_unit`` and
        ``catalog_unit`` ``(m, 3)`` float64, ``star_id`` ``(m,)`` uint32 (zeros if the field is
        absent), ``magnitude`` ``(m,)`` float32 (NaN if absent). The header stamp is not part
        of the stars: read it with :func:`star_cloud_stamp_ns` or from the header.

    Raises:
        AdapterError: missing or mistyped fields, big-endian data, inconsistent
            ``point_step`` / ``row_step`` / ``height`` / ``width`` / ``len(data)``, too many
            points, non-finite values (NaN magnitude excepted), non-unit vectors, duplicate
            non-zero ``star_id``, wrong frame.
    """
    read_header(msg, expected_frame_id)
    is_bigendian = get_field(msg, 'is_bigendian', 'is_bigendian')
    if not isinstance(is_bigendian, (bool, np.bool_)):
        raise AdapterError('is_bigendian',
                           f'expected a bool, got {type(is_bigendian).__name__}')
    if is_bigendian:
        raise AdapterError('is_bigendian', 'big-endian clouds are not supported; '
                           'the contract is little-endian (is_bigendian = false)')
    height = as_int(get_field(msg, 'height', 'height'), 'height', 0, UINT32_MAX)
    width = as_int(get_field(msg, 'width', 'width'), 'width', 0, UINT32_MAX)
    point_step = as_int(get_field(msg, 'point_step', 'point_step'), 'point_step',
                        0, UINT32_MAX)
    row_step = as_int(get_field(msg, 'row_step', 'row_step'), 'row_step', 0, UINT32_MAX)
    n_points = height * width
    if max_points is not None and n_points > max_points:
        raise AdapterError('width', f'cloud of {height} x {width} = {n_points} points exceeds '
                           f'max_points = {max_points}', AdapterReason.TOO_MANY_POINTS)
    layout = _layout(msg, point_step)
    packed_row = width * point_step
    if row_step < packed_row:
        raise AdapterError('row_step', f'expected at least width * point_step = {width} * '
                           f'{point_step} = {packed_row}, got {row_step}')
    raw = _data_bytes(get_field(msg, 'data', 'data'))
    expected_len = height * row_step
    if raw.size != expected_len:
        raise AdapterError('data', f'expected height * row_step = {height} * {row_step} = '
                           f'{expected_len} bytes, got {raw.size}')

    dtype = layout.dtype
    if n_points == 0:
        points = np.zeros(0, dtype=dtype)
    elif row_step == packed_row:
        points = np.frombuffer(raw, dtype=dtype, count=n_points)
    else:  # padded rows: drop the padding of each row, then view as points
        rows = raw.reshape(height, row_step)[:, :packed_row]
        points = np.ascontiguousarray(rows).view(dtype).reshape(n_points)

    measured, catalog, star_id, magnitude = star_columns(points, layout, n_points)
    _check_stars(measured, catalog, star_id, magnitude, unit_tolerance, prefix='')
    return StarArrays(measured_unit=measured, catalog_unit=catalog, star_id=star_id,
                      magnitude=magnitude)


def star_cloud_stamp_ns(msg: Any, expected_frame_id: str | None = None) -> int:
    """``header.stamp`` of a stars cloud in integer nanoseconds (header checks only)."""
    stamp_ns, _ = read_header(msg, expected_frame_id)
    return stamp_ns


def _star_arrays(stars: Any) -> StarArrays:
    """The four arrays of ``stars`` (any :class:`StarArraysLike`), checked for dtype and shape."""
    try:
        values = (stars.measured_unit, stars.catalog_unit, stars.star_id, stars.magnitude)
    except AttributeError:
        raise AdapterError('stars', 'expected star arrays (measured_unit, catalog_unit, '
                           f'star_id, magnitude), got {type(stars).__name__}') from None
    measured = np.ascontiguousarray(values[0], dtype=np.float64)
    catalog = np.ascontiguousarray(values[1], dtype=np.float64)
    if measured.ndim != 2 or measured.shape[1:] != (3,) or catalog.shape != measured.shape:
        raise AdapterError('stars', f'expected measured_unit and catalog_unit of shape (m, 3), '
                           f'got {measured.shape} and {catalog.shape}')
    m = measured.shape[0]
    star_id = np.asarray(values[2])
    magnitude = np.asarray(values[3])
    if star_id.shape != (m,) or star_id.dtype != np.uint32:
        raise AdapterError('stars.star_id', f'expected ({m},) uint32, got {star_id.shape} '
                           f'{star_id.dtype}')
    if magnitude.shape != (m,) or magnitude.dtype != np.float32:
        raise AdapterError('stars.magnitude', f'expected ({m},) float32, got '
                           f'{magnitude.shape} {magnitude.dtype}')
    return StarArrays(measured, catalog, star_id, magnitude)


def stars_to_pointcloud2(
    stamp_ns: int,
    frame_id: str,
    stars: StarArraysLike,
    unit_tolerance: float = STAR_UNIT_TOLERANCE,
) -> PointCloud2:
    """Encode ``stars`` as the contract's stars cloud.

    Layout exactly as in ``docs/interfaces.md``: ``height = 1``, ``width = m``,
    ``point_step = 56``, ``row_step = 56 * m``, offsets 0, 8, ..., 48, 52, little-endian,
    ``is_dense = true``.

    Args:
        stamp_ns: exposure mid-time in integer nanoseconds (>= 0).
        frame_id: the tracker's name (non-empty).
        stars: the stars; validated against the contract before encoding (same checks as
            :func:`pointcloud2_to_stars`, so whatever this writes, the reader accepts).
        unit_tolerance: largest accepted ``| ||v|| - 1 |``.

    Raises:
        AdapterError: bad stamp or frame, or stars that break the contract.
    """
    header = make_header(stamp_ns, frame_id)
    arrays = _star_arrays(stars)
    _check_stars(arrays.measured_unit, arrays.catalog_unit, arrays.star_id, arrays.magnitude,
                 unit_tolerance, prefix='stars.')
    m = arrays.count
    points = np.zeros(m, dtype=CONTRACT_DTYPE)
    for i, name in enumerate(('x', 'y', 'z')):
        points[name] = arrays.measured_unit[:, i]
        points['cat_' + name] = arrays.catalog_unit[:, i]
    points['star_id'] = arrays.star_id
    points['magnitude'] = arrays.magnitude
    fields = [
        PointField(name=name, offset=offset, datatype=_EXPECTED_DATATYPE[name], count=1)
        for name, offset in _CONTRACT_OFFSETS.items()
    ]
    return PointCloud2(
        header=header,
        height=1,
        width=m,
        fields=fields,
        is_bigendian=False,
        point_step=CONTRACT_POINT_STEP,
        row_step=CONTRACT_POINT_STEP * m,
        data=array.array('B', points.tobytes()),
        is_dense=True,
    )
