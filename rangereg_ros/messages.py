"""
Duck-typed message <-> numpy conversions (rclpy messages and rosbags dataclasses alike).

``sensor_msgs_py`` is not available here and asserts ``isinstance`` anyway; these functions
read only the field names that rclpy and rosbags share (``fields``, ``point_step``,
``row_step``, ``data`` ...), so the node and the offline tools decode clouds the same way.
Every malformed message raises ``ValueError`` with a message that names the problem.

The builders (:func:`make_header`, :func:`make_cloud`) take the message classes to
instantiate: rosbags classes (``typestore.types[...]``) for bags, rclpy classes for the
node, imported from the ROS message packages only when none are given. Nothing here imports
ROS at module level, so the offline tools run where no ROS is installed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, Optional, Sequence, Tuple
import warnings

import numpy as np

from rangereg_ros.core.geometry import matrix_to_quat, quat_to_matrix

# sensor_msgs/PointField datatypes <-> numpy type codes (little-endian, without the order)
POINTFIELD_DTYPES = {1: 'i1', 2: 'u1', 3: 'i2', 4: 'u2', 5: 'i4', 6: 'u4', 7: 'f4', 8: 'f8'}
DTYPE_POINTFIELDS = {code: datatype for datatype, code in POINTFIELD_DTYPES.items()}
FLOAT32 = DTYPE_POINTFIELDS['f4']
#: Per-point time fields, looked up in this order: Ouster ``t``, Velodyne ``time``,
#: Hesai / Robosense / Livox ``timestamp``, ``stamps``, Livox ``offset_time``.
TIME_FIELDS = ('t', 'time', 'timestamp', 'stamps', 'offset_time')
#: No scan's per-point times span more than this [s] (sweeps last 0.02-0.2 s).
MAX_SWEEP_S = 1.0
#: ... nor less than one nanosecond (below it, the values are no sweep in either unit).
MIN_SWEEP_S = 1.0e-9
#: Relative times lie within this of the header stamp, absolute ones within this of it after
#: subtracting the stamp [s], or within one span of the values, whichever is larger.
STAMP_GAP_S = 0.05
_U32 = 2 ** 32 - 1


@dataclass
class CloudData:
    """A decoded scan: finite points in the sensor frame and optional per-point times."""

    points: np.ndarray                 # (N, 3) float64 [m], only finite rows
    times: Optional[np.ndarray]        # (N,) seconds relative to the header stamp, or None
    frame_id: str
    stamp_s: float
    num_raw: int                       # width * height (or ranges) before the finite filter
    time_field: Optional[str] = None
    time_info: str = ''                # how the times were read, or why they were not


# --------------------------------------------------------------------------- stamps, headers
def stamp_to_sec(stamp: Any) -> float:
    """builtin_interfaces/Time (``sec``, ``nanosec``) -> float seconds."""
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def stamp_to_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def sec_to_stamp(t: float, stamp: Any = None, time_cls: Any = None) -> Any:
    """
    Float seconds -> a builtin_interfaces/Time.

    Filled in place when ``stamp`` is given, else a new ``time_cls`` (default: rclpy's).
    """
    ns = int(round(float(t) * 1e9))
    sec, nanosec = ns // 1_000_000_000, ns % 1_000_000_000
    if stamp is not None:
        stamp.sec, stamp.nanosec = sec, nanosec
        return stamp
    if time_cls is None:
        from builtin_interfaces.msg import Time as time_cls   # rclpy message, only if asked
    return time_cls(sec=sec, nanosec=nanosec)


def make_header(stamp_s: float, frame_id: str, header_cls: Any = None,
                time_cls: Any = None) -> Any:
    """std_msgs/Header of ``header_cls`` (default rclpy's); a ROS 1 Header gets ``seq=0``."""
    if header_cls is None:
        from std_msgs.msg import Header as header_cls   # rclpy message, only if asked
    kw: Dict[str, Any] = {'stamp': sec_to_stamp(stamp_s, time_cls=time_cls),
                          'frame_id': frame_id}
    if 'seq' in getattr(header_cls, '__dataclass_fields__', ()):
        kw['seq'] = 0
    return header_cls(**kw)


# --------------------------------------------------------------------------- PointCloud2
def _data_bytes(msg: Any) -> np.ndarray:
    data = msg.data
    if isinstance(data, np.ndarray):
        return data.view(np.uint8).reshape(-1) if data.dtype.itemsize == 1 \
            else np.ascontiguousarray(data).view(np.uint8).reshape(-1)
    try:
        return np.frombuffer(memoryview(data).cast('B'), dtype=np.uint8)
    except TypeError:
        try:
            return np.asarray(data, dtype=np.uint8)
        except (TypeError, ValueError, OverflowError):
            raise ValueError(f'PointCloud2 data of type {type(data).__name__} is not bytes') \
                from None


def _field_table(msg: Any) -> Dict[str, Tuple[int, str, int]]:
    """Build the table name -> (offset, numpy type code, count), validated against point_step."""
    point_step = int(msg.point_step)
    if point_step <= 0:
        raise ValueError(f'PointCloud2 point_step is {point_step}; it must be positive')
    table: Dict[str, Tuple[int, str, int]] = {}
    for f in msg.fields:
        name = str(f.name)
        code = POINTFIELD_DTYPES.get(int(f.datatype))
        count = int(f.count)
        offset = int(f.offset)
        if name in table:
            raise ValueError(f'PointCloud2 field {name!r} appears twice')
        if code is None:
            table[name] = (offset, '', count)      # unknown type: only an error if used
            continue
        if count < 1:
            count = 1 if count == 0 else count
        if offset < 0 or count < 0:
            raise ValueError(f'PointCloud2 field {name!r} has offset {offset} and count {count}')
        size = np.dtype(code).itemsize * count
        if offset + size > point_step:
            raise ValueError(
                f'PointCloud2 field {name!r} (offset {offset}, {size} bytes) does not fit in '
                f'point_step {point_step}')
        table[name] = (offset, code, count)
    return table


def cloud_fields(msg: Any, names: Sequence[str],
                 table: Optional[Dict[str, Tuple[int, str, int]]] = None
                 ) -> Dict[str, np.ndarray]:
    """
    Decode the named fields of a PointCloud2 to (N,) arrays (first element if count > 1).

    Handles any field order and padding, ``row_step > width * point_step`` (organised
    clouds), big-endian data and every PointField datatype. Rows are ordered row-major.
    ``table`` is the message's :func:`_field_table` when the caller already built it.
    """
    if table is None:
        table = _field_table(msg)
    missing = [n for n in names if n not in table]
    if missing:
        have = ', '.join(table) or 'none'
        raise ValueError(f'PointCloud2 has no field(s) {", ".join(missing)} (fields: {have})')
    for n in names:
        if not table[n][1]:
            raise ValueError(f'PointCloud2 field {n!r} has unknown datatype '
                             f'{[int(f.datatype) for f in msg.fields if f.name == n][0]}')
    width, height = int(msg.width), int(msg.height)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    if width < 0 or height < 0:
        raise ValueError(f'PointCloud2 has negative size {width}x{height}')
    n = width * height
    if n == 0:
        return {name: np.zeros(0) for name in names}
    if width * point_step > _U32 or n > _U32:
        raise ValueError(f'PointCloud2 width*height = {width}*{height} overflows 32 bits')
    if height > 1 and row_step < width * point_step:
        raise ValueError(f'PointCloud2 row_step {row_step} is smaller than '
                         f'width*point_step = {width * point_step}')
    row_step = max(row_step, width * point_step)
    need = row_step * (height - 1) + width * point_step
    if need > _U32 * 4:
        raise ValueError(f'PointCloud2 width*height = {width}*{height} with row_step '
                         f'{row_step} overflows (needs {need} bytes)')
    raw = _data_bytes(msg)
    if raw.shape[0] < need:
        raise ValueError(f'PointCloud2 data has {raw.shape[0]} bytes but the header '
                         f'({width}x{height}, point_step {point_step}, row_step {row_step}) '
                         f'needs {need}')
    order = '>' if bool(msg.is_bigendian) else '<'
    dtype = np.dtype({
        'names': list(names),
        'formats': [(order + table[nm][1], (table[nm][2],)) if table[nm][2] > 1
                    else order + table[nm][1] for nm in names],
        'offsets': [table[nm][0] for nm in names],
        'itemsize': point_step})
    if height == 1 or row_step == width * point_step:
        arr = np.frombuffer(raw, dtype=dtype, count=n)
    else:
        rows = np.lib.stride_tricks.as_strided(
            raw, shape=(height, width * point_step), strides=(row_step, 1))
        arr = np.ascontiguousarray(rows).view(dtype).reshape(-1)
    out = {}
    for nm in names:
        col = arr[nm]
        if col.ndim > 1:
            col = col[:, 0]
        out[nm] = col
    return out


@dataclass(frozen=True)
class TimeDecoding:
    """Per-point times read in one convention: seconds relative to the header stamp."""

    times: Optional[np.ndarray]    # (N,) seconds after the header stamp; None when unusable
    field: str = ''
    dtype: str = ''                # numpy code of the values, e.g. 'u4', 'f8'
    unit: str = ''                 # 's' or 'ns'
    origin: str = ''               # 'stamp' (relative), 'absolute', 'first' or 'last' point
    stamp_at: str = ''             # where the stamp lies in the sweep: start, end or inside
    problem: str = ''              # why ``times`` is None
    kind: str = ''                 # the problem's kind: type, finite, equal, unit, origin

    def describe(self) -> str:
        """One line: the convention, or the problem."""
        name = f'field {self.field!r} ' if self.field else ''
        if self.problem:
            return f'{name}unusable: {self.problem}'
        origin = {'stamp': 'relative to the header stamp', 'absolute': 'absolute',
                  'first': 'relative to the first point (deskew_stamp: start)',
                  'last': 'relative to the last point (deskew_stamp: end)'}[self.origin]
        span = float(self.times.max() - self.times.min()) if self.times.size else 0.0
        return (f'{name}{self.dtype} {self.unit} {origin}, the stamp at the sweep\'s '
                f'{self.stamp_at} ({1e3 * span:.1f} ms sweep)')


def find_time_field(names: Sequence[str], wanted: str = '') -> Optional[str]:
    """Return the time field among ``names``: ``wanted``, else the first of TIME_FIELDS."""
    if wanted:
        return wanted if wanted in names else None
    return next((n for n in TIME_FIELDS if n in names), None)


def _gap(x: float, lo: float, hi: float) -> float:
    return max(lo - x, x - hi, 0.0)


def decode_times(values: Any, stamp_s: float, field: str = '', stamp_ns: Optional[int] = None,
                 stamp: str = 'auto') -> TimeDecoding:
    """
    Read per-point times in any driver's convention as seconds after the header stamp.

    The convention is found from the values, never assumed from the field name:

    - type: float32/float64 or an integer type (uint32, uint64, ...); anything else is a
      problem;
    - unit: seconds or nanoseconds, whichever makes the span of the values a sweep
      (``MIN_SWEEP_S`` to ``MAX_SWEEP_S``; integers are nanoseconds);
    - origin: relative to the header stamp (Ouster ``t``, Velodyne ``time``: the stamp lies
      within ``STAMP_GAP_S`` or one span of the values' zero) or absolute (Hesai
      ``timestamp`` in s, Livox ``timestamp`` in ns: the values lie as near the stamp); the
      nearer wins, relative on a tie;
    - ``stamp_at``: the header stamp is the sweep's start (times >= 0), end (times <= 0) or
      inside it.

    ``stamp`` 'start' or 'end' overrides the origin: the times are taken relative to the
    first or the last point and the stamp is that point (for drivers that count from the
    first firing but stamp the last packet, or whose clock is not the stamp's). Integer
    absolute nanoseconds are subtracted exactly (``stamp_ns``). Non-finite values stay NaN
    (their points are dropped with them). All-equal values, or values that fit no
    convention, give ``times=None`` and ``problem`` naming it.
    """
    arr = np.asarray(values).reshape(-1)
    code = arr.dtype.str[1:]
    out = dict(field=field, dtype=code)
    if arr.dtype.kind not in 'fiu' or arr.dtype.itemsize > 8:
        return TimeDecoding(None, problem=f'values of type {arr.dtype} are not times',
                            kind='type', **out)
    if arr.size == 0:
        return TimeDecoding(None, problem='no values', kind='finite', **out)
    integer = arr.dtype.kind in 'iu'
    finite = np.ones(arr.shape, bool) if integer else np.isfinite(arr)
    num_finite = int(finite.sum())
    if num_finite < 0.5 * arr.size:
        return TimeDecoding(None, problem=f'only {num_finite} of {arr.size} values are finite',
                            kind='finite', **out)
    vals = arr[finite] if num_finite < arr.size else arr
    lo, hi = vals.min(), vals.max()
    span_raw = int(hi) - int(lo) if integer else float(hi) - float(lo)
    if span_raw == 0:
        return TimeDecoding(None, problem=f'all {arr.size} values are equal ({lo})',
                            kind='equal', **out)
    unit = next((u for u, scale in (('s', 1.0), ('ns', 1e-9))
                 if not (integer and u == 's')
                 and MIN_SWEEP_S <= span_raw * scale <= MAX_SWEEP_S), None)
    if unit is None:
        return TimeDecoding(None, problem=(
            f'the values span {span_raw:g} ({lo} to {hi}), a sweep neither in seconds nor in '
            f'nanoseconds ({MIN_SWEEP_S:g} to {MAX_SWEEP_S:g} s)'), kind='unit', **out)
    per_s = 1.0 if unit == 's' else 1e9          # divided, not times 1e-9: correctly rounded
    span = span_raw / per_s
    if stamp_ns is None:
        stamp_ns = int(round(float(stamp_s) * 1e9))

    def minus(origin_raw) -> np.ndarray:
        """(values - origin) in seconds, exact for integers (origin in the values' unit)."""
        if integer:
            return (arr.astype(np.int64) - np.int64(origin_raw)).astype(np.float64) / per_s
        return (arr.astype(np.float64) - float(origin_raw)) / per_s

    if stamp in ('start', 'end'):
        origin = 'first' if stamp == 'start' else 'last'
        t = minus(lo if stamp == 'start' else hi)
    else:
        x_lo, x_hi = float(lo) / per_s, float(hi) / per_s
        tol = max(span, STAMP_GAP_S)
        d_rel = _gap(0.0, x_lo, x_hi)
        d_abs = _gap(float(stamp_s), x_lo, x_hi)
        if d_rel <= tol and d_rel <= d_abs:
            origin, t = 'stamp', arr.astype(np.float64) / per_s
        elif d_abs <= tol:
            origin = 'absolute'
            t = minus(stamp_s if unit == 's' else stamp_ns)
        else:
            return TimeDecoding(None, unit=unit, problem=(
                f'the values ({x_lo:.9g} to {x_hi:.9g} s) are neither relative to the header '
                f'stamp nor near it ({float(stamp_s):.9g} s); set deskew_stamp to start or '
                f'end to read them relative to the first or the last point'), kind='origin',
                **out)
    t_lo, t_hi = float(np.nanmin(t)), float(np.nanmax(t))
    eps = 0.01 * span
    stamp_at = 'start' if t_lo >= -eps else ('end' if t_hi <= eps else 'inside')
    return TimeDecoding(t, unit=unit, origin=origin, stamp_at=stamp_at, **out)


_WARNED: set = set()


def _warn_once(key: Tuple[str, ...], message: str) -> None:
    """Warn (``warnings.warn``) the first time only for ``key``, not for every scan."""
    if key in _WARNED:
        return
    _WARNED.add(key)
    warnings.warn(message + ' (warned once)', RuntimeWarning, stacklevel=3)


def _wants_times(with_times: Any) -> bool:
    """``with_times``: a bool, or a ``deskew`` value ('auto', 'true': yes; 'false': no)."""
    if isinstance(with_times, str):
        return with_times.strip().lower() not in ('false', '0', '')
    return bool(with_times)


def _packed_xyz(msg: Any, x: np.ndarray) -> Optional[np.ndarray]:
    """
    (N, 3) float64 in one pass when x, y, z are consecutive float32 (the common layout).

    ``x`` is the decoded column from :func:`cloud_fields` (a strided view of the message
    buffer, already validated), so y and z are read at the next two float32 addresses.
    Returns None for any other layout.
    """
    if x.dtype != np.dtype('<f4') or x.ndim != 1 or x.size == 0 \
            or x.strides[0] % 4 or x.strides[0] < 12:
        return None
    offsets = {str(f.name): (int(f.offset), int(f.datatype)) for f in msg.fields}
    ox = offsets['x'][0]
    if offsets.get('y') != (ox + 4, FLOAT32) or offsets.get('z') != (ox + 8, FLOAT32):
        return None
    xyz = np.lib.stride_tricks.as_strided(x, shape=(x.size, 3), strides=(x.strides[0], 4),
                                          writeable=False)
    return xyz.astype(np.float64)


def cloud_to_points(msg: Any, with_times: Any = True, time_field: Optional[str] = None
                    ) -> CloudData:
    """
    Decode a PointCloud2 to finite (N, 3) float64 points and optional per-point times.

    ``with_times`` is a bool or a ``deskew`` value ('false': no times). The time field is
    ``time_field``, else the one the ``deskew`` value names (``deskew_time_field``), else
    the first of :data:`TIME_FIELDS`; :func:`decode_times` reads it in whatever convention
    it is. Times that cannot be read (unknown type, all equal, no convention fits, a named
    field missing) leave ``times`` None with one warning per field and problem, never an
    error: the scan itself is still good.
    """
    stamp_s = stamp_to_sec(msg.header.stamp)
    names = ['x', 'y', 'z']
    table = _field_table(msg) if _wants_times(with_times) else {}
    wanted = time_field if time_field is not None else getattr(with_times, 'time_field', '')
    tfield = find_time_field(tuple(table), wanted or '') if table else None
    info = ''
    if table and tfield is None and wanted:
        info = (f'no time field {wanted!r} (fields: {", ".join(table)}); not deskewed')
        _warn_once(('missing', wanted), f'PointCloud2 has {info}')
    if tfield is not None and not table[tfield][1]:
        datatype = [int(f.datatype) for f in msg.fields if f.name == tfield][0]
        info = f'field {tfield!r} has unknown datatype {datatype}; not deskewed'
        _warn_once(('datatype', tfield, str(datatype)), f'per-point times: {info}')
        tfield = None
    if tfield is not None:
        names.append(tfield)
    cols = cloud_fields(msg, names, table or None)
    with np.errstate(invalid='ignore', over='ignore'):
        pts = _packed_xyz(msg, cols['x'])
        if pts is None:
            pts = np.column_stack([cols['x'].astype(np.float64), cols['y'].astype(np.float64),
                                   cols['z'].astype(np.float64)]) if cols['x'].size \
                else np.zeros((0, 3))
    num_raw = int(pts.shape[0])
    finite = np.isfinite(pts).all(axis=1)
    times = None
    if tfield is not None and num_raw:
        dec = decode_times(cols[tfield][finite], stamp_s, tfield,
                           stamp_ns=stamp_to_ns(msg.header.stamp))
        info = dec.describe()
        if dec.times is None:
            _warn_once(('times', tfield, dec.kind),
                       f'per-point times of {info}; such scans are not deskewed')
        else:
            times = np.full(num_raw, np.nan)
            times[finite] = dec.times
            finite &= np.isfinite(times)
            times = times[finite]
    if not finite.all():
        pts = pts[finite]
    return CloudData(points=pts, times=times, frame_id=str(msg.header.frame_id),
                     stamp_s=stamp_s, num_raw=num_raw, time_field=tfield, time_info=info)


def make_cloud(columns: Dict[str, np.ndarray], header: Any = None, cls: Any = None,
               field_cls: Any = None, dtype: Any = None) -> Any:
    """
    Build an unorganised PointCloud2 packing ``columns`` (name -> 1-D array) tightly in order.

    Each column keeps its dtype (float32, uint16, ...; or every column is cast to ``dtype``),
    as drivers lay out e.g. Velodyne's ``x y z intensity ring time`` (22-byte points,
    unaligned floats). ``cls`` and ``field_cls`` are the PointCloud2 and PointField classes
    (default rclpy's); ``header`` is required for classes without defaults (rosbags).
    """
    if cls is None:
        from sensor_msgs.msg import PointCloud2 as cls   # rclpy message, only if asked
    if field_cls is None:
        from sensor_msgs.msg import PointField as field_cls   # rclpy message, only if asked
    names = list(columns)
    cols = [np.asarray(columns[nm]).reshape(-1) for nm in names]
    if dtype is not None:
        cols = [c.astype(dtype, copy=False) for c in cols]
    n = cols[0].shape[0] if cols else 0
    formats = []
    for nm, c in zip(names, cols):
        if c.shape[0] != n:
            raise ValueError(f'field {nm!r} has {c.shape[0]} values, expected {n}')
        code = c.dtype.newbyteorder('<').str[1:] if c.dtype.byteorder == '>' else c.dtype.str[1:]
        if code not in DTYPE_POINTFIELDS:
            raise ValueError(f'field {nm!r} has dtype {c.dtype}, which PointField cannot hold '
                             f'(one of {", ".join(DTYPE_POINTFIELDS)})')
        formats.append('<' + code)
    dt = np.dtype({'names': names, 'formats': formats})
    arr = np.empty(n, dtype=dt)
    for nm, c in zip(names, cols):
        arr[nm] = c
    fields = [field_cls(name=nm, offset=dt.fields[nm][1],
                        datatype=DTYPE_POINTFIELDS[dt.fields[nm][0].str[1:]], count=1)
              for nm in names]
    raw = arr.tobytes()
    kw: Dict[str, Any] = dict(
        height=1, width=n, fields=fields, is_bigendian=False, point_step=dt.itemsize,
        row_step=dt.itemsize * n,
        # rosbags serializes uint8[] from numpy arrays, rclpy stores bytes as array('B')
        data=np.frombuffer(raw, dtype=np.uint8) if hasattr(cls, '__dataclass_fields__')
        else raw,
        is_dense=bool(all(np.isfinite(c).all() for c in cols if c.dtype.kind == 'f')))
    if header is not None:
        kw['header'] = header
    return cls(**kw)


def points_to_cloud(points: np.ndarray, header: Any = None, **extra: np.ndarray) -> Any:
    """Float32 PointCloud2 with ``x, y, z`` and any extra fields (e.g. residual, weight)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    fields = {'x': pts[:, 0], 'y': pts[:, 1], 'z': pts[:, 2]}
    fields.update(extra)
    return make_cloud(fields, header, dtype=np.float32)


# --------------------------------------------------------------------------- LaserScan
def scan_to_points(msg: Any, max_ranges: int = 1_000_000) -> CloudData:
    """
    Convert a LaserScan to (N, 3) points in the scan plane (z = 0), with per-beam times.

    Beams outside ``[range_min, range_max]`` or not finite are dropped (REP 117). Times are
    ``i * time_increment`` seconds after the header stamp.
    """
    ranges = np.asarray(msg.ranges, dtype=np.float64).reshape(-1)
    n = ranges.shape[0]
    if n > max_ranges:
        raise ValueError(f'LaserScan has {n} ranges (more than {max_ranges})')
    a0, inc = float(msg.angle_min), float(msg.angle_increment)
    if not (np.isfinite(a0) and np.isfinite(inc)):
        raise ValueError(f'LaserScan angle_min {a0} / angle_increment {inc} are not finite')
    if n > 1 and inc == 0.0:
        raise ValueError('LaserScan angle_increment is 0 with more than one range')
    rmin, rmax = float(msg.range_min), float(msg.range_max)
    angles = a0 + inc * np.arange(n)
    with np.errstate(invalid='ignore'):
        ok = np.isfinite(ranges) & (ranges >= rmin) & (ranges <= rmax)
    r, ang = ranges[ok], angles[ok]
    pts = np.column_stack([r * np.cos(ang), r * np.sin(ang), np.zeros(r.shape[0])])
    tinc = float(msg.time_increment)
    times = (np.arange(n)[ok] * tinc) if np.isfinite(tinc) and tinc != 0.0 else None
    return CloudData(points=pts, times=times, frame_id=str(msg.header.frame_id),
                     stamp_s=stamp_to_sec(msg.header.stamp), num_raw=n)


# --------------------------------------------------------------------------- poses
def matrix_to_quaternion(T: np.ndarray) -> np.ndarray:
    """Rotation of a 4x4 (or 3x3) as a unit quaternion (x, y, z, w), w >= 0."""
    return matrix_to_quat(np.asarray(T, dtype=float)[:3, :3])[0]


def matrix_to_pose(T: np.ndarray, pose: Any = None) -> Any:
    """4x4 -> geometry_msgs/Pose (filled in place when ``pose`` is given)."""
    if pose is None:
        from geometry_msgs.msg import Pose   # rclpy message, only if asked
        pose = Pose()
    T = np.asarray(T, dtype=float)
    q = matrix_to_quaternion(T)
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in T[:3, 3])
    (pose.orientation.x, pose.orientation.y, pose.orientation.z,
     pose.orientation.w) = (float(v) for v in q)
    return pose


def pose_to_matrix(pose: Any) -> np.ndarray:
    """geometry_msgs/Pose -> 4x4 (the quaternion is normalised; ValueError if it is zero)."""
    q = np.array([pose.orientation.x, pose.orientation.y, pose.orientation.z,
                  pose.orientation.w], dtype=float)
    norm = np.linalg.norm(q)
    if not np.isfinite(norm) or norm < 1e-9:
        raise ValueError(f'pose orientation {q.tolist()} is not a valid quaternion')
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(q / norm)[0]
    T[:3, 3] = (pose.position.x, pose.position.y, pose.position.z)
    if not np.isfinite(T).all():
        raise ValueError('pose position is not finite')
    return T


def covariance_to_ros(cov: Optional[np.ndarray]) -> list:
    """Core 6x6 covariance (rx ry rz tx ty tz) -> ROS row-major 36 (x y z rx ry rz)."""
    if cov is None:
        return [0.0] * 36
    c = np.asarray(cov, dtype=float)
    if c.shape != (6, 6) or not np.isfinite(c).all():
        return [0.0] * 36
    perm = [3, 4, 5, 0, 1, 2]
    return [float(v) for v in c[np.ix_(perm, perm)].reshape(-1)]


# --------------------------------------------------------------------------- markers
def motion_markers(points: np.ndarray, displacement: np.ndarray, stamp: Any, frame_id: str,
                   max_markers: int, array_cls: Any = None, marker_cls: Any = None,
                   point_cls: Any = None) -> Any:
    """
    Build a MarkerArray of displacement arrows (at most ``max_markers``, evenly spaced rows).

    The first marker deletes the previous arrows. Arrows are coloured from blue (no motion)
    to red (the largest displacement) and scaled with it. The classes (default rclpy's
    MarkerArray, Marker and Point) must construct without arguments.
    """
    if array_cls is None:
        from visualization_msgs.msg import MarkerArray as array_cls   # rclpy, only if asked
    if marker_cls is None:
        from visualization_msgs.msg import Marker as marker_cls   # rclpy, only if asked
    if point_cls is None:
        from geometry_msgs.msg import Point as point_cls   # rclpy message, only if asked
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    displacement = np.asarray(displacement, dtype=float).reshape(-1, 3)
    mag = np.linalg.norm(displacement, axis=1)
    markers = array_cls()
    clear = marker_cls()
    clear.action = marker_cls.DELETEALL
    markers.markers.append(clear)
    n = points.shape[0]
    step = max(1, n // int(max_markers))
    scale = float(mag.max()) if mag.size and mag.max() > 0 else 1.0
    for i, idx in enumerate(range(0, n, step)):
        m = marker_cls()
        m.header.stamp = stamp
        m.header.frame_id = frame_id
        m.ns = 'motion'
        m.id = i
        m.type = marker_cls.ARROW
        m.action = marker_cls.ADD
        p0, d = points[idx], displacement[idx]
        m.points = [point_cls(x=float(p0[0]), y=float(p0[1]), z=float(p0[2])),
                    point_cls(x=float(p0[0] + d[0]), y=float(p0[1] + d[1]),
                              z=float(p0[2] + d[2]))]
        m.scale.x, m.scale.y, m.scale.z = 0.2 * scale / 10, 0.4 * scale / 10, 0.0
        m.color.r = float(mag[idx] / scale)
        m.color.b = 1.0 - m.color.r
        m.color.a = 1.0
        m.pose.orientation.w = 1.0
        markers.markers.append(m)
    return markers
