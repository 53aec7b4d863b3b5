"""The road layouts of the procedural generator: `_build_road` (a straight or curved two-way
road, with a lane drop or an on-ramp on the forward side where the layout says) and
`_build_intersection` (a signalised or all-way-stop four-way or T intersection, with left-turn
lanes on some approaches). Each draws its dimensions from the scene's rng and writes lanes,
painted lines, kerbs, crosswalks, signals and their phases, sidewalks, parking strips and
pedestrian crossings into a `_Map` (generator_map.py). Conventions as in generator.py.
"""
from __future__ import annotations

import numpy as np

from opted_sim.scenes.generator_config import GeneratorConfig, Layout, _Class
from opted_sim.scenes.generator_map import (
    _Crossing, _Map, _Strip, _line, _reference, _smoothstep, _turn,
)
from opted_sim.scenes.model import LineColour, LineStyle


def _build_road(m: _Map, rng, config: GeneratorConfig, cls: _Class, layout: Layout):
    """A two-way road: straight, curved, with a lane drop or an on-ramp on the forward side.

    Lateral offsets y are measured from the reference line (+ left of the forward direction);
    forward lanes lie right of it (y < 0), lanes counted from the centre outwards.
    """
    w = config.lane_width
    lanes = config.highway_lanes if cls.highway else config.urban_lanes
    n_fwd, n_bwd = (int(n) for n in rng.integers(lanes[0], lanes[1] + 1, 2))
    if layout == Layout.LANE_DROP:
        n_fwd = max(n_fwd, 2)
    length = rng.uniform(520.0, 700.0) if cls.highway else rng.uniform(240.0, 330.0)
    divided = cls.highway and max(n_fwd, n_bwd) >= 2
    median = rng.uniform(1.0, 4.0) if divided else 0.0
    base = median + (1.0 if divided else 0.0)         # inner shoulder of a divided road
    if cls.highway:
        side_fwd = side_bwd = rng.uniform(2.5, 3.2)   # shoulders
    else:
        strips = rng.random(2) < config.parking_probability
        if layout == Layout.LANE_DROP:
            strips[0] = False     # the taper needs the kerb; nobody parks there
        side_fwd, side_bwd = (2.4 if s else 0.6 for s in strips)
    curvature = None
    if layout == Layout.CURVED:
        k_range = config.highway_curvature if cls.highway else config.urban_curvature
        # offset curves (lanes, kerbs, sidewalks) stay smooth while |kappa * y| < 1
        k_max = 0.5 / (base + max(n_fwd, n_bwd) * w + max(side_fwd, side_bwd) + 3.5)
        curvature = (min(k_range[0], k_max), min(k_range[1], k_max))
    ref = _reference(rng, length, curvature)
    white, yellow = LineColour.WHITE, LineColour.YELLOW
    sigma = ref.sigma

    def on_grid(station):
        """Breakpoints on reference vertices, so consecutive lane segments share an end point."""
        return float(sigma[np.argmin(np.abs(sigma - station))])

    # topology of the forward side: which lanes exist between breakpoints
    drop = ramp = None
    breaks = [0.0, length]
    if layout == Layout.LANE_DROP:
        drop = on_grid(rng.uniform(0.45, 0.6) * length)
        taper = 90.0 if cls.highway else 45.0
        breaks = [0.0, drop, length]
    if layout == Layout.ON_RAMP:
        merge = on_grid(rng.uniform(0.3, 0.4) * length)     # aux lane begins
        aux_end = on_grid(merge + rng.uniform(150.0, 250.0) * (1.0 if cls.highway else 0.5))
        taper = 90.0 if cls.highway else 45.0
        ramp_start = on_grid(max(0.0, merge - rng.uniform(120.0, 170.0)))
        ramp_offset = rng.uniform(18.0, 28.0)
        y_aux = -(base + (n_fwd + 0.5) * w)
        y_ramp = y_aux - ramp_offset * (1.0 - _smoothstep((sigma - ramp_start)
                                                           / (merge - ramp_start)))
        ramp = (merge, aux_end)
        breaks = [0.0, merge, aux_end, length]

    def present(i, lo):
        if drop is not None and i == n_fwd - 1:
            return lo < drop
        if ramp is not None and i == n_fwd:
            return ramp[0] <= lo < ramp[1]
        return i < n_fwd

    previous, aux_lane = {}, -1
    for lo, hi in zip(breaks[:-1], breaks[1:]):
        current = {}
        for i in range(n_fwd + 1):
            if not present(i, lo):
                continue
            ending = (drop is not None and i == n_fwd - 1) or (ramp is not None and i == n_fwd)
            current[i] = m.lane(ref.offset(-(base + (i + 0.5) * w), lo, hi),
                                ref.stations(lo, hi), dead_end=ending)
            if i in previous:
                m.connect(previous[i], current[i])
            if ramp is not None and i == n_fwd:
                aux_lane = current[i]
        for i in current:
            if i + 1 in current:
                m.beside(current[i], current[i + 1], change=True)
        previous = current
    if ramp is not None:
        ramp_lane = m.lane(ref.offset(y_ramp, ramp_start, ramp[0]), ref.stations(ramp_start,
                                                                                 ramp[0]))
        m.connect(ramp_lane, aux_lane)
    backward = [m.lane(ref.offset(base + (i + 0.5) * w, 0.0, length, True),
                       ref.stations(0.0, length, True)) for i in range(n_bwd)]
    for i in range(n_bwd - 1):
        m.beside(backward[i], backward[i + 1], change=True)

    # painted lines between lanes
    for i in range(n_fwd):
        if i + 1 < n_fwd:
            hi = drop if (drop is not None and i + 1 == n_fwd - 1) else length
            m.line(ref.offset(-(base + (i + 1) * w), 0.0, hi), LineStyle.BROKEN, white)
        elif ramp is not None:
            m.line(ref.offset(-(base + (i + 1) * w), *ramp), LineStyle.BROKEN, white)
    for i in range(n_bwd - 1):
        m.line(ref.offset(base + (i + 1) * w, 0.0, length, True), LineStyle.BROKEN, white)
    if divided:
        m.line(ref.offset(-base, 0.0, length), LineStyle.SOLID, yellow)
        m.line(ref.offset(base, 0.0, length, True), LineStyle.SOLID, yellow)
        m.edge(ref.offset(-median, 0.0, length, True))
        m.edge(ref.offset(median, 0.0, length))
    else:
        m.line(ref.offset(0.0, 0.0, length), LineStyle.DOUBLE_SOLID, yellow)
    if cls.highway:
        m.line(ref.offset(base + n_bwd * w, 0.0, length, True), LineStyle.SOLID, white)
        if layout in (Layout.STRAIGHT, Layout.CURVED):
            m.line(ref.offset(-(base + n_fwd * w), 0.0, length), LineStyle.SOLID, white)

    # kerbs
    kerb_bwd = np.full_like(sigma, base + n_bwd * w + side_bwd)
    m.edge(ref.offset(kerb_bwd, 0.0, length, True))
    kerb_fwd = np.full_like(sigma, -(base + n_fwd * w + side_fwd))
    if drop is not None:
        kerb_fwd += w * _smoothstep((sigma - drop - 5.0) / taper)
    if ramp is not None:
        kerb_fwd -= w * (1.0 - _smoothstep((sigma - ramp[1] - 5.0) / taper)) * (sigma >= ramp[0])
        # before the merge the outer kerb follows the ramp; the mainline kerb and the ramp's
        # left kerb meet at the gore
        kerb_fwd = np.where(sigma < ramp[0], y_ramp - 0.5 * w - side_fwd, kerb_fwd)
        mainline_kerb = -(base + n_fwd * w + side_fwd)
        ramp_left = y_ramp + 0.5 * w + side_fwd
        gore = sigma[np.argmax((ramp_left >= mainline_kerb) & (sigma >= ramp_start))]
        m.edge(ref.offset(mainline_kerb, 0.0, gore))
        m.edge(ref.offset(ramp_left, ramp_start, gore, True))
        m.edge(ref.offset(kerb_fwd, ramp_start, length))
    else:
        m.edge(ref.offset(kerb_fwd, 0.0, length))

    # parked cars, sidewalks (urban only)
    if not cls.highway:
        for y_kerb, strip, sign, rev in ((kerb_fwd, side_fwd, -1.0, False),
                                         (kerb_bwd, side_bwd, 1.0, True)):
            if ramp is not None and not rev:
                continue
            if strip > 2.0:
                path = ref.offset(y_kerb - sign * 1.2, 0.0, length, rev)
                heading = ref.heading + (np.pi if rev else 0.0)
                m.parking.append(_Strip(path, heading[::-1] if rev else heading))
            m.sidewalks.append(ref.offset(y_kerb + sign * rng.uniform(1.5, 3.0), 0.0, length))


