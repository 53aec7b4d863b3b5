"""The numba kernel of the driver model (driver_model.py, whose docstring describes the model):
`_run` advances all vehicles step by step (poses and lane occupancy, car following, stop lines,
junction rights and crosswalks, MOBIL lane changes, integration) and fills the log arrays; with
it the ACC / IDM accelerations and the lookups it inlines, and the namedtuple bundles of arrays
it is called with (numba takes namedtuples of arrays, not dataclasses): `_RouteArrays`
(Routes.kernel_arrays), `_DriverArrays` (Drivers.kernel_arrays) and `_Limits` (the shared limits
of DriverModelConfig).
"""
from __future__ import annotations

from collections import namedtuple

import numba
import numpy as np

from opted_sim.scenes.model import LightState


# Kernel-facing bundles (numba takes namedtuples of arrays, not dataclasses).
_RouteArrays = namedtuple('_RouteArrays', [
    'xy', 'yaw', 'cap', 'station', 'length', 'lanes', 'lane_start', 'lane_count', 'lane_position',
    'dead_end', 'crosswalk_entry', 'crosswalk_id', 'lane_length', 'change_left', 'change_right',
    'sibling_offsets', 'siblings', 'entry_signal', 'entry_stop', 'conflict', 'clear_arc'])
_Limits = namedtuple('_Limits', [
    'max_decel', 'diverge_zone', 'commit_time', 'commit_distance', 'mandatory_distance',
    'change_min_speed', 'change_cooldown', 'lookahead', 'keep_right_bias'])
_DriverArrays = namedtuple('_DriverArrays', [
    'length', 'width', 'axle', 'desired_speed', 'time_headway', 'min_gap', 'max_accel',
    'comfort_decel', 'stop_decel', 'politeness', 'change_threshold', 'safe_decel', 'cap_factor',
    'change_duration', 'stop_wait', 'wander_amplitude', 'wander_wavelength', 'wander_phase'])


# ---------------------------------------------------------------------------------------------
# Kernel. Arcs are along a vehicle's route, "centre" is the box centre, "front" the front bumper.
_OCC = 10            # occupancy slots per vehicle (own lane, overhangs, siblings, lane change)
_GO, _CAUTION = int(LightState.GO), int(LightState.CAUTION)


@numba.njit(cache=True, inline='always')
def _idm(v, v0, gap, v_lead, headway, s0, a_max, b):
    """IDM acceleration; gap = inf means a free road."""
    free = 1.0 - (v / max(v0, 0.1)) ** 4
    if gap == np.inf:
        return a_max * free
    s_star = s0 + max(0.0, v * headway + v * (v - v_lead) / (2.0 * np.sqrt(a_max * b)))
    return a_max * (free - (s_star / max(gap, 0.01)) ** 2)


@numba.njit(cache=True, inline='always')
def _acc(v, v0, gap, v_lead, headway, s0, a_max, b):
    """ACC model (Kesting, Treiber, Helbing 2010): IDM, but where IDM would brake harder than
    the constant-acceleration heuristic (CAH) needs, the braking is blended towards CAH + b, so a
    late-noticed slow car or stop line costs about the deceleration it needs (IDM alone
    over-brakes, then eases off). Obstacles have v_lead = 0; gap = inf is a free road."""
    a_idm = _idm(v, v0, gap, v_lead, headway, s0, a_max, b)
    if gap == np.inf:
        return a_idm
    closing = max(v - v_lead, 0.0)
    a_cah = -closing * closing / (2.0 * max(gap, 0.01))
    if a_idm >= a_cah:
        return a_idm
    return 0.01 * a_idm + 0.99 * (a_cah + b * np.tanh((a_idm - a_cah) / b))


@numba.njit(cache=True, inline='always')
def _smooth(q):
    """Minimum-jerk profile from 0 to 1 over q in [0, 1]."""
    q = min(max(q, 0.0), 1.0)
    return q * q * q * (10.0 - 15.0 * q + 6.0 * q * q)


@numba.njit(cache=True, inline='always')
def _in_old_lane(offset, progress, width):
    """During a lane change the body (with 0.3 m for its yaw) still overlaps the old lane."""
    return abs(offset) * (1.0 - _smooth(progress)) + 0.5 * width + 0.3 > 0.5 * abs(offset)


# a lane change has left the old lane by this progress for any body up to 2.55 m wide
_CLEAR_PROGRESS = 0.85


