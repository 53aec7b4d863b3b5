"""Pairing messages of several topics by header stamp (the sim time of the state they describe).

In lockstep every input of a step carries the same stamp, so exact matching is the right rule
(message_filters' TimeSynchronizer; that package is not among the PyPI wheels).
"""
from __future__ import annotations

from collections import OrderedDict
from typing import Callable, Sequence

from builtin_interfaces.msg import Time
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

# Every topic of the lockstep graph: a dropped message would stall or skip a step.
LOCKSTEP_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
# State that a node joining later needs at once (the trainer's current decoder weights, a
# student's acknowledgement of them): the publisher keeps its last message for late subscribers
# (reliable, transient local, depth 1: one decoder payload of ~0.6 MB held, not a history).
LATCHED_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Their subscriptions: the last message on joining, then every one in order (depth 10: messages
# that arrive while the node is busy wait for it instead of replacing each other).
LATCHED_INPUT_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                               durability=DurabilityPolicy.TRANSIENT_LOCAL)


def stamp_ns(stamp: Time) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def time_from_ns(nanos: int) -> Time:
    return Time(sec=nanos // 1_000_000_000, nanosec=nanos % 1_000_000_000)


class StampSync:
    """Calls `on_complete(stamp_ns, {input: message})` once every input holds a message with the
    same header stamp. At most `depth` incomplete stamps wait (the oldest is dropped first); a
    message re-sent for a stamp that already completed completes it again (consumers decide
    what a repeated stamp means)."""

    def __init__(self, inputs: Sequence[str], on_complete: Callable[[int, dict], None],
                 depth: int = 10):
        self.inputs, self.on_complete, self.depth = tuple(inputs), on_complete, depth
        self._waiting: OrderedDict[int, dict] = OrderedDict()

    def add(self, name: str, msg) -> None:
        if name not in self.inputs:
            raise KeyError(f'StampSync: unknown input {name!r} (inputs: {self.inputs})')
        stamp = stamp_ns(msg.header.stamp)
        slot = self._waiting.setdefault(stamp, {})
        slot[name] = msg
        if len(slot) == len(self.inputs):
            del self._waiting[stamp]
            self.on_complete(stamp, slot)
        while len(self._waiting) > self.depth:
            self._waiting.popitem(last=False)

    def callback(self, name: str) -> Callable:
        """A subscription callback feeding input `name`."""
        return lambda msg: self.add(name, msg)
