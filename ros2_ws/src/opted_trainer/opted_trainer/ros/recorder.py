"""Bag recorder node (`/bag_recorder`): chosen topics of the graph into an MCAP bag, as they arrive.

What `ros2 bag record -s mcap` does, without the rosbag2 C++ stack (not among the PyPI wheels):
each topic's type is looked up in the ROS graph, the subscription takes the message's CDR bytes
off the wire (`raw=True`, nothing is deserialised) and `opted_trainer.bag.BagWriter` writes them
with the wall time of arrival, closing an MCAP chunk after every message. Each channel carries
the QoS profiles its publishers offered (rosbag2's `offered_qos_profiles`); the subscription is
reliable where every publisher is (as rosbag2's adaptive QoS), depth 100.

Default topics: `/clock`, the simulator's odometry, scene state and episode status, the
student's plan and the controller's command; images (big: 98 kB a frame at 256x128) only when
asked for. A clean stop (Ctrl-C, SIGTERM, `destroy_node`) writes the MCAP summary and
metadata.yaml; a recorder killed without one leaves every message written before
(`opted replay` reads such a bag with a warning).

Parameters: `bag` (folder to create; it must not exist), `topics` (string array).
"""
from __future__ import annotations

import importlib
import signal
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from opted_common.ros.lifecycle import run_node
from opted_common.ros.params import declare_config
from opted_trainer.bag import BagWriter

DEFAULT_TOPICS = ('/clock', '/sim/output/odometry', '/student/output/plan',
                  '/controller/output/control', '/sim/output/episode_status',
                  '/sim/output/scene_state')


def image_topics(cameras: Sequence[str]) -> tuple[str, ...]:
    """The simulator's camera topics for the named cameras."""
    return tuple(t for c in cameras for t in (f'/sim/output/{c}/image',
                                              f'/sim/output/{c}/camera_info'))


class DeferredInterrupts:
    """SIGINT / SIGTERM as KeyboardInterrupt, except inside `critical()`, where the interrupt
    waits for the block to end: a bag write or close is never cut in half (`opted graph`
    installs `handler` for both signals)."""

    def __init__(self):
        self.depth, self.pending = 0, False

    def handler(self, signum, frame):
        if self.depth:
            self.pending = True
        else:
            raise KeyboardInterrupt

    def install(self) -> dict:
        """Install for SIGINT and SIGTERM; returns the previous handlers (for `restore`)."""
        return {s: signal.signal(s, self.handler) for s in (signal.SIGINT, signal.SIGTERM)}

    @staticmethod
    def restore(previous: dict) -> None:
        for sig, handler in previous.items():
            signal.signal(sig, handler)

    @contextmanager
    def critical(self, raise_pending: bool = True):
        """Defer SIGINT / SIGTERM to the end of the block (raise_pending False: drop them)."""
        self.depth += 1
        try:
            yield
        finally:
            self.depth -= 1
            if not self.depth and self.pending:
                self.pending = False
                if raise_pending:
                    raise KeyboardInterrupt


INTERRUPTS = DeferredInterrupts()


def message_class(msgtype: str):
    """'nav_msgs/msg/Odometry' -> the rclpy message class."""
    package, kind, name = msgtype.split('/')
    return getattr(importlib.import_module(f'{package}.{kind}'), name)


def bag_qos(profile: QoSProfile):
    """rclpy QoSProfile -> rosbags Qos (rosbag2's offered_qos_profiles entry)."""
    from rosbags.interfaces import (
        Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime,
    )

    def span(duration) -> QosTime:
        return QosTime(*divmod(int(duration.nanoseconds), 1_000_000_000))

    return Qos(QosHistory(int(profile.history)), int(profile.depth),
               QosReliability(int(profile.reliability)), QosDurability(int(profile.durability)),
               span(profile.deadline), span(profile.lifespan),
               QosLiveliness(int(profile.liveliness)), span(profile.liveliness_lease_duration),
               bool(profile.avoid_ros_namespace_conventions))