@numba.njit(cache=True, inline='always')
def _sample(values, r, arc, spacing):
    m = min(max(arc / spacing, 0.0), values.shape[1] - 1.000001)
    i0 = int(m)
    f = m - i0
    return (1.0 - f) * values[r, i0] + f * values[r, i0 + 1]


@numba.njit(cache=True)
def _arc_at_station(station, r, value, length, spacing):
    """Arc on route r where its station equals `value` (stations increase); NaN if outside."""
    n = min(int(length / spacing) + 1, station.shape[1])
    if not (station[r, 0] <= value <= station[r, n - 1]):
        return np.nan
    lo, hi = 0, n - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if station[r, mid] <= value:
            lo = mid
        else:
            hi = mid
    span = station[r, hi] - station[r, lo]
    f = 0.0 if span <= 0.0 else (value - station[r, lo]) / span
    return (lo + f) * spacing


@numba.njit(cache=True)
def _slot(R, r, centre):
    """Index of the lane of route r that contains arc `centre`."""
    j = 0
    while j + 1 < R.lane_count[r] and R.lane_start[r, j + 1] <= centre:
        j += 1
    return j


@numba.njit(cache=True)
def _nearest(R, r, centre, me, length, occ_n, occ_lane, occ_u, ahead):
    """Nearest other vehicle ahead of (or behind) arc `centre` on route r: (index, bumper gap)."""
    best, best_gap = -1, np.inf
    for j in range(occ_n.shape[0]):
        if j == me:
            continue
        for m in range(occ_n[j]):
            start = R.lane_position[r, occ_lane[j, m]]
            if np.isnan(start):
                continue
            d = start + occ_u[j, m] - centre
            if (d > 0.0) != ahead or d == 0.0:
                continue
            gap = abs(d) - 0.5 * (length[me] + length[j])
            if gap < best_gap:
                best, best_gap = j, gap
    return best, best_gap