def _build_intersection(m: _Map, rng, config: GeneratorConfig, layout: Layout):
    """A four-way or T intersection of straight legs at right angles.

    Leg k points outward along u_k = (cos, sin)(phi + k pi/2), n_k = u_k turned left; incoming
    lanes lie on the +n side (lane 0 next to the centre line), outgoing lanes on the -n side.
    The T lacks leg 3. A leg may have a dedicated left-turn lane (innermost incoming lane); the
    opposite leg then keeps the same width free on its outgoing side so through lanes line up.
    """
    w = config.lane_width
    legs = [0, 1, 2, 3] if layout == Layout.FOUR_WAY else [0, 1, 2]
    exists = [k in legs for k in range(4)]
    phi = rng.uniform(-np.pi, np.pi)
    u = [np.array([np.cos(phi + k * np.pi / 2), np.sin(phi + k * np.pi / 2)]) for k in range(4)]
    n = [np.array([-d[1], d[0]]) for d in u]
    fewest, most = min(config.urban_lanes[0], 2), min(config.urban_lanes[1], 2)
    lanes_main, lanes_cross = (int(k) for k in rng.integers(fewest, most + 1, 2))
    through = [lanes_main, lanes_cross, lanes_main, lanes_cross]
    left_of = [(k - 1) % 4 for k in range(4)]        # exit leg of a left turn from leg k
    right_of = [(k + 1) % 4 for k in range(4)]
    opposite = [(k + 2) % 4 for k in range(4)]
    turn_lane = [exists[k] and exists[left_of[k]] and exists[opposite[k]]
                 and rng.random() < config.left_turn_lane_probability for k in range(4)]
    shift = [int(turn_lane[opposite[k]]) for k in range(4)]
    strip = 2.4 if rng.random() < config.parking_probability else 0.6
    h_in = [(int(turn_lane[k]) + through[k]) * w + strip for k in range(4)]
    h_out = [(shift[k] + through[k]) * w + strip for k in range(4)]
    corner_radius = rng.uniform(5.0, 9.0)
    crosswalk_width = rng.uniform(3.0, 4.0)
    signalised = rng.random() >= config.stop_sign_fraction

    # distances from the centre: kerb corners end at r_box, then crosswalk, then the stop line
    r_box = [0.0] * 4
    for k in legs:
        sides = []
        if exists[right_of[k]]:
            sides.append(h_out[right_of[k]] + corner_radius)
        if exists[left_of[k]]:
            sides.append(h_in[left_of[k]] + corner_radius)
        r_box[k] = max(sides)
    r_walk = [r + 0.5 + 0.5 * crosswalk_width for r in r_box]
    r_stop = [r + 0.5 + crosswalk_width + 1.5 for r in r_box]
    far = [r + rng.uniform(70.0, 110.0) for r in r_stop]

    def at(k, r, lateral):
        return r * u[k] + lateral * n[k]

    incoming, outgoing = {}, {}
    for k in legs:
        count_in = int(turn_lane[k]) + through[k]
        ids = [m.lane(_line(at(k, far[k], (i + 0.5) * w), at(k, r_stop[k], (i + 0.5) * w)))
               for i in range(count_in)]
        incoming[k] = ids
        outgoing[k] = [m.lane(_line(at(k, r_stop[k], -(shift[k] + j + 0.5) * w),
                                    at(k, far[k], -(shift[k] + j + 0.5) * w)))
                       for j in range(through[k])]
        for a, b in zip(ids[:-1], ids[1:]):
            m.beside(a, b, change=False)      # lane 0, next to the centre line, is the leftmost
        for a, b in zip(outgoing[k][:-1], outgoing[k][1:]):
            m.beside(a, b, change=False)

    # connectors: lane 0 turns left (shared with through traffic unless a turn lane exists),
    # through lanes go straight, the outermost lane also turns right
    for k in legs:
        ids = incoming[k]
        signals = [m.signal(lane) for lane in ids] if signalised else None
        moves = []
        first_through = int(turn_lane[k])
        if exists[left_of[k]]:
            moves.append((0, left_of[k], 0))
        if exists[opposite[k]]:
            moves += [(first_through + j, opposite[k], j) for j in range(through[k])]
        if exists[right_of[k]]:
            moves.append((len(ids) - 1, right_of[k], through[right_of[k]] - 1))
        for lane_index, exit_leg, exit_index in moves:
            start = m.centrelines[ids[lane_index]][-1]
            target_lane = outgoing[exit_leg][exit_index]
            end = m.centrelines[target_lane][0]
            if exit_leg == opposite[k]:
                path = _line(start, end)
            elif exit_leg == right_of[k]:
                path = _turn(start, -u[k], end, u[exit_leg], corner_radius + 0.5 * w + strip)
            else:
                path = _turn(start, -u[k], end, u[exit_leg])
            c = m.lane(path, spawn=False)
            m.connect(ids[lane_index], c)
            m.connect(c, target_lane)
            if signalised:
                m.entry_signal[c] = signals[lane_index]
            else:
                m.entry_stop[c] = 0
        if not signalised:
            m.stop_sign(at(k, r_stop[k], h_in[k] + 0.6))

    # signal phases: opposite left turns together, then opposite through traffic, per axis,
    # where every approach of an axis has a turn lane; otherwise each approach on its own
    if signalised:
        first_signal = {}
        count = 0
        for k in legs:
            first_signal[k] = count
            count += len(incoming[k])

        def lanes_of(k, which):
            ids = list(range(first_signal[k], first_signal[k] + len(incoming[k])))
            return ids[:1] if which == 'left' else ids[1:] if which == 'through' else ids

        for axis in (0, 1):
            pair = [k for k in (axis, axis + 2) if exists[k]]
            if len(pair) == 2 and all(turn_lane[k] for k in pair):
                m.phases.append(lanes_of(pair[0], 'left') + lanes_of(pair[1], 'left'))
                m.phases.append(lanes_of(pair[0], 'through') + lanes_of(pair[1], 'through'))
            else:
                m.phases += [lanes_of(k, 'all') for k in pair]

    # kerbs: one per block between neighbouring legs (rounded corner), the T's far side straight
    for k in legs:
        k2 = right_of[k]
        p0 = at(k, far[k], h_in[k])
        if exists[k2]:
            m.edge(_turn(p0, -u[k], at(k2, far[k2], -h_out[k2]), u[k2], corner_radius))
        else:
            k3 = opposite[k]
            m.edge(_line(p0, at(k3, far[k3], -h_out[k3])))

    # painted lines, crosswalks, pedestrians, parking
    white, yellow = LineColour.WHITE, LineColour.YELLOW
    for k in legs:
        m.line(_line(at(k, r_stop[k], 0.0), at(k, far[k], 0.0)), LineStyle.DOUBLE_SOLID, yellow)
        if shift[k]:
            m.line(_line(at(k, r_stop[k], -shift[k] * w), at(k, far[k], -shift[k] * w)),
                   LineStyle.SOLID, yellow)
        solid_end = min(r_stop[k] + 30.0, far[k])
        for i in range(1, len(incoming[k])):
            m.line(_line(at(k, r_stop[k], i * w), at(k, solid_end, i * w)), LineStyle.SOLID, white)
            m.line(_line(at(k, solid_end, i * w), at(k, far[k], i * w)), LineStyle.BROKEN, white)
        for j in range(1, through[k]):
            y = -(shift[k] + j) * w
            m.line(_line(at(k, r_stop[k], y), at(k, far[k], y)), LineStyle.BROKEN, white)
        lo, hi = r_box[k] + 0.5, r_box[k] + 0.5 + crosswalk_width
        walk = m.crosswalk(np.array([at(k, lo, -h_out[k]), at(k, hi, -h_out[k]),
                                     at(k, hi, h_in[k]), at(k, lo, h_in[k])]))
        if signalised:
            # crossing paths start and end on the sidewalk 1.2 m beyond the kerbs
            path = np.array([at(k, r_walk[k], -h_out[k] - 1.2), at(k, r_walk[k], 0.0),
                             at(k, r_walk[k], h_in[k] + 1.2)])
            m.crossings.append(_Crossing(path, walk, 1.2, 1.2 + h_out[k] + h_in[k]))
        for side, h in ((1.0, h_in[k]), (-1.0, h_out[k])):
            off = h + rng.uniform(1.5, 3.0)
            m.sidewalks.append(_line(at(k, hi + 1.0, side * off), at(k, far[k], side * off)))
            if strip > 2.0 and far[k] - 5.0 > r_stop[k] + 20.0:
                path = _line(at(k, r_stop[k] + 15.0, side * (h - 1.2)),
                             at(k, far[k] - 5.0, side * (h - 1.2)))
                heading = np.arctan2(*(-side * u[k])[::-1])
                m.parking.append(_Strip(path, np.full(len(path), heading)))
