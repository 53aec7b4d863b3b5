"""Batched render-free driving simulator: N environments, one controlled ego each, 10 Hz.

The ego follows the kinematic bicycle (dynamics.py); every other agent replays its log
(non-reactive) and vanishes where its log is invalid. State lives in preallocated arrays
(`SimState`), stepped in place by one compiled kernel per call; `fork` copies states so Lambda can
place a policy at any student state without touching the original batch.

Per step the simulator measures (`Measurements`): collision kind against the ego's bumpers,
off-road, distance to and progress along the logged route (with Eq. (1)'s running-maximum route
completion), lane alignment, and whether the current route goal was reached; it writes the
egocentric observation (`Observation`, PufferDrive's layout with configurable counts).
Episodes never terminate on events (the paper's teacher keeps driving through infractions);
they are truncated at the end of the log. Terminated and truncated stay separate.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numba
import numpy as np

from opted_sim import kernels as K
from opted_sim.bank import BankConfig, SceneBank
from opted_sim.dynamics import STATE_DIM, VehicleParams, _step_one, inverse_actions
from opted_sim.geometry import box_corners
from opted_sim.navigation import CommandConfig

# The navigation command of SimConfig.goal_observation 'command': the camera students' default.
_COMMAND = CommandConfig()


@dataclass(frozen=True)
class SimConfig:
    """Simulator settings. Distances in m, angles in rad, times in s."""

    GOAL_OBSERVATIONS = ('goal', 'command')
    OFFROAD_RULES = ('lanes', 'edges')

    dt: float = field(default=0.1, metadata={'doc': 's, simulation step (the logs are 10 Hz)'})
    vehicle: VehicleParams = VehicleParams()
    max_agents: int = field(default=63, metadata={'doc': 'partner slots in the observation'})
    max_roads: int = field(default=200, metadata={'doc': 'road-segment slots (<= bank cell list)'})
    agent_radius_m: float = field(default=50.0, metadata={'doc': 'm, partners observed within'})
    collision_radius_m: float = field(default=15.0, metadata={'doc': 'm, agents checked within'})
    ego_shrink: float = field(default=0.02, metadata={
        'doc': 'fraction the ego box is shrunk for collision checks (AlpaSim: 2 %)'})
    agent_box_scale: float = field(default=1.0, metadata={
        'doc': 'scale of the other agents boxes in collision checks (PufferDrive uses 0.7)'})
    offroad_rule: str = field(default='lanes', metadata={
        'doc': "'lanes' (AlpaSim's): not off-road while the lanes contain the ego polygon (each "
               'corner within lane_half_width_m of a lane centreline), else off-road iff it '
               "touches a road edge. 'edges' (PufferDrive's): off-road iff it touches a road edge"})
    lane_half_width_m: float = field(default=1.75, metadata={
        'doc': 'm, an ego corner within this distance of a lane centreline is inside the lanes '
               '(half a 3.5 m lane)'})
    route_max_distance_m: float = field(default=4.0, metadata={
        'doc': 'm, D_max of Eq. (1): route progress counts only this close to the route'})
    goal_radius_m: float = field(default=2.0, metadata={'doc': 'm, the goal counts as reached'})
    goal_resample_s: float = field(default=4.0, metadata={
        'doc': 's, on scenes longer than long_scene_s the route goal is the log position this far '
               'ahead, resampled this often (paper: 4 s on 20 s scenes)'})
    long_scene_s: float = field(default=9.1, metadata={
        'doc': 's, scenes up to this long have one route goal: the end of the log'})
    goal_beyond_end_m: float = field(default=0.0, metadata={
        'doc': 'm, a route goal at the end of the log is placed this far past it along the '
               "log's last heading (0: at the end). The end of a recording is no place to stop, "
               'and a camera student cannot see where it is: Lambda uses this for its labels'})
    goal_observation: str = field(default='goal', metadata={
        'doc': "what the observation's two goal features hold. 'goal': the route goal in the "
               "ego frame (PufferDrive's). 'command': the navigation command a camera student "
               'gets (opted_sim.navigation, from the logged route 40 m ahead) as a point 40 m '
               'ahead, to the left or to the right of the ego; the route goal stays in the '
               'reward only. A teacher whose labels a camera student must imitate should not '
               'read where the log ends: the student cannot'})
    view_fov_deg: float = field(default=360.0, metadata={
        'doc': 'deg, horizontal angle of the view the observation holds: partners and road '
               'segments (by their midpoints) whose bearing from the view origin lies more than '
               'half of it off the heading are left out. 360: all round (PufferDrive\'s); the '
               "camera students' front camera sees 90 (CameraSpec.hfov_deg)"})
    view_origin_m: float = field(default=1.9, metadata={
        'doc': 'm, where the view angle is measured from, ahead of the rear axle (the front '
               "camera's CameraSpec.x_m)"})
    route_tokens: int = field(default=0, metadata={
        'doc': 'route points observed as road tokens after the map segments (privileged: the '
               "logged route ahead, every route_spacing_m m from the ego's projection on it, in "
               "the ego frame, masked past the route's end); 0: none, the goal point alone"})
    route_spacing_m: float = field(default=4.0, metadata={
        'doc': 'm, arc length between route tokens'})
    warmup_steps: int = field(default=0, metadata={
        'doc': 'steps after reset during which the ego follows its log (AlpaSim: 17)'})
    route_window: int = field(default=8, metadata={
        'doc': 'route points searched behind the last projection (x3 ahead) each step'})

    def __post_init__(self):
        if self.goal_observation not in self.GOAL_OBSERVATIONS:
            raise ValueError(f'SimConfig.goal_observation must be one of '
                             f"{self.GOAL_OBSERVATIONS}, got '{self.goal_observation}'")
        if self.offroad_rule not in self.OFFROAD_RULES:
            raise ValueError(f'SimConfig.offroad_rule must be one of {self.OFFROAD_RULES}, got '
                             f"'{self.offroad_rule}'")
        if self.route_tokens < 0 or self.route_spacing_m <= 0.0:
            raise ValueError(f'SimConfig.route_tokens must be >= 0 and route_spacing_m > 0, got '
                             f'{self.route_tokens} and {self.route_spacing_m}')
        if not 0.0 < self.view_fov_deg <= 360.0:
            raise ValueError(f'SimConfig.view_fov_deg must lie in (0, 360], got '
                             f'{self.view_fov_deg}')

    @property
    def road_slots(self) -> int:
        """Road tokens of the observation: max_roads map segments, then route_tokens."""
        return self.max_roads + self.route_tokens

    def with_events(self, rules: str) -> 'SimConfig':
        """This config with the collision and off-road rules of one of the simulators whose
        metrics we report (`EVENT_RULES`): 'alpasim' (the defaults) or 'pufferdrive', where the
        paper's WOMD figures come from (other agents' boxes at 0.7x, road edges only)."""
        if rules not in EVENT_RULES:
            raise ValueError(f"event rules '{rules}': expected one of {tuple(EVENT_RULES)}")
        return dataclasses.replace(self, **EVENT_RULES[rules])

    def bank_config(self) -> BankConfig:
        """Cell lists as long as this observation needs (memory scales with them): its road
        slots (at least 16); with a limited view the default length, from whose nearest segments
        those in view fill the slots (as Lambda's banks, packed with the default, do)."""
        if self.view_fov_deg < 360.0:
            return BankConfig()
        return BankConfig(cell_segments=max(self.max_roads, 16))


# The collision and off-road rules of AlpaSim (the metrics of Eq. (3)) and of PufferDrive (the
# paper's WOMD evaluation); ANCHORS.md.
EVENT_RULES = {'alpasim': {'agent_box_scale': 1.0, 'offroad_rule': 'lanes'},
               'pufferdrive': {'agent_box_scale': 0.7, 'offroad_rule': 'edges'}}


@dataclass(eq=False)
class SimState:
    """Mutable state of N environments (one row each)."""

    scene: np.ndarray      # (N,) int64, bank scene index
    t: np.ndarray          # (N,) int64, current log step
    start: np.ndarray      # (N,) int64, log step of the reset
    ego: np.ndarray        # (N, 6) float64, dynamics state (x, y, yaw, speed, accel, steer)
    route_k: np.ndarray    # (N,) int64, route segment of the last projection
    rc: np.ndarray         # (N,) float64, running max route completion in [0, 1]
    goal_step: np.ndarray  # (N,) int64, log step whose ego position is the route goal
    goal_hit: np.ndarray   # (N,) bool, the current route goal was reached already

    def copy(self) -> 'SimState':
        return SimState(**{f.name: getattr(self, f.name).copy() for f in dataclasses.fields(self)})

    def take(self, rows: np.ndarray) -> 'SimState':
        return SimState(**{f.name: getattr(self, f.name)[rows].copy()
                           for f in dataclasses.fields(self)})


@dataclass(eq=False)
class Measurements:
    """What happened at the current step of each environment (N rows)."""

    collision: np.ndarray     # (N,) int8, kernels NONE/FRONT/REAR/LATERAL
    offroad: np.ndarray       # (N,) bool
    route_distance: np.ndarray  # (N,) float64, m, ego centre to the logged route
    progress: np.ndarray      # (N,) float64, projection of the ego centre on the route, 0..1
    rc_delta: np.ndarray      # (N,) float64, increase of the running-max route completion
    lane_distance: np.ndarray  # (N,) float64, m, to the nearest lane centreline
    lane_heading_error: np.ndarray  # (N,) float64, rad, absolute
    goal_reached: np.ndarray  # (N,) bool, ego centre within the goal radius of the route goal
    goal_first: np.ndarray    # (N,) bool, goal_reached for the first time for this goal
    ego_centre: np.ndarray    # (N, 3) float64, box centre x, y and yaw

    @staticmethod
    def empty(n: int) -> 'Measurements':
        return Measurements(np.zeros(n, np.int8), np.zeros(n, bool), np.zeros(n), np.zeros(n),
                            np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n, bool),
                            np.zeros(n, bool), np.zeros((n, 3)))


