"""
Play a bag onto ROS topics with its recorded timing (``rangereg play``, the demo, tests).

Messages are published as the serialized bytes they are in the bag
(``Publisher.publish(bytes)``); ROS 1 messages are converted to their ROS 2 definitions
first (:func:`rangereg_ros.bag.iter_raw`).
"""

from __future__ import annotations

import importlib
import sys
import time
from typing import Any, Callable, Dict, List, Optional, Sequence

from rangereg_ros.bag import Bag, BagError, bag_path, iter_raw
import rclpy
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock


def message_class(msgtype: str):
    """Return the rclpy message class of ``pkg/msg/Name`` (ImportError naming it if absent)."""
    pkg, kind, name = msgtype.split('/')
    try:
        return getattr(importlib.import_module(f'{pkg}.{kind}'), name)
    except (ImportError, AttributeError):
        raise ImportError(f'message type {msgtype} is not available to rclpy') from None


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
        if not rate > 0:
            raise ValueError(f'rate must be > 0, got {rate}')
        if start < 0:
            raise ValueError(f'start must be >= 0, got {start}')
        self.path = bag_path(path)
        self.rate, self.loop, self.start = float(rate), bool(loop), float(start)
        self.clock_hz = float(clock_hz)
        self.max_loops = max_loops
        self.remap = dict(remap or {})
        with Bag(self.path) as bag:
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
            self._clock_pub = self.node.create_publisher(Clock, '/clock', 10)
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
        msg = Clock()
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
