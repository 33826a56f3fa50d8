"""
Bags in and out with the pure-Python ``rosbags`` library (no ``ros2 bag`` needed).

- :func:`read_scans` decodes PointCloud2 or LaserScan messages from a rosbag2 (sqlite3 or
  mcap) or a ROS 1 ``.bag`` with the duck-typed converters of
  :mod:`rangereg_ros.messages` (the ones the node uses), so offline tools see exactly
  what the node sees.
- :func:`iter_raw` yields serialized ROS 2 (CDR) messages; ROS 1 messages are converted
  field by field to their ROS 2 definitions (``Header.seq`` is dropped).
- :func:`write_bag` and the ``*_message`` builders write bags (the simulator, tests).
- :class:`BagPlayer` publishes a bag onto ROS topics with the recorded timing, publishing the
  serialized bytes as they are (``Publisher.publish(bytes)``); rclpy is imported only here.

Every problem with a bag (missing, truncated, no such topic, unsupported type) raises
:class:`BagError` (a ``FileFormatError``) or ``FileNotFoundError`` with one readable line.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
import importlib
from pathlib import Path
import sys
import time
from typing import Any, Callable, Dict, Iterator, List, Optional, Sequence, Tuple
import warnings

import numpy as np

from rangereg_ros.core.types import FileFormatError

POINTCLOUD2 = 'sensor_msgs/msg/PointCloud2'
LASERSCAN = 'sensor_msgs/msg/LaserScan'
SCAN_TYPES = (POINTCLOUD2, LASERSCAN)

_NUMPY_TO_POINTFIELD = {'i1': 1, 'u1': 2, 'i2': 3, 'u2': 4, 'i4': 5, 'u4': 6, 'f4': 7, 'f8': 8}


class BagError(FileFormatError):
    """A bag cannot be read: not a bag, truncated, no such topic or unsupported type."""


@dataclass
class BagScan:
    """One decoded scan of a bag."""

    index: int
    topic: str
    msgtype: str
    stamp_s: float                 # header stamp [s]
    log_time_ns: int               # when it was recorded
    points: np.ndarray             # (N, 3) float64, finite, sensor frame
    times: Optional[np.ndarray]    # (N,) s relative to the stamp, or None
    frame_id: str


def _typestore(name: str = 'ros2'):
    from rosbags.typesys import get_typestore, Stores
    return get_typestore(Stores.ROS2_JAZZY if name == 'ros2' else Stores.ROS1_NOETIC)


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------

def bag_path(path) -> Path:
    """Normalise a bag path: a rosbag2 folder (or a file inside it) or a ROS 1 ``.bag``."""
    p = Path(path).expanduser()
    if not p.exists():
        raise FileNotFoundError(2, 'No such file or directory', str(p))
    if p.is_file() and p.suffix in ('.db3', '.mcap') and (p.parent / 'metadata.yaml').is_file():
        return p.parent
    if p.is_dir() and not (p / 'metadata.yaml').is_file():
        raise BagError(f'{p}: not a rosbag2 folder (no metadata.yaml)')
    if p.is_file() and p.suffix != '.bag':
        raise BagError(f'{p}: not a bag (expected a rosbag2 folder or a ROS 1 .bag file)')
    return p


def is_bag(path) -> bool:
    p = Path(path)
    if p.is_dir():
        return (p / 'metadata.yaml').is_file()
    in_bag = p.suffix in ('.db3', '.mcap') and (p.parent / 'metadata.yaml').is_file()
    return p.is_file() and (p.suffix == '.bag' or in_bag)


class _Bag:
    """An open bag (rosbags AnyReader) with our error wording."""

    def __init__(self, path) -> None:
        from rosbags.highlevel import AnyReader
        self.path = bag_path(path)
        self.ros1 = self.path.is_file()
        try:
            self.reader = AnyReader([self.path], default_typestore=_typestore('ros2'))
            self.reader.open()
        except Exception as err:   # rosbags raises several unrelated types here
            raise BagError(f'{self.path}: cannot open bag ({_why(err)})') from None

    def close(self) -> None:
        try:
            self.reader.close()
        except Exception:   # pragma: no cover - closing a broken bag
            pass

    def __enter__(self) -> '_Bag':
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def topics(self) -> Dict[str, str]:
        return {c.topic: c.msgtype for c in self.reader.connections}

    def connections(self, topics: Optional[Sequence[str]]):
        conns = list(self.reader.connections)
        if topics:
            known = self.topics
            missing = [t for t in topics if t not in known]
            if missing:
                raise BagError(f'{self.path}: no topic {", ".join(missing)} in the bag; it has '
                               + ', '.join(f'{t} ({m})' for t, m in sorted(known.items())))
            conns = [c for c in conns if c.topic in topics]
        return conns

    def messages(self, conns, start_ns: Optional[int] = None):
        """Yield (connection, log time ns, raw) in log-time order; truncation -> BagError."""
        count = 0
        try:
            for conn, t, raw in self.reader.messages(connections=conns, start=start_ns):
                count += 1
                yield conn, t, raw
        except BagError:
            raise
        except Exception as err:
            raise BagError(f'{self.path}: bag is truncated or corrupt after {count} '
                           f'message(s) ({_why(err)})') from None

    def deserialize(self, raw, msgtype: str):
        return self.reader.deserialize(raw, msgtype)

    def start_ns(self) -> int:
        return int(self.reader.start_time)

    def end_ns(self) -> int:
        return int(self.reader.end_time)


def _why(err: Exception) -> str:
    msg = str(err).strip().splitlines()[0] if str(err).strip() else ''
    return f'{type(err).__name__}: {msg}' if msg else type(err).__name__


def bag_topics(path) -> Dict[str, str]:
    """``{topic: msgtype}`` of a bag."""
    with _Bag(path) as bag:
        return bag.topics


def scan_topic(topics: Dict[str, str], topic: Optional[str], path='') -> Tuple[str, str]:
    """Pick the scan topic: the one given (checked), or the only PointCloud2/LaserScan one."""
    if topic:
        if topic not in topics:
            raise BagError(f'{path}: no topic {topic} in the bag; it has '
                           + ', '.join(f'{t} ({m})' for t, m in sorted(topics.items())))
        if topics[topic] not in SCAN_TYPES:
            raise BagError(f'{path}: topic {topic} has type {topics[topic]}, which is not '
                           f'supported (PointCloud2 or LaserScan)')
        return topic, topics[topic]
    scans = sorted(t for t, m in topics.items() if m in SCAN_TYPES)
    if not scans:
        raise BagError(f'{path}: no PointCloud2 or LaserScan topic in the bag; it has '
                       + (', '.join(f'{t} ({m})' for t, m in sorted(topics.items()))
                          or 'no topics'))
    if len(scans) > 1:
        raise BagError(f'{path}: several scan topics ({", ".join(scans)}); choose one with '
                       '--topic')
    return scans[0], topics[scans[0]]


def decode_scan(msg: Any, msgtype: str, with_times: bool = True):
    """PointCloud2 / LaserScan (rclpy or rosbags message) -> messages.CloudData."""
    from rangereg_ros import messages
    if msgtype == LASERSCAN:
        return messages.scan_to_points(msg)
    if msgtype == POINTCLOUD2:
        return messages.cloud_to_points(msg, with_times=with_times)
    raise BagError(f'unsupported message type {msgtype} (PointCloud2 or LaserScan)')


def read_scans(path, topic: Optional[str] = None, with_times: bool = True,
               on_skip: Optional[Callable[[int, str], None]] = None) -> Iterator[BagScan]:
    """
    Decode the scans of one topic of a bag, in recording order.

    A message that does not decode is skipped with a warning (``on_skip(index, reason)`` when
    given, else :func:`warnings.warn`); the other scans still count.
    """
    with _Bag(path) as bag:
        name, msgtype = scan_topic(bag.topics, topic, bag.path)
        for i, (conn, t, raw) in enumerate(bag.messages(bag.connections([name]))):
            try:
                msg = bag.deserialize(raw, conn.msgtype)
                data = decode_scan(msg, conn.msgtype, with_times)
            except (ValueError, TypeError, AttributeError, KeyError, IndexError) as err:
                reason = f'{name} message {i}: cannot decode ({_why(err)}); skipped'
                if on_skip is not None:
                    on_skip(i, reason)
                else:
                    warnings.warn(reason, stacklevel=2)
                continue
            yield BagScan(index=i, topic=name, msgtype=conn.msgtype, stamp_s=data.stamp_s,
                          log_time_ns=int(t), points=data.points, times=data.times,
                          frame_id=data.frame_id)


def read_poses(path, topic: str = '/ground_truth') -> Tuple[np.ndarray, np.ndarray]:
    """Stamps (K,) and poses (K, 4, 4) of a PoseStamped / Odometry topic of a bag."""
    from rangereg_ros.messages import pose_to_matrix, stamp_to_sec
    stamps, poses = [], []
    with _Bag(path) as bag:
        for conn, _, raw in bag.messages(bag.connections([topic])):
            msg = bag.deserialize(raw, conn.msgtype)
            pose = msg.pose.pose if hasattr(msg.pose, 'pose') else msg.pose
            stamps.append(stamp_to_sec(msg.header.stamp))
            poses.append(pose_to_matrix(pose))
    return np.array(stamps), np.array(poses).reshape(-1, 4, 4)


def to_ros2(msg: Any, typestore=None) -> Any:
    """Rebuild a (ROS 1) rosbags message with the ROS 2 definitions of the same type."""
    ts = typestore or _typestore('ros2')
    name = msg.__msgtype__
    if name not in ts.types:
        raise BagError(f'message type {name} has no ROS 2 definition')
    cls = ts.types[name]
    kw = {}
    for f in dataclasses.fields(cls):
        v = getattr(msg, f.name)
        if hasattr(v, '__msgtype__'):
            v = to_ros2(v, ts)
        elif isinstance(v, list) and v and hasattr(v[0], '__msgtype__'):
            v = [to_ros2(x, ts) for x in v]
        kw[f.name] = v
    return cls(**kw)


def iter_raw(path, topics: Optional[Sequence[str]] = None, start_s: float = 0.0
             ) -> Iterator[Tuple[str, str, int, bytes]]:
    """(topic, msgtype, log time ns, CDR bytes) in recording order, ``start_s`` skipped."""
    ts2 = _typestore('ros2')
    with _Bag(path) as bag:
        start_ns = bag.start_ns() + int(round(start_s * 1e9)) if start_s > 0 else None
        for conn, t, raw in bag.messages(bag.connections(topics), start_ns):
            if bag.ros1:
                msg = to_ros2(bag.deserialize(raw, conn.msgtype), ts2)
                data = bytes(ts2.serialize_cdr(msg, conn.msgtype))
            else:
                data = bytes(raw)
            yield conn.topic, conn.msgtype, int(t), data


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------

def _header(ts, stamp_s: float, frame_id: str):
    ns = int(round(stamp_s * 1e9))
    Time = ts.types['builtin_interfaces/msg/Time']
    stamp = Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
    H = ts.types['std_msgs/msg/Header']
    if 'seq' in {f.name for f in dataclasses.fields(H)}:
        return H(seq=0, stamp=stamp, frame_id=frame_id)
    return H(stamp=stamp, frame_id=frame_id)


def cloud_message(ts, stamp_s: float, frame_id: str, columns: Dict[str, np.ndarray]):
    """
    Build an unorganised PointCloud2 packing ``columns`` (name -> 1-D array) tightly in order.

    Each column keeps its dtype (float32, uint16, ...), as drivers lay out e.g. Velodyne's
    ``x y z intensity ring time`` (22-byte points, unaligned floats).
    """
    names = list(columns)
    cols = [np.asarray(columns[n]).reshape(-1) for n in names]
    n = cols[0].shape[0] if cols else 0
    dt = np.dtype([(nm, c.dtype.newbyteorder('<') if c.dtype.byteorder == '>' else c.dtype)
                   for nm, c in zip(names, cols)])
    arr = np.empty(n, dtype=dt)
    for nm, c in zip(names, cols):
        if c.shape[0] != n:
            raise ValueError(f'column {nm!r} has {c.shape[0]} values, expected {n}')
        arr[nm] = c
    PF = ts.types['sensor_msgs/msg/PointField']
    fields = [PF(name=nm, offset=dt.fields[nm][1],
                 datatype=_NUMPY_TO_POINTFIELD[dt.fields[nm][0].str[1:]], count=1)
              for nm in names]
    return ts.types[POINTCLOUD2](
        header=_header(ts, stamp_s, frame_id), height=1, width=n, fields=fields,
        is_bigendian=False, point_step=dt.itemsize, row_step=dt.itemsize * n,
        data=np.frombuffer(arr.tobytes(), dtype=np.uint8),
        is_dense=bool(all(np.isfinite(c).all() for c in cols if c.dtype.kind == 'f')))


def laserscan_message(ts, stamp_s: float, frame_id: str, angle_min: float,
                      angle_increment: float, ranges: np.ndarray, range_min: float,
                      range_max: float, intensities: Optional[np.ndarray] = None,
                      scan_time: float = 0.0, time_increment: float = 0.0):
    r = np.asarray(ranges, dtype=np.float32)
    inten = np.asarray(intensities if intensities is not None else [], dtype=np.float32)
    return ts.types[LASERSCAN](
        header=_header(ts, stamp_s, frame_id), angle_min=float(angle_min),
        angle_max=float(angle_min + angle_increment * (r.size - 1)),
        angle_increment=float(angle_increment), time_increment=float(time_increment),
        scan_time=float(scan_time), range_min=float(range_min), range_max=float(range_max),
        ranges=r, intensities=inten)


def pose_message(ts, stamp_s: float, frame_id: str, T: np.ndarray):
    from rangereg_ros.core.geometry import matrix_to_quat
    q = matrix_to_quat(np.asarray(T)[None, :3, :3])[0]
    Point = ts.types['geometry_msgs/msg/Point']
    Quaternion = ts.types['geometry_msgs/msg/Quaternion']
    P = Point(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3]))
    Q = Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))
    return ts.types['geometry_msgs/msg/PoseStamped'](
        header=_header(ts, stamp_s, frame_id),
        pose=ts.types['geometry_msgs/msg/Pose'](position=P, orientation=Q))


STORAGES = ('sqlite3', 'mcap', 'ros1')


def write_bag(path, records, storage: str = 'sqlite3', typestore=None) -> int:
    """
    Write ``(topic, msgtype, log_time_ns, message)`` records; returns the message count.

    ``storage``: ``sqlite3`` or ``mcap`` (rosbag2, metadata version 9) or ``ros1`` (a ROS 1
    ``.bag``; build the messages with the ROS 1 typestore, ``typestore('ros1')``).
    """
    if storage not in STORAGES:
        raise ValueError(f'unknown storage {storage!r}; choose one of {", ".join(STORAGES)}')
    p = Path(path)
    if p.exists():
        raise FileExistsError(17, 'File exists (choose a new output path)', str(p))
    ts = typestore or _typestore('ros1' if storage == 'ros1' else 'ros2')
    conns: Dict[Tuple[str, str], Any] = {}
    n = 0
    if storage == 'ros1':
        from rosbags.rosbag1 import Writer as Writer1
        with Writer1(p) as w:
            for topic, msgtype, t_ns, msg in records:
                key = (topic, msgtype)
                if key not in conns:
                    conns[key] = w.add_connection(topic, msgtype, typestore=ts)
                w.write(conns[key], int(t_ns), bytes(ts.serialize_ros1(msg, msgtype)))
                n += 1
        return n
    from rosbags.rosbag2 import StoragePlugin, Writer
    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    with Writer(p, version=9, storage_plugin=plugin) as w:
        for topic, msgtype, t_ns, msg in records:
            key = (topic, msgtype)
            if key not in conns:
                conns[key] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[key], int(t_ns), bytes(ts.serialize_cdr(msg, msgtype)))
            n += 1
    return n


def typestore(kind: str = 'ros2'):
    """Return the rosbags typestore for ``ros2`` (Jazzy) or ``ros1`` (Noetic) bags."""
    return _typestore(kind)


# --------------------------------------------------------------------------------------------
# Playback into ROS
# --------------------------------------------------------------------------------------------

def message_class(msgtype: str):
    """Return the rclpy message class of ``pkg/msg/Name`` (ImportError naming it if absent)."""
    pkg, kind, name = msgtype.split('/')
    try:
        return getattr(importlib.import_module(f'{pkg}.{kind}'), name)
    except (ImportError, AttributeError):
        raise ImportError(f'message type {msgtype} is not available to rclpy') from None


def parse_remaps(remaps: Sequence[str]) -> Dict[str, str]:
    out = {}
    for r in remaps or ():
        if ':=' not in r:
            raise ValueError(f'remap {r!r} must look like FROM:=TO')
        a, b = r.split(':=', 1)
        if not a or not b:
            raise ValueError(f'remap {r!r} must look like FROM:=TO')
        out[a] = b
    return out


class BagPlayer:
    """
    Publish a bag's messages on ROS topics with the recorded timing.

    Parameters
    ----------
    path : bag path (rosbag2 folder or ROS 1 ``.bag``).
    topics : topics to play (default: all with a type rclpy knows).
    rate : playback speed factor (2.0 plays twice as fast).
    loop : start over at the end (until ``max_loops``).
    clock : publish ``/clock`` (rosgraph_msgs/Clock) with the bag time, at ``clock_hz``.
    start : skip the first ``start`` seconds of the bag.
    remap : ``{from_topic: to_topic}``.
    context : rclpy context (default: the global one, which must be initialised).

    """

    def __init__(self, path, topics: Optional[Sequence[str]] = None, rate: float = 1.0,
                 loop: bool = False, clock: bool = False, start: float = 0.0,
                 remap: Optional[Dict[str, str]] = None, context=None,
                 node_name: str = 'rangereg_player', clock_hz: float = 100.0,
                 max_loops: Optional[int] = None) -> None:
        import rclpy
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        if not rate > 0:
            raise ValueError(f'rate must be > 0, got {rate}')
        if start < 0:
            raise ValueError(f'start must be >= 0, got {start}')
        self.path = bag_path(path)
        self.rate, self.loop, self.start = float(rate), bool(loop), float(start)
        self.clock_hz = float(clock_hz)
        self.max_loops = max_loops
        self.remap = dict(remap or {})
        with _Bag(self.path) as bag:
            known = bag.topics
            self.bag_start_ns = bag.start_ns()
            self.bag_end_ns = bag.end_ns()
            bag.connections(topics)            # raises on a missing topic
        selected = list(topics) if topics else sorted(known)
        self.node = rclpy.create_node(node_name, context=context,
                                      start_parameter_services=False)
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
        self.publishers: Dict[str, Any] = {}
        self.skipped_types: Dict[str, str] = {}
        for t in selected:
            try:
                cls = message_class(known[t])
            except ImportError as err:
                if topics:
                    raise BagError(f'{self.path}: topic {t}: {err}') from None
                self.skipped_types[t] = known[t]
                continue
            self.publishers[t] = self.node.create_publisher(cls, self.remap.get(t, t), qos)
        if not self.publishers:
            raise BagError(f'{self.path}: nothing to play (no topic with a known type)')
        self.topics = list(self.publishers)
        self._clock_pub = None
        if clock:
            from rosgraph_msgs.msg import Clock
            self._clock_pub = self.node.create_publisher(Clock, '/clock', 10)
            self._Clock = Clock
        self.published = 0

    @property
    def duration_s(self) -> float:
        return max(0.0, (self.bag_end_ns - self.bag_start_ns) / 1e9 - self.start)

    def wait_for_subscribers(self, timeout: float = 5.0,
                             topics: Optional[Sequence[str]] = None) -> List[str]:
        """Wait until each topic has a subscriber; returns the topics still without one."""
        wanted = [t for t in (topics or self.topics) if t in self.publishers]
        deadline = time.monotonic() + timeout
        while True:
            missing = [t for t in wanted if self.publishers[t].get_subscription_count() == 0]
            if not missing or time.monotonic() >= deadline:
                return missing
            time.sleep(0.02)

    def _publish_clock(self, bag_ns: int) -> None:
        if self._clock_pub is None:
            return
        msg = self._Clock()
        msg.clock.sec = int(bag_ns // 1_000_000_000)
        msg.clock.nanosec = int(bag_ns % 1_000_000_000)
        self._clock_pub.publish(msg)

    def _sleep_until(self, wall: float, bag0_ns: int, wall0: float) -> None:
        while True:
            now = time.monotonic()
            if now >= wall:
                return
            if self._clock_pub is not None:
                self._publish_clock(bag0_ns + int((now - wall0) * self.rate * 1e9))
                time.sleep(min(wall - now, 1.0 / self.clock_hz))
            else:
                time.sleep(min(wall - now, 0.1))

    def play(self, progress: Optional[Callable[['BagPlayer', float], None]] = None) -> int:
        """Publish until the end (or forever with ``loop``); returns messages published."""
        loops = 0
        while True:
            wall0 = time.monotonic()
            bag0 = self.bag_start_ns + int(round(self.start * 1e9))
            for topic, _, t_ns, data in iter_raw(self.path, self.topics, self.start):
                self._sleep_until(wall0 + (t_ns - bag0) / 1e9 / self.rate, bag0, wall0)
                self._publish_clock(t_ns)
                self.publishers[topic].publish(data)
                self.published += 1
                if progress is not None:
                    progress(self, (t_ns - bag0) / 1e9)
            loops += 1
            if not self.loop or (self.max_loops is not None and loops >= self.max_loops):
                return self.published

    def close(self) -> None:
        self.node.destroy_node()


def progress_printer(stream=None, every_s: float = 0.5):
    r"""Make a ``progress`` callback printing ``\r`` lines: messages, bag time, percent."""
    stream = stream or sys.stderr
    state = {'last': 0.0}

    def show(player: BagPlayer, bag_t: float) -> None:
        now = time.monotonic()
        if now - state['last'] < every_s:
            return
        state['last'] = now
        total = player.duration_s
        pct = 100.0 * bag_t / total if total > 0 else 100.0
        stream.write(f'\r[play] {player.published} msgs  {bag_t:7.2f} / {total:.2f} s '
                     f'({pct:5.1f} %)')
        stream.flush()
    return show
