"""
Bags in and out with the pure-Python ``rosbags`` library (no ``ros2 bag`` needed).

- :func:`read_scans` decodes PointCloud2 or LaserScan messages from a rosbag2 (sqlite3 or
  mcap) or a ROS 1 ``.bag`` with the duck-typed converters of
  :mod:`rangereg_ros.messages` (the ones the node uses), so offline tools see exactly
  what the node sees.
- :func:`iter_raw` yields serialized ROS 2 (CDR) messages; ROS 1 messages are converted
  field by field to their ROS 2 definitions (``Header.seq`` is dropped).
- :func:`write_bag` and the ``*_message`` builders (rosbags classes of a typestore, built by
  the same :mod:`rangereg_ros.messages` builders as the node's messages) write bags.

Playing a bag onto ROS topics is :class:`rangereg_ros.ros.player.BagPlayer`; this module
needs no ROS client library.

Every problem with a bag (missing, truncated, no such topic, unsupported type) raises
:class:`BagError` (a ``FileFormatError``) or ``FileNotFoundError`` with one readable line.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, Iterator, Optional, Sequence, Tuple
import warnings

import numpy as np
from rangereg_ros import messages
from rangereg_ros.core.types import FileFormatError
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores

POINTCLOUD2 = 'sensor_msgs/msg/PointCloud2'
LASERSCAN = 'sensor_msgs/msg/LaserScan'
SCAN_TYPES = (POINTCLOUD2, LASERSCAN)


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


def typestore(kind: str = 'ros2'):
    """Return the rosbags typestore for ``ros2`` (Jazzy) or ``ros1`` (Noetic) bags."""
    return get_typestore(Stores.ROS2_JAZZY if kind == 'ros2' else Stores.ROS1_NOETIC)


_typestore = typestore   # write_bag's ``typestore`` argument shadows the function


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


class Bag:
    """An open bag (rosbags AnyReader) with this module's error wording."""

    def __init__(self, path) -> None:
        self.path = bag_path(path)
        self.ros1 = self.path.is_file()
        try:
            self.reader = AnyReader([self.path], default_typestore=typestore('ros2'))
            self.reader.open()
        except Exception as err:   # rosbags raises several unrelated types here
            raise BagError(f'{self.path}: cannot open bag ({_why(err)})') from None

    def close(self) -> None:
        try:
            self.reader.close()
        except Exception:   # pragma: no cover - closing a broken bag
            pass

    def __enter__(self) -> 'Bag':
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

    def message_count(self, topic: str) -> int:
        return sum(c.msgcount for c in self.reader.connections if c.topic == topic)

    def start_ns(self) -> int:
        return int(self.reader.start_time)

    def end_ns(self) -> int:
        return int(self.reader.end_time)


def _why(err: Exception) -> str:
    msg = str(err).strip().splitlines()[0] if str(err).strip() else ''
    return f'{type(err).__name__}: {msg}' if msg else type(err).__name__


def bag_topics(path) -> Dict[str, str]:
    """``{topic: msgtype}`` of a bag."""
    with Bag(path) as bag:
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
    with Bag(path) as bag:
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


def scan_count(path, topic: Optional[str] = None) -> Tuple[str, int]:
    """Return the scan topic (as :func:`read_scans` picks it) and its message count."""
    with Bag(path) as bag:
        name, _ = scan_topic(bag.topics, topic, bag.path)
        return name, bag.message_count(name)


def read_poses(path, topic: str = '/ground_truth') -> Tuple[np.ndarray, np.ndarray]:
    """Stamps (K,) and poses (K, 4, 4) of a PoseStamped / Odometry topic of a bag."""
    stamps, poses = [], []
    with Bag(path) as bag:
        for conn, _, raw in bag.messages(bag.connections([topic])):
            msg = bag.deserialize(raw, conn.msgtype)
            pose = msg.pose.pose if hasattr(msg.pose, 'pose') else msg.pose
            stamps.append(messages.stamp_to_sec(msg.header.stamp))
            poses.append(messages.pose_to_matrix(pose))
    return np.array(stamps), np.array(poses).reshape(-1, 4, 4)


def to_ros2(msg: Any, ts=None) -> Any:
    """Rebuild a (ROS 1) rosbags message with the ROS 2 definitions of the same type."""
    ts = ts or typestore('ros2')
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
    ts2 = typestore('ros2')
    with Bag(path) as bag:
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
    return messages.make_header(stamp_s, frame_id, ts.types['std_msgs/msg/Header'],
                                ts.types['builtin_interfaces/msg/Time'])


def cloud_message(ts, stamp_s: float, frame_id: str, columns: Dict[str, np.ndarray]):
    """Build a PointCloud2 of typestore ``ts`` from ``columns`` (see messages.make_cloud)."""
    return messages.make_cloud(columns, _header(ts, stamp_s, frame_id), ts.types[POINTCLOUD2],
                               ts.types['sensor_msgs/msg/PointField'])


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
    q = messages.matrix_to_quaternion(T)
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
    if storage == 'ros1':
        writer, serialize = Writer1(p), ts.serialize_ros1
    else:
        plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
        writer, serialize = Writer(p, version=9, storage_plugin=plugin), ts.serialize_cdr
    conns: Dict[Tuple[str, str], Any] = {}
    n = 0
    with writer as w:
        for topic, msgtype, t_ns, msg in records:
            key = (topic, msgtype)
            if key not in conns:
                conns[key] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[key], int(t_ns), bytes(serialize(msg, msgtype)))
            n += 1
    return n