@dataclass(eq=False)
class Observation:
    """Egocentric, normalised policy input (N rows), PufferDrive's November 2025 layout plus the
    ego's current acceleration and steering, and traffic-light state on road segments.

    ego: (N, 9) goal x, y (or the command point: SimConfig.goal_observation); speed; width;
    length; collided, off-road flags; accel; steering.
    agents: (N, M, 7) relative x, y; width; length; cos, sin relative heading; speed.
    agent_mask: (N, M) bool.  roads: (N, R, 7) midpoint x, y; half-length; cos, sin direction;
    red, yellow light.  road_type: (N, R) int8 RoadType.  road_mask: (N, R) bool.
    """

    ego: np.ndarray
    agents: np.ndarray
    agent_mask: np.ndarray
    roads: np.ndarray
    road_type: np.ndarray
    road_mask: np.ndarray

    @staticmethod
    def empty(n: int, agents: int, roads: int) -> 'Observation':
        return Observation(
            np.zeros((n, K.EGO_FEATURES), np.float32),
            np.zeros((n, agents, K.AGENT_FEATURES), np.float32), np.zeros((n, agents), bool),
            np.zeros((n, roads, K.ROAD_FEATURES), np.float32), np.zeros((n, roads), np.int8),
            np.zeros((n, roads), bool))


