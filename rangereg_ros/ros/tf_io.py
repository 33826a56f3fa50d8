"""
TF for the node: extrinsics read from ``/tf_static``, poses written to ``/tf``.

Where tf2_ros is importable (a real ROS 2 install) :func:`make_extrinsics` uses its
``Buffer`` and a static-only ``TransformListener``; otherwise (PyPI-only environments, where
tf2 does not exist) :class:`StaticTransforms` subscribes to ``/tf_static`` itself (reliable,
transient-local, depth 100, as tf2_ros' static listener) and keeps the transforms in the
pure :class:`rangereg_ros.odometry.frames.TransformTree`, which refuses loops, NaN and
non-unit quaternions with a reason that is logged. Both answer ``lookup(target, source)``
with ``T_target_source`` or None, ``explain`` with the reason and ``wait`` until a deadline.

Both need tf2_msgs/TFMessage; where it is missing (``make`` generates it here) the node runs
without TF, with one warning.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Callable, Iterable, Optional, Tuple

from geometry_msgs.msg import TransformStamped
import numpy as np
from rangereg_ros import messages
from rangereg_ros.core.geometry import quat_to_matrix
from rangereg_ros.odometry.frames import frame_name, FrameError, TransformTree
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

try:
    from tf2_msgs.msg import TFMessage
except ImportError:   # PyPI-only ROS without the generated package
    TFMessage = None

#: tf2_ros' static QoS: every late joiner gets the latest transforms of every publisher.
STATIC_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                        reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)
TF_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                    reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.VOLATILE)
MISSING_TF2_MSGS = ('tf2_msgs is not importable (run `make build`, which generates it, and '
                    'source install/setup.bash)')


def transform_to_parts(tf: Any) -> Tuple[Tuple[float, ...], Tuple[float, ...]]:
    """geometry_msgs/Transform -> ((x, y, z), (qx, qy, qz, qw))."""
    t, q = tf.translation, tf.rotation
    return (t.x, t.y, t.z), (q.x, q.y, q.z, q.w)


def fill_transform(T: np.ndarray, tf: Any) -> Any:
    """Write a 4x4 into a geometry_msgs/Transform (in place) and return it."""
    q = messages.matrix_to_quaternion(T)
    tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in T[:3, 3])
    tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = (float(v) for v in q)
    return tf


def transform_to_matrix(tf: Any) -> np.ndarray:
    """geometry_msgs/Transform -> 4x4 ``T`` (the quaternion is normalised)."""
    t, q = transform_to_parts(tf)
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(np.asarray(q, dtype=float))[0]
    T[:3, 3] = t
    return T


def tf_message(transforms: Iterable[Tuple[str, str, np.ndarray]], stamp: Any = None) -> Any:
    """``(parent, child, T_parent_child)`` triples -> one tf2_msgs/TFMessage stamped ``stamp``."""
    msg = TFMessage()
    for parent, child, T in transforms:
        ts = TransformStamped(child_frame_id=child)
        ts.header.frame_id = parent
        if stamp is not None:
            ts.header.stamp = stamp
        fill_transform(T, ts.transform)
        msg.transforms.append(ts)
    return msg


class _Waitable:
    """``wait``: poll ``lookup`` until it answers, the deadline passes or ``cancelled()``."""

    def __init__(self) -> None:
        self._cond = threading.Condition()

    def _changed(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def lookup(self, target: str, source: str) -> Optional[np.ndarray]:
        raise NotImplementedError

    def wait(self, target: str, source: str, deadline: float,
             cancelled: Callable[[], bool] = lambda: False) -> Optional[np.ndarray]:
        """Block until ``lookup(target, source)`` succeeds or ``time.monotonic() > deadline``."""
        while True:
            T = self.lookup(target, source)
            left = deadline - time.monotonic()
            if T is not None or left <= 0 or cancelled():
                return T
            with self._cond:
                self._cond.wait(min(left, 0.05))


class StaticTransforms(_Waitable):
    """``/tf_static`` into a :class:`TransformTree` (no tf2 needed)."""

    backend = 'tf_static subscription (rangereg_ros TransformTree)'

    def __init__(self, node: Any) -> None:
        super().__init__()
        self._node = node
        self._lock = threading.Lock()
        self.tree = TransformTree()
        self.rejected = []          # (parent, child, reason), newest last (tests, diagnostics)
        self.available = TFMessage is not None
        if self.available:
            self._sub = node.create_subscription(TFMessage, '/tf_static', self.on_message,
                                                 STATIC_QOS)

    def on_message(self, msg: Any) -> None:
        """Take every usable transform of one TFMessage; log and skip the others."""
        with self._lock:
            for ts in msg.transforms:
                parent, child = ts.header.frame_id, ts.child_frame_id
                try:
                    self.tree.set_transform(parent, child, *transform_to_parts(ts.transform))
                except FrameError as err:
                    self.rejected.append((parent, child, str(err)))
                    del self.rejected[:-20]
                    self._node.get_logger().warning(f'/tf_static: {err}; ignored')
        self._changed()

    def lookup(self, target: str, source: str) -> Optional[np.ndarray]:
        with self._lock:
            return self.tree.lookup(target, source)

    def explain(self, target: str, source: str) -> str:
        if not self.available:
            return MISSING_TF2_MSGS
        with self._lock:
            return self.tree.explain(target, source) or 'no transform yet'


class Tf2Transforms(_Waitable):
    """The real tf2 buffer with a static-only listener (where tf2_ros is installed)."""

    backend = 'tf2_ros.Buffer'
    available = True

    def __init__(self, node: Any, tf2_ros: Any) -> None:
        super().__init__()
        import rclpy.time
        self._tf2 = tf2_ros
        self._time = rclpy.time.Time()
        self.buffer = tf2_ros.Buffer()
        try:
            self._listener = tf2_ros.TransformListener(self.buffer, node, static_only=True)
        except TypeError:       # older tf2_ros without static_only
            self._listener = tf2_ros.TransformListener(self.buffer, node)

    def _get(self, target: str, source: str) -> np.ndarray:
        ts = self.buffer.lookup_transform(frame_name(target), frame_name(source), self._time)
        return transform_to_matrix(ts.transform)

    def lookup(self, target: str, source: str) -> Optional[np.ndarray]:
        try:
            return self._get(target, source)
        except self._tf2.TransformException:
            return None

    def explain(self, target: str, source: str) -> str:
        try:
            self._get(target, source)
        except self._tf2.TransformException as err:
            return str(err)
        return ''


def make_extrinsics(node: Any):
    """Return :class:`Tf2Transforms` when tf2_ros imports, else :class:`StaticTransforms`."""
    try:
        import tf2_ros
    except ImportError:
        return StaticTransforms(node)
    return Tf2Transforms(node, tf2_ros)


class TfBroadcaster:
    """Publish ``T_parent_child`` transforms on ``/tf`` (never backwards in time)."""

    def __init__(self, node: Any) -> None:
        self.available = TFMessage is not None
        self._pub = node.create_publisher(TFMessage, '/tf', TF_QOS) if self.available else None
        self.last_stamp_ns = -1

    def send(self, stamp: Any, transforms: Iterable[Tuple[str, str, np.ndarray]]) -> bool:
        """Publish one TFMessage stamped ``stamp``; False (nothing sent) if not newer."""
        ns = messages.stamp_to_ns(stamp)
        if self._pub is None or ns <= self.last_stamp_ns:
            return False
        self._pub.publish(tf_message(transforms, stamp))
        self.last_stamp_ns = ns
        return True