def subscription_qos(offered: Sequence[QoSProfile]) -> QoSProfile:
    """Reliable / transient-local only where every publisher offers it (rosbag2's rule)."""
    reliable = all(p.reliability == ReliabilityPolicy.RELIABLE for p in offered)
    latched = all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                      reliability=ReliabilityPolicy.RELIABLE if reliable
                      else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched
                      else DurabilityPolicy.VOLATILE)


@dataclass(frozen=True)
class RecorderConfig:
    bag: str = field(default='', metadata={'doc': 'bag folder to create (must not exist)'})
    topics: tuple[str, ...] = field(default=DEFAULT_TOPICS, metadata={
        'doc': 'topics to record (types come from the graph)'})


class BagRecorder(Node):
    def __init__(self, bag: str | Path | None = None, topics: Sequence[str] | None = None,
                 custom_data: dict[str, str] | None = None, **kwargs):
        super().__init__('bag_recorder', **kwargs)
        settings = declare_config(self, RecorderConfig)
        path = Path(bag if bag is not None else settings.bag)
        if not str(path) or str(path) == '.':
            raise ValueError("bag: give the folder to record into (parameter 'bag')")
        self.topics = tuple(topics if topics is not None else settings.topics)
        self.writer = BagWriter(path, custom_data)
        self.path = self.writer.path
        self.subscriptions_by_topic: dict[str, object] = {}
        self.counts: dict[str, int] = {t: 0 for t in self.topics}
        self.last_message_at = time.monotonic()
        self._discovery = None
        self._subscribe_known()
        # Discovery on wall time (the recorder must not wait for /clock it records).
        self._discovery = self.create_timer(0.05, self._subscribe_known,
                                            clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(f'recording {list(self.topics)} into {self.path}')

    # ------------------------------------------------------------------------- subscribing
    def _subscribe_known(self):
        missing = [t for t in self.topics if t not in self.subscriptions_by_topic]
        if not missing:
            self._discovery_done()
            return
        known = dict(self.get_topic_names_and_types())
        for topic in missing:
            if topic not in known:
                continue
            msgtype = known[topic][0]
            offered = [info.qos_profile for info in self.get_publishers_info_by_topic(topic)]
            if not offered:
                continue                                    # a subscriber only, so far
            self.writer.add_topic(topic, msgtype, [bag_qos(p) for p in offered])
            self.subscriptions_by_topic[topic] = self.create_subscription(
                message_class(msgtype), topic, self._writer_for(topic),
                subscription_qos(offered), raw=True)

    def _discovery_done(self):
        if self._discovery is not None:
            self._discovery.cancel()
            self.destroy_timer(self._discovery)
            self._discovery = None

    def _writer_for(self, topic: str):
        def write(data: bytes):
            if self.writer.closed:
                return
            with INTERRUPTS.critical():
                self.writer.write(topic, time.time_ns(), data)
                self.counts[topic] += 1
                self.last_message_at = time.monotonic()
        return write

    def ready(self) -> bool:
        """Every topic subscribed and matched with at least one publisher."""
        return len(self.subscriptions_by_topic) == len(self.topics) and all(
            s.get_publisher_count() > 0 for s in self.subscriptions_by_topic.values())

    # ------------------------------------------------------------------------- closing
    def set_custom_data(self, key: str, value: str) -> None:
        self.writer.set_custom_data(key, value)

    def close(self) -> None:
        """Write the summary and metadata.yaml (idempotent)."""
        if not self.writer.closed:
            with INTERRUPTS.critical():
                self.writer.close()
            text = f'bag closed: {self.writer.count} messages in {self.path}'
            if self.context.ok():
                self.get_logger().info(text)
            else:                                 # after a signal: /rosout is gone
                print(f'[bag_recorder] {text}', flush=True)

    def destroy_node(self):
        self.close()
        return super().destroy_node()


def main(args=None):
    return run_node(BagRecorder, args)
