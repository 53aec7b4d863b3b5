"""One driven episode as the ROS graph saw it, rebuilt from its messages (no rclpy here).

`opted graph` fills a `Recording` from the live SceneState / EpisodeStatus / WaypointPlan
messages; `opted replay` fills one from the same messages read back from a bag. Both score it
with the same `driven` -> `closed_loop.evaluate`, so a replayed bag reports the graph's numbers.
Messages are duck-typed: rclpy messages and rosbags-deserialised ones have the same fields.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from opted_sim.closed_loop import Driven
from opted_sim.dynamics import rear_axle_to_centre


def stamp_ns(stamp) -> int:
    """builtin_interfaces/Time (either library's) -> ns."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


@dataclass
class Recording:
    """One episode per step t (0 = first state): the ego's rear axle x, y, yaw in `map`
    (SceneState), the EpisodeStatus, the full SceneState, and the student's plan (K, 2) with its
    waypoint times (K,)."""

    ego: dict[int, np.ndarray] = field(default_factory=dict)
    status: dict[int, object] = field(default_factory=dict)
    states: dict[int, object] = field(default_factory=dict)
    plans: dict[int, np.ndarray] = field(default_factory=dict)
    plan_times: dict[int, np.ndarray] = field(default_factory=dict)
    _step_of: dict[int, int] = field(default_factory=dict, repr=False)
    _waiting: dict[int, dict] = field(default_factory=dict, repr=False)
    _early_plans: dict[int, object] = field(default_factory=dict, repr=False)

    # ------------------------------------------------------------------ filling from messages
    def add_scene_state(self, msg) -> None:
        self._add(stamp_ns(msg.header.stamp), 'scene_state', msg)

    def add_episode_status(self, msg) -> None:
        self._add(stamp_ns(msg.header.stamp), 'episode_status', msg)

    def add_plan(self, msg) -> None:
        """A WaypointPlan, stamped with the state it was planned at (kept once that state is
        known; a plan that comes before its state waits for it)."""
        stamp = stamp_ns(msg.header.stamp)
        step = self._step_of.get(stamp)
        if step is None:
            self._early_plans[stamp] = msg
            return
        self.plans[step] = np.array([[w.x, w.y] for w in msg.waypoints],
                                    np.float64).reshape(-1, 2)
        self.plan_times[step] = np.array([w.t for w in msg.waypoints], np.float64)

    def _add(self, stamp: int, kind: str, msg) -> None:
        # The state and the status of one stamp pair up (as StampSync does in the graph).
        slot = self._waiting.setdefault(stamp, {})
        slot[kind] = msg
        if len(slot) < 2:
            return
        del self._waiting[stamp]
        state, status = slot['scene_state'], slot['episode_status']
        self._step_of[stamp] = status.step
        self.ego[status.step] = np.array([state.ego.x, state.ego.y, state.ego.yaw])
        self.status[status.step] = status
        self.states[status.step] = state
        early = self._early_plans.pop(stamp, None)
        if early is not None:
            self.add_plan(early)

    # ------------------------------------------------------------------ reading
    @property
    def steps(self) -> int:
        """Consecutive steps recorded from step 0."""
        n = 0
        while n in self.ego and n in self.status:
            n += 1
        return n

    @property
    def done(self) -> bool:
        return any(s.done for s in self.status.values())

    @property
    def scene_id(self) -> str | None:
        return self.states[0].scene_id if 0 in self.states else None

    def rear_axle(self) -> np.ndarray:
        """(T, 3) x, y, yaw of base_link over the recorded steps."""
        return np.array([self.ego[t] for t in range(self.steps)]).reshape(-1, 3)

    def driven(self, bank, vehicle, warmup_steps: int = 0) -> Driven:
        """The episode as closed_loop.drive records one (bank: the one-scene bank driven)."""
        return driven_of([self], bank, vehicle, warmup_steps)


def driven_of(recordings: list[Recording], bank, vehicle, warmup_steps: int = 0) -> Driven:
    """Episodes as closed_loop.drive records a batch: recording i drove scene i of `bank`."""
    if len(recordings) != bank.num_scenes:
        raise ValueError(f'driven_of: {len(recordings)} recordings for {bank.num_scenes} scenes')
    count, total = len(recordings), int(bank.agent_xy.shape[1])
    xy, yaw = np.zeros((count, total, 2)), np.zeros((count, total))
    alive = np.zeros((count, total), bool)
    collision, offroad = np.zeros((count, total), np.int8), np.zeros((count, total), bool)
    for i, recording in enumerate(recordings):
        n, pose = recording.steps, recording.rear_axle()
        xy[i, :n] = rear_axle_to_centre(pose[:, :2], pose[:, 2], vehicle)
        yaw[i, :n], alive[i, :n] = pose[:, 2], True
        collision[i, :n] = [recording.status[t].collision for t in range(n)]
        offroad[i, :n] = [recording.status[t].offroad for t in range(n)]
    return Driven.of(bank, xy, yaw, alive, collision, offroad, warmup_steps)