@numba.njit(cache=True)
def _run(dt, num_steps, spacing, R, D, route, s, v, signal_state, time_to_stop, crosswalk_busy,
         L, out_xy, out_yaw, out_speed, out_valid, out_remaining, out_route):
    n = route.shape[0]
    length = D.length
    active = np.ones(n, np.bool_)
    odometer = np.zeros(n)
    # lane change: source route, arc where it began, its length, lateral offset to remove
    lc_source = np.full(n, -1, np.int64)
    lc_start = np.zeros(n)
    lc_length = np.ones(n)
    lc_offset = np.zeros(n)
    lc_done_time = np.full(n, -1e9)
    holds = np.full(n, -1, np.int64)          # connector lane the vehicle holds the right to
    wait_since = np.full(n, -1, np.int64)     # step it came to a halt at an all-way stop
    occ_n = np.zeros(n, np.int64)
    occ_lane = np.zeros((n, _OCC), np.int64)
    occ_u = np.zeros((n, _OCC))
    leader = np.full(n, -1, np.int64)
    leader_gap = np.full(n, np.inf)
    accel = np.zeros(n)
    car_accel = np.zeros(n)                   # against the leader only (MOBIL's a_c)
    v0_eff = np.zeros(n)
    max_decel = L.max_decel

    for t in range(num_steps):
        # --- where everyone is: pose output and lane occupancy ---------------------------
        for i in range(n):
            occ_n[i] = 0
            # a vehicle leaves the map (and the log) when its front reaches the end of its route
            if active[i] and s[i] + D.axle[i] + 0.5 * length[i] > R.length[route[i]]:
                active[i] = False
                holds[i] = -1
            if not active[i]:
                continue
            r = route[i]
            # pose: centreline + lane-change offset + wander, heading along that offset path
            x0 = _sample(R.xy[:, :, 0], r, s[i], spacing)
            y0 = _sample(R.xy[:, :, 1], r, s[i], spacing)
            m = min(s[i] / spacing, R.yaw.shape[1] - 2.0)
            i0 = int(m)
            yaw = R.yaw[r, i0] + (m - i0) * (R.yaw[r, i0 + 1] - R.yaw[r, i0])
            kappa = (R.yaw[r, i0 + 1] - R.yaw[r, i0]) / spacing
            phase = 2.0 * np.pi * odometer[i] / D.wander_wavelength[i] + D.wander_phase[i]
            d = D.wander_amplitude[i] * np.sin(phase)
            dd = D.wander_amplitude[i] * np.cos(phase) * 2.0 * np.pi / D.wander_wavelength[i]
            if lc_source[i] >= 0:
                q = min(max((s[i] - lc_start[i]) / lc_length[i], 0.0), 1.0)
                d += lc_offset[i] * (1.0 - _smooth(q))
                dd -= lc_offset[i] * 30.0 * q * q * (1.0 - q) * (1.0 - q) / lc_length[i]
            out_xy[i, t, 0] = x0 - d * np.sin(yaw)
            out_xy[i, t, 1] = y0 + d * np.cos(yaw)
            out_yaw[i, t] = yaw + np.arctan2(dd, 1.0 - kappa * d)
            out_speed[i, t] = v[i]
            out_valid[i, t] = True
            out_remaining[i, t] = R.length[r] - s[i]
            out_route[i, t] = r

            centre = s[i] + D.axle[i]
            j = _slot(R, r, centre)
            k = R.lanes[r, j]
            u = centre - R.lane_start[r, j]
            half = 0.5 * length[i]
            c = 0
            occ_lane[i, c], occ_u[i, c] = k, u
            c += 1
            if u - half < 0.0 and j > 0:
                p = R.lanes[r, j - 1]
                occ_lane[i, c], occ_u[i, c] = p, u + R.lane_length[p]
                c += 1
            if u + half > R.lane_length[k] and j + 1 < R.lane_count[r]:
                occ_lane[i, c], occ_u[i, c] = R.lanes[r, j + 1], u - R.lane_length[k]
                c += 1
            if u - half < L.diverge_zone:
                for e in range(R.sibling_offsets[k], R.sibling_offsets[k + 1]):
                    if c < _OCC - 2:
                        occ_lane[i, c], occ_u[i, c] = R.siblings[e], u
                        c += 1
            if lc_source[i] >= 0 and _in_old_lane(lc_offset[i], (s[i] - lc_start[i]) / lc_length[i],
                                                  D.width[i]):
                src = lc_source[i]
                station = _sample(R.station, r, s[i], spacing)
                arc_src = _arc_at_station(R.station, src, station, R.length[src], spacing)
                if not np.isnan(arc_src):
                    cs = arc_src + D.axle[i]
                    js = _slot(R, src, cs)
                    occ_lane[i, c], occ_u[i, c] = R.lanes[src, js], cs - R.lane_start[src, js]
                    c += 1
            occ_n[i] = c

        # --- car following ------------------------------------------------------------------
        for i in range(n):
            leader[i], leader_gap[i] = -1, np.inf
            if not active[i]:
                continue
            r = route[i]
            centre = s[i] + D.axle[i]
            # a lane changer follows the new lane only: its change was sized to leave the old
            # lane before the old lane's leader (who never reverses) could be reached
            leader[i], leader_gap[i] = _nearest(R, r, centre, i, length, occ_n, occ_lane, occ_u,
                                                True)
            cap = D.cap_factor[i] * _sample(R.cap, r, centre, spacing)
            v0_eff[i] = min(D.desired_speed[i], cap)
            v_lead = v[leader[i]] if leader[i] >= 0 else 0.0
            car_accel[i] = _acc(v[i], v0_eff[i], leader_gap[i], v_lead, D.time_headway[i],
                                D.min_gap[i], D.max_accel[i], D.comfort_decel[i])

        # --- stop lines, junction rights, crosswalks, lane ends (sequential: rights are claimed
        # in index order so two conflicting claims in one step cannot both succeed) -----------
        for i in range(n):
            if not active[i]:
                continue
            r = route[i]
            a = car_accel[i]
            front = s[i] + D.axle[i] + 0.5 * length[i]
            hw, s0, am, b = D.time_headway[i], D.min_gap[i], D.max_accel[i], D.comfort_decel[i]
            if R.dead_end[r]:
                a = min(a, _acc(v[i], v0_eff[i], R.length[r] - front, 0.0, hw, s0, am, b))
            # release a held connector once the rear has passed its last conflict point
            if holds[i] >= 0:
                clear = R.lane_position[r, holds[i]] + R.clear_arc[holds[i]]
                if np.isnan(clear) or s[i] + D.axle[i] - 0.5 * length[i] > clear:
                    holds[i] = -1
            # the first controlled connector ahead
            jslot = _slot(R, r, s[i] + D.axle[i])
            for jj in range(jslot + 1, R.lane_count[r]):
                q = R.lanes[r, jj]
                line = R.lane_start[r, jj]
                gap_line = line - front
                if gap_line > L.lookahead:
                    break
                if R.entry_signal[q] < 0 and R.entry_stop[q] < 0:
                    continue
                if holds[i] == q:
                    break
                if gap_line < -0.5:
                    holds[i] = q      # already across the line (should not happen): let it go
                    break
                allowed = True
                claim_now = gap_line <= max(L.commit_distance, v[i] * L.commit_time)
                sig = R.entry_signal[q]
                if sig >= 0:
                    state = signal_state[sig, t]
                    if state == _CAUTION:
                        stop_need = v[i] * v[i] / (2.0 * max(gap_line - 0.5, 0.1))
                        clears = v[i] * time_to_stop[sig, t] >= gap_line + 1.0
                        allowed = stop_need > D.stop_decel[i] and clears
                        claim_now = allowed
                    elif state != _GO:
                        allowed = False
                node = R.entry_stop[q]
                if node >= 0:
                    halted = gap_line <= s0 + 2.0 and v[i] < 0.3
                    if halted and wait_since[i] < 0:
                        wait_since[i] = t
                    if not halted:
                        wait_since[i] = -1
                    allowed = halted and (t - wait_since[i]) * dt >= D.stop_wait[i]
                    claim_now = True
                    if allowed:
                        for o in range(n):
                            if (o != i and active[o] and wait_since[o] >= 0
                                    and (wait_since[o] < wait_since[i]
                                         or (wait_since[o] == wait_since[i] and o < i))):
                                # o waits at a line ahead of a connector that conflicts with q
                                ro = route[o]
                                jo = _slot(R, ro, s[o] + D.axle[o])
                                if jo + 1 < R.lane_count[ro] and R.conflict[q, R.lanes[ro, jo + 1]]:
                                    allowed = False
                                    break
                if allowed:
                    for o in range(n):
                        if o == i or not active[o]:
                            continue
                        if holds[o] >= 0 and (R.conflict[q, holds[o]]):
                            allowed = False
                            break
                        for m in range(occ_n[o]):
                            c_o = occ_lane[o, m]
                            if (R.conflict[q, c_o]
                                    and occ_u[o, m] - 0.5 * length[o] < R.clear_arc[c_o]):
                                allowed = False
                        if not allowed:
                            break
                if allowed and leader[i] >= 0 and v[leader[i]] < 2.0:
                    # keep the box clear: no entry unless the car ahead has left room behind it
                    exit_arc = line + R.lane_length[q] + length[i] + s0
                    if front + leader_gap[i] < exit_arc:
                        allowed = False
                if allowed and claim_now:
                    holds[i] = q
                elif not allowed:
                    a = min(a, _acc(v[i], v0_eff[i], gap_line, 0.0, hw, s0, am, b))
                break
            # occupied crosswalks ahead: yield while a stop is still physically possible
            for e in range(R.crosswalk_entry.shape[1]):
                cw = R.crosswalk_id[r, e]
                if cw < 0:
                    break
                gap_cw = R.crosswalk_entry[r, e] - 1.0 - front
                if gap_cw < 0.0 or gap_cw > L.lookahead or not crosswalk_busy[cw, t]:
                    continue
                if v[i] * v[i] <= 2.0 * max_decel * gap_cw:
                    a = min(a, _acc(v[i], v0_eff[i], gap_cw, 0.0, hw, s0, am, b))
            accel[i] = a

            # --- lane change (MOBIL) ----------------------------------------------------------
            if lc_source[i] >= 0 or (t * dt - lc_done_time[i]) < L.change_cooldown:
                continue
            k = R.lanes[r, jslot]
            # a lane that ends forces the change, at any speed (queued traffic must merge too)
            forced = R.dead_end[r] and R.length[r] - s[i] < L.mandatory_distance
            if v[i] < L.change_min_speed and not forced:
                continue
            for side in range(2):
                target = R.change_left[k] if side == 0 else R.change_right[k]
                if target < 0 or (R.dead_end[target] and not R.dead_end[r]):
                    continue
                station = _sample(R.station, r, s[i], spacing)
                arc_t = _arc_at_station(R.station, target, station, R.length[target], spacing)
                if np.isnan(arc_t) or R.length[target] - arc_t < 2.0 * v[i] * D.change_duration[i]:
                    continue
                centre_t = arc_t + D.axle[i]
                nl, gap_l = _nearest(R, target, centre_t, i, length, occ_n, occ_lane, occ_u, True)
                nf, gap_f = _nearest(R, target, centre_t, i, length, occ_n, occ_lane, occ_u, False)
                if gap_l < s0 or gap_f < 2.0:
                    continue
                v0_t = min(D.desired_speed[i],
                           D.cap_factor[i] * _sample(R.cap, target, centre_t, spacing))
                new_own = _acc(v[i], v0_t, gap_l, v[nl] if nl >= 0 else 0.0, hw, s0, am, b)
                gain_f = 0.0
                if nf >= 0:
                    new_f = _acc(v[nf], v0_eff[nf], gap_f, v[i], D.time_headway[nf], D.min_gap[nf],
                                 D.max_accel[nf], D.comfort_decel[nf])
                    if new_f < -D.safe_decel[i] or new_own < -D.safe_decel[i]:
                        continue
                    gain_f = new_f - car_accel[nf]
                elif new_own < -D.safe_decel[i]:
                    continue
                # the old follower gets i's leader as its new leader
                old_f, old_gap = -1, np.inf
                for o in range(n):
                    if leader[o] == i and leader_gap[o] < old_gap:
                        old_f, old_gap = o, leader_gap[o]
                gain_o = 0.0
                if old_f >= 0:
                    gap_o = old_gap + length[i] + leader_gap[i] if leader[i] >= 0 else np.inf
                    v_l = v[leader[i]] if leader[i] >= 0 else 0.0
                    gain_o = _acc(v[old_f], v0_eff[old_f], gap_o, v_l, D.time_headway[old_f],
                                  D.min_gap[old_f], D.max_accel[old_f],
                                  D.comfort_decel[old_f]) - car_accel[old_f]
                bias = L.keep_right_bias if side == 0 else -L.keep_right_bias
                incentive = (new_own - car_accel[i] + D.politeness[i] * (gain_f + gain_o)
                             - D.change_threshold[i] - bias)
                if not (forced and side == 0) and incentive <= 0.0:
                    continue
                # the body must have left the old lane before it reaches where the old lane's
                # leader is now, or the end of an ending lane (whose pavement runs on ~10 m);
                # below ~2.6 v the sideways acceleration of the manoeuvre would exceed ~3 m/s^2
                shortest = max(2.6 * v[i], 10.0)
                change_length = max(v[i] * D.change_duration[i], shortest)
                room = np.inf
                if leader[i] >= 0:
                    room = (leader_gap[i] - 0.5 * s0) / _CLEAR_PROGRESS
                if R.dead_end[r]:
                    room = min(room, (R.length[r] - front + 10.0) / _CLEAR_PROGRESS)
                if room < shortest:
                    continue
                change_length = min(change_length, room)
                # start the change: switch to the target route, remove the sideways offset
                # smoothly over the distance the change takes at the current speed
                x_t = _sample(R.xy[:, :, 0], target, arc_t, spacing)
                y_t = _sample(R.xy[:, :, 1], target, arc_t, spacing)
                yaw_t = _sample(R.yaw, target, arc_t, spacing)
                x_i = _sample(R.xy[:, :, 0], r, s[i], spacing)
                y_i = _sample(R.xy[:, :, 1], r, s[i], spacing)
                lc_offset[i] = -(x_i - x_t) * np.sin(yaw_t) + (y_i - y_t) * np.cos(yaw_t)
                lc_source[i] = r
                lc_start[i] = arc_t
                lc_length[i] = change_length
                route[i] = target
                s[i] = arc_t
                r = target
                # occupy the target lane at once, so nobody else takes this gap this step
                if occ_n[i] < _OCC:
                    jt = _slot(R, target, centre_t)
                    occ_lane[i, occ_n[i]] = R.lanes[target, jt]
                    occ_u[i, occ_n[i]] = centre_t - R.lane_start[target, jt]
                    occ_n[i] += 1
                break

        # --- integrate ------------------------------------------------------------------------
        for i in range(n):
            if not active[i]:
                continue
            a = min(max(accel[i], -max_decel), D.max_accel[i])
            # drivers come to a full stop and set off only when clearly free to; IDM alone would
            # creep towards a stop line at centimetres per second for seconds
            if v[i] == 0.0 and a < 0.3 * D.max_accel[i]:
                a = 0.0
            if a < 0.0 and v[i] + a * dt < 0.1:
                a = min(a, -v[i] / dt)
                ds = v[i] * v[i] / (-2.0 * a)
                v[i] = 0.0            # exactly: the test above must see the standstill
            else:
                ds = v[i] * dt + 0.5 * a * dt * dt
                v[i] += a * dt
            s[i] += ds
            odometer[i] += ds
            if lc_source[i] >= 0 and s[i] - lc_start[i] >= lc_length[i]:
                lc_source[i] = -1
                lc_done_time[i] = t * dt
