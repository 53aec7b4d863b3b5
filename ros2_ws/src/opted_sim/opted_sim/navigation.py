"""The navigation command a route planner gives a real car: turn left / go straight / turn right.

Here it is derived from the logged trajectory 40 m ahead, as LTF's command is from the route. It
lives in the simulator package because the simulator node publishes it; the students read it.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from opted_sim.bank import SceneBank
from opted_sim.kernels import navigation_turns


class Command(IntEnum):
    LEFT = 0
    STRAIGHT = 1
    RIGHT = 2


@dataclass(frozen=True)
class CommandConfig:
    ahead_m: float = field(default=40.0, metadata={
        'doc': 'm, the command looks at the logged trajectory this far ahead along it'})
    turn_rad: float = field(default=0.3, metadata={
        'doc': 'rad, bearing of the look-ahead point beyond which the command is a turn '
               '(0.3 rad at 40 m is 12 m sideways: turns, not lane changes)'})


def route_arclength_at(bank: SceneBank, scenes: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(B,) m, arc length of the logged route point nearest each position."""
    out = np.zeros(len(scenes))
    for i, (s, p) in enumerate(zip(scenes, xy)):
        n = int(bank.route_len[s])
        d = np.sum((bank.route_xy[s, :n] - p) ** 2, axis=1)
        out[i] = bank.route_s[s, int(np.argmin(d))]
    return out


def navigation_command(bank: SceneBank, scenes: np.ndarray, pose: np.ndarray,
                       config: CommandConfig = CommandConfig()) -> np.ndarray:
    """(B,) Command: bearing, in the ego frame, of the logged route point `ahead_m` beyond the
    route point nearest the ego (the route's end where it is shorter); `kernels.navigation_turn`,
    which the simulator's 'command' observation uses too."""
    scenes = np.ascontiguousarray(scenes, np.int64)
    pose = np.ascontiguousarray(pose, np.float64).reshape(len(scenes), -1)
    turns = np.zeros(len(scenes), np.int64)
    navigation_turns(bank.route_xy, bank.route_s, bank.route_len, scenes, pose, config.ahead_m,
                     config.turn_rad, turns)
    return int(Command.STRAIGHT) - turns            # +1 left -> LEFT (0), -1 right -> RIGHT (2)