class Simulator:
    """Batched simulator over a SceneBank. Hot calls: `step`, `set_ego_state`, `fork`."""

    def __init__(self, bank: SceneBank, num_envs: int, config: SimConfig = SimConfig()):
        if config.max_roads > bank.cell_segments.shape[1]:
            raise ValueError(f'SimConfig.max_roads={config.max_roads} exceeds the bank cell list '
                             f'({bank.cell_segments.shape[1]})')
        self.bank, self.config, self.num_envs = bank, config, num_envs
        self.vehicle = config.vehicle
        self.expert_actions, self.expert_ok = self._expert_actions()
        self.state = SimState(
            scene=np.zeros(num_envs, np.int64), t=np.zeros(num_envs, np.int64),
            start=np.zeros(num_envs, np.int64), ego=np.zeros((num_envs, STATE_DIM)),
            route_k=np.zeros(num_envs, np.int64), rc=np.zeros(num_envs),
            goal_step=np.zeros(num_envs, np.int64), goal_hit=np.zeros(num_envs, bool))
        self.measurements = Measurements.empty(num_envs)
        self.obs = Observation.empty(num_envs, config.max_agents, config.road_slots)
        self.resample_steps = max(1, int(round(config.goal_resample_s / config.dt)))
        self.long_scene = bank.num_steps * config.dt > config.long_scene_s + 1e-9

    # ----------------------------------------------------------------------------- log access
    def log_ego_state(self, scenes: np.ndarray, steps: np.ndarray) -> np.ndarray:
        """(B, 6) dynamics state of each scene's logged ego at the given log steps."""
        b = self.bank
        j = b.ego_agent[scenes]
        yaw = b.agent_yaw[j, steps].astype(np.float64)
        centre = b.agent_xy[j, steps].astype(np.float64)
        out = np.zeros((len(scenes), STATE_DIM))
        off = self.vehicle.rear_axle_offset
        out[:, 0] = centre[:, 0] - off * np.cos(yaw)
        out[:, 1] = centre[:, 1] - off * np.sin(yaw)
        out[:, 2] = yaw
        out[:, 3] = np.linalg.norm(b.agent_vel[j, steps], axis=-1)
        act = self.expert_actions[scenes, np.minimum(steps, b.agent_xy.shape[1] - 2)]
        out[:, 4], out[:, 5] = act[:, 0], act[:, 1]
        return out

    def _expert_actions(self) -> tuple[np.ndarray, np.ndarray]:
        """(S, T-1, 2) actions that replay each scene's ego log (dynamics.inverse_actions)."""
        b = self.bank
        steps = b.agent_xy.shape[1]
        actions = np.zeros((b.num_scenes, max(steps - 1, 1), 2))
        ok = np.zeros((b.num_scenes, max(steps - 1, 1)), bool)
        off = self.vehicle.rear_axle_offset
        for s in range(b.num_scenes):
            j, n = b.ego_agent[s], b.num_steps[s]
            yaw = b.agent_yaw[j, :n].astype(np.float64)
            rear = b.agent_xy[j, :n].astype(np.float64) - off * np.stack(
                [np.cos(yaw), np.sin(yaw)], 1)
            v0 = float(np.linalg.norm(b.agent_vel[j, 0]))
            act, good = inverse_actions(rear, yaw, b.agent_valid[j, :n], v0, self.config.dt,
                                        self.vehicle)
            actions[s, :n - 1], ok[s, :n - 1] = act, good
        return actions, ok

    # ----------------------------------------------------------------------------- control
    def reset(self, scenes: np.ndarray, start_steps: np.ndarray | None = None,
              envs: np.ndarray | None = None) -> Observation:
        """Place envs (default: all) at the logged ego state of `scenes` at `start_steps` (0)."""
        envs = np.arange(self.num_envs) if envs is None else np.asarray(envs, np.int64)
        scenes = np.broadcast_to(np.asarray(scenes, np.int64), envs.shape)
        starts = np.zeros(len(envs), np.int64) if start_steps is None else \
            np.broadcast_to(np.asarray(start_steps, np.int64), envs.shape)
        if np.any(starts >= self.bank.num_steps[scenes] - 1):
            raise ValueError('reset: start step must leave at least one step of log')
        self.set_ego_state(envs, scenes, starts, self.log_ego_state(scenes, starts),
                           reset_episode=True)
        return self.obs

    def set_ego_state(self, envs: np.ndarray, scenes: np.ndarray, steps: np.ndarray,
                      ego: np.ndarray, reset_episode: bool = True) -> None:
        """Synchronise: put the ego of `envs` at arbitrary (B, 6) states at log `steps` of
        `scenes`; the other agents take their logged states at those steps. With reset_episode the
        route completion and goal restart from there (what Lambda wants at a student's state)."""
        envs = np.asarray(envs, np.int64)
        ego = np.asarray(ego, np.float64).reshape(len(envs), STATE_DIM)
        if not np.all(np.isfinite(ego)):
            raise ValueError('set_ego_state: ego state contains a non-finite value')
        steps = np.asarray(steps, np.int64)
        scenes = np.asarray(scenes, np.int64)
        if np.any(steps < 0) or np.any(steps >= self.bank.num_steps[scenes]):
            raise ValueError('set_ego_state: step outside the scene log')
        st = self.state
        st.scene[envs], st.t[envs], st.ego[envs] = scenes, steps, ego
        if reset_episode:
            st.start[envs] = steps
            st.goal_step[envs] = self._initial_goal(scenes, steps)
            st.goal_hit[envs] = False
        _refresh_kernel(envs, True, reset_episode, *self._args())

    def refresh(self) -> None:
        """Recompute measurements and observations of every env from its current state (e.g. after
        restoring a saved SimState); idempotent for a state reached by stepping, except that
        `goal_first` reads False there (the goal was counted on the step that reached it)."""
        _refresh_kernel(np.arange(self.num_envs), False, False, *self._args())

    def _sibling(self, num_envs: int) -> 'Simulator':
        """A simulator of `num_envs` envs sharing this one's bank, settings and log actions,
        with its own scratch buffers and (still unset) state, measurements and observation."""
        other = Simulator.__new__(Simulator)
        other.bank, other.config, other.vehicle = self.bank, self.config, self.vehicle
        other.expert_actions, other.expert_ok = self.expert_actions, self.expert_ok
        other.resample_steps, other.long_scene = self.resample_steps, self.long_scene
        other.num_envs, other._cached_args = num_envs, None
        return other

    def fork(self, rows: np.ndarray) -> 'Simulator':
        """A new simulator over the same bank whose envs copy `rows` of this one's state."""
        rows = np.asarray(rows, np.int64)
        child = self._sibling(len(rows))
        child.state = self.state.take(rows)
        child.measurements = Measurements.empty(child.num_envs)
        child.obs = Observation.empty(child.num_envs, self.config.max_agents,
                                      self.config.road_slots)
        _refresh_kernel(np.arange(child.num_envs), False, False, *child._args())
        return child

    def shard(self, lo: int, hi: int) -> 'Simulator':
        """A simulator of this one's envs lo..hi-1 (envs 0.. there): its state, measurements and
        observation are views of those rows, so its steps and resets write into this simulator.
        It keeps its own scratch buffers: shards over disjoint rows may step in parallel threads
        (the kernels release the GIL)."""
        if not 0 <= lo < hi <= self.num_envs:
            raise ValueError(f'shard: rows {lo}..{hi} outside 0..{self.num_envs}')
        part = self._sibling(hi - lo)
        for name in ('state', 'measurements', 'obs'):
            whole = getattr(self, name)
            setattr(part, name, type(whole)(**{f.name: getattr(whole, f.name)[lo:hi]
                                               for f in dataclasses.fields(whole)}))
        return part

    def step(self, actions: np.ndarray) -> tuple[Observation, Measurements, np.ndarray, np.ndarray]:
        """Apply (N, 2) actions (acceleration, steering; clipped to the vehicle bounds).

        Returns (observation, measurements, terminated, truncated). Envs already at the end of
        their log stay there (truncated stays True) until reset."""
        actions = np.ascontiguousarray(actions, np.float64).reshape(self.num_envs, 2)
        _step_kernel(actions, *self._args())
        terminated = np.zeros(self.num_envs, bool)
        truncated = self.state.t >= self.bank.num_steps[self.state.scene] - 1
        return self.obs, self.measurements, terminated, truncated

    def _initial_goal(self, scenes, steps):
        last = self.bank.num_steps[scenes] - 1
        ahead = np.minimum(last, steps + self.resample_steps)
        return np.where(self.long_scene[scenes], ahead, last)

    def _args(self):
        """Scratch buffers + every array the kernels read or write, built once: all of them are
        updated in place, so one tuple serves every call (it keeps the per-call cost down)."""
        if getattr(self, '_cached_args', None) is None:
            args = self._kernel_args()
            self._cached_args = _scratch(args) + args
        return self._cached_args

    def _kernel_args(self):
        b, c, v, st, m, o = self.bank, self.config, self.vehicle, self.state, self.measurements, self.obs
        return (b.num_steps, b.agent_offset, b.agent_xy, b.agent_yaw, b.agent_vel, b.agent_valid,
                b.agent_size, b.ego_agent, b.route_xy, b.route_s, b.route_len, b.seg_offset,
                b.seg_a, b.seg_b, b.seg_type, b.seg_light, b.light_states, b.grid_origin,
                b.grid_shape, b.grid_map_offset, b.grid_map, b.cell_segments, b.cell_m,
                self.expert_actions, self.long_scene, b.cell_distance, b.seg_dir, b.seg_feat,
                b.agent_frame,
                st.scene, st.t, st.start, st.ego, st.route_k, st.rc, st.goal_step, st.goal_hit,
                m.collision, m.offroad, m.route_distance, m.progress, m.rc_delta, m.lane_distance,
                m.lane_heading_error, m.goal_reached, m.goal_first, m.ego_centre,
                o.ego, o.agents, o.agent_mask, o.roads, o.road_type, o.road_mask,
                c.dt, v.wheelbase, v.min_accel, v.max_accel, v.max_steer, v.max_speed,
                v.rear_axle_offset, c.ego_shrink, c.agent_box_scale, c.collision_radius_m,
                c.lane_half_width_m, c.route_max_distance_m, c.goal_radius_m, self.resample_steps,
                c.warmup_steps, c.agent_radius_m, c.route_window, c.goal_beyond_end_m,
                c.goal_observation == 'command', _COMMAND.ahead_m, _COMMAND.turn_rad,
                math.cos(math.radians(c.view_fov_deg / 2)), c.view_origin_m,
                c.offroad_rule == 'lanes', c.route_tokens, c.route_spacing_m)


@numba.njit(cache=True)
def _goal_xy(agent_xy, agent_yaw, j_ego, g, last, beyond):
    """The route goal: the logged ego centre at step g; the log's last one moved `beyond` m on."""
    gx, gy = agent_xy[j_ego, g, 0], agent_xy[j_ego, g, 1]
    if g == last and beyond > 0.0:
        gx += beyond * np.cos(agent_yaw[j_ego, g])
        gy += beyond * np.sin(agent_yaw[j_ego, g])
    return gx, gy


@numba.njit(cache=True)
def _measure_observe(i, full_search, reset_rc, polys, segs, segd, scratch_d, scratch_j,
                     num_steps, agent_offset, agent_xy, agent_yaw, agent_vel, agent_valid,
                     agent_size, ego_agent, route_xy, route_s, route_len, seg_offset, seg_a, seg_b,
                     seg_type, seg_light, light_states, grid_origin, grid_shape, grid_map_offset,
                     grid_map, cell_segments, cell_m, expert_actions, long_scene, cell_distance,
                     seg_dir, seg_feat, agent_frame,
                     scene, tt, start, ego, route_k, rc, goal_step, goal_hit,
                     m_collision, m_offroad, m_route_distance, m_progress, m_rc_delta,
                     m_lane_distance, m_lane_heading_error, m_goal_reached, m_goal_first,
                     m_ego_centre,
                     o_ego, o_agents, o_agent_mask, o_roads, o_road_type, o_road_mask,
                     dt, wheelbase, min_a, max_a, max_steer, max_v, rear_offset, ego_shrink,
                     agent_scale, collision_radius, lane_half_width, route_max_distance,
                     goal_radius, resample_steps, warmup_steps, agent_radius, route_window,
                     goal_beyond, observe_command, command_ahead, command_turn, view_cos, view_x,
                     lanes_contain, route_tokens, route_spacing):
    sc, t = scene[i], tt[i]
    j_ego = ego_agent[sc]
    x, y, yaw = ego[i, 0], ego[i, 1], ego[i, 2]
    cx, cy = x + rear_offset * np.cos(yaw), y + rear_offset * np.sin(yaw)
    m_ego_centre[i, 0], m_ego_centre[i, 1], m_ego_centre[i, 2] = cx, cy, yaw
    length, width = agent_size[j_ego, 0], agent_size[j_ego, 1]
    ego_poly = polys[0]
    box_corners(cx, cy, yaw, (1.0 - ego_shrink) * length, (1.0 - ego_shrink) * width, ego_poly)
    m_collision[i] = K.classify_collision(
        ego_poly, agent_frame, agent_offset[sc], agent_offset[sc + 1], j_ego, t, cx, cy,
        collision_radius, agent_scale, polys[1])
    row = K.cell_list(grid_origin, grid_shape, grid_map_offset, grid_map, cell_m, sc, cx, cy)
    count = K.nearest_segments(seg_offset, seg_a, seg_b, cell_segments, cell_distance, row, sc,
                               cx, cy, segs, segd)
    slack = 0.7072 * cell_m if row >= 0 else 0.0      # centre of the cell to any point in it
    ego_radius = 0.5 * np.sqrt(length * length + width * width)
    m_offroad[i] = K.is_offroad(ego_poly, segs, segd, count, slack, seg_a, seg_b, seg_type,
                                lane_half_width, ego_radius, lanes_contain)
    lane_d, lane_e = K.lane_alignment(segs, segd, count, slack, seg_a, seg_b, seg_dir, seg_type,
                                      cx, cy, yaw)
    m_lane_distance[i], m_lane_heading_error[i] = lane_d, lane_e

    d, s, k = K.project_on_route(route_xy, route_s, route_len, sc, cx, cy, route_k[i],
                                 -1 if full_search else route_window)
    route_k[i] = k
    total = route_s[sc, route_len[sc] - 1]
    progress = s / total if total > 1e-6 else 1.0
    m_route_distance[i], m_progress[i] = d, progress
    old = 0.0 if reset_rc else rc[i]
    new = max(old, progress) if d <= route_max_distance else old
    if reset_rc:
        # The episode's completion starts where it is placed; progress is counted from there.
        new = progress if d <= route_max_distance else 0.0
        old = new
    rc[i] = new
    m_rc_delta[i] = new - old

    last = num_steps[sc] - 1
    g = goal_step[i]
    gx, gy = _goal_xy(agent_xy, agent_yaw, j_ego, g, last, goal_beyond)
    reached = (gx - cx) ** 2 + (gy - cy) ** 2 <= goal_radius * goal_radius
    m_goal_reached[i] = reached
    m_goal_first[i] = reached and not goal_hit[i]
    goal_hit[i] = goal_hit[i] or reached
    if long_scene[sc] and (reached or ((t - start[i]) > 0 and (t - start[i]) % resample_steps == 0)):
        new_goal = min(last, t + resample_steps)
        if new_goal != goal_step[i]:
            goal_hit[i] = False
        goal_step[i] = new_goal
        gx, gy = _goal_xy(agent_xy, agent_yaw, j_ego, goal_step[i], last, goal_beyond)
    if observe_command:
        turn = 0.5 * np.pi * K.navigation_turn(route_xy, route_s, route_len, sc, x, y, yaw,
                                               command_ahead, command_turn)
        gx, gy = x + command_ahead * np.cos(yaw + turn), y + command_ahead * np.sin(yaw + turn)

    r = o_roads.shape[1] - route_tokens
    K.write_observation(o_ego[i], o_agents[i], o_agent_mask[i], o_roads[i, :r],
                        o_road_type[i, :r], o_road_mask[i, :r], segs, count, seg_feat,
                        light_states, agent_frame, agent_offset[sc], agent_offset[sc + 1], j_ego,
                        t, x, y, yaw, ego[i, 3], ego[i, 4], ego[i, 5], length, width, gx, gy,
                        m_collision[i] != K.NONE, m_offroad[i], max_steer, agent_radius,
                        scratch_d, scratch_j, view_cos, view_x)
    if route_tokens > 0:
        K.write_route_tokens(o_roads[i, r:], o_road_type[i, r:], o_road_mask[i, r:], route_xy,
                             route_s, route_len, sc, s, x, y, yaw, route_spacing)


def _scratch(args):
    """Per-simulator scratch buffers of the kernels (so simulators can step in parallel threads:
    the kernels release the GIL)."""
    agent_offset, cell_segments = args[1], args[21]
    most_agents = int(np.max(np.diff(agent_offset)))
    return (np.zeros((2, 4, 2)), np.zeros(cell_segments.shape[1], np.int64),
            np.zeros(cell_segments.shape[1]), np.zeros(most_agents),
            np.zeros(most_agents, np.int64))


@numba.njit(cache=True, nogil=True)
def _refresh_kernel(envs, full_search, reset_rc, polys, segs, segd, scratch_d, scratch_j, *args):
    for i in envs:
        _measure_observe(i, full_search, reset_rc, polys, segs, segd, scratch_d, scratch_j, *args)


@numba.njit(cache=True, nogil=True)
def _step_kernel(actions, polys, segs, segd, scratch_d, scratch_j, *args):
    (num_steps, agent_offset, agent_xy, agent_yaw, agent_vel, agent_valid, agent_size, ego_agent,
     route_xy, route_s, route_len, seg_offset, seg_a, seg_b, seg_type, seg_light, light_states,
     grid_origin, grid_shape, grid_map_offset, grid_map, cell_segments, cell_m, expert_actions,
     long_scene, cell_distance, seg_dir, seg_feat, agent_frame,
     scene, tt, start, ego, route_k, rc, goal_step, goal_hit,
     m_collision, m_offroad, m_route_distance, m_progress, m_rc_delta, m_lane_distance,
     m_lane_heading_error, m_goal_reached, m_goal_first, m_ego_centre,
     o_ego, o_agents, o_agent_mask, o_roads, o_road_type, o_road_mask,
     dt, wheelbase, min_a, max_a, max_steer, max_v, rear_offset, ego_shrink, agent_scale,
     collision_radius, lane_half_width, route_max_distance, goal_radius, resample_steps,
     warmup_steps, agent_radius, route_window, goal_beyond, observe_command, command_ahead,
     command_turn, view_cos, view_x, lanes_contain, route_tokens, route_spacing) = args
    nxt = np.zeros(6)
    for i in range(actions.shape[0]):
        sc, t = scene[i], tt[i]
        if t >= num_steps[sc] - 1:
            continue
        j_ego = ego_agent[sc]
        if t + 1 - start[i] <= warmup_steps and agent_valid[j_ego, t + 1]:
            # Warm-up: the ego follows its log, as AlpaSim does before handing over control.
            yaw = agent_yaw[j_ego, t + 1]
            ego[i, 0] = agent_xy[j_ego, t + 1, 0] - rear_offset * np.cos(yaw)
            ego[i, 1] = agent_xy[j_ego, t + 1, 1] - rear_offset * np.sin(yaw)
            ego[i, 2] = yaw
            ego[i, 3] = np.sqrt(agent_vel[j_ego, t + 1, 0] ** 2 + agent_vel[j_ego, t + 1, 1] ** 2)
            ego[i, 4] = expert_actions[sc, min(t + 1, expert_actions.shape[1] - 1), 0]
            ego[i, 5] = expert_actions[sc, min(t + 1, expert_actions.shape[1] - 1), 1]
        else:
            _step_one(ego[i], actions[i, 0], actions[i, 1], dt, wheelbase, min_a, max_a,
                      max_steer, max_v, nxt)
            ego[i, :] = nxt
        tt[i] = t + 1
        _measure_observe(i, False, False, polys, segs, segd, scratch_d, scratch_j, *args)
