"""Infer lane connectivity (successors, left/right neighbours) from lane centreline geometry.

Sources such as GPUDrive's WOMD JSON carry lane centrelines but no connectivity. A lane b
succeeds lane a when b starts where a ends, in a compatible direction; b is a's left (right)
neighbour when it runs parallel to a, in the same direction, about one lane width to its left
(right) over a shared stretch.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class LaneGraphConfig:
    successor_gap_m: float = field(default=1.5, metadata={'doc': 'm, max end-to-start distance'})
    successor_angle_rad: float = field(default=1.2, metadata={
        'doc': 'rad, max heading change at the junction (turn connectors start straight)'})
    neighbour_min_m: float = field(default=2.0, metadata={'doc': 'm, min lateral offset'})
    neighbour_max_m: float = field(default=5.5, metadata={'doc': 'm, max lateral offset'})
    neighbour_angle_rad: float = field(default=0.35, metadata={'doc': 'rad, max heading difference'})


def _directions(points: np.ndarray) -> np.ndarray:
    """Unit tangent at each vertex of an (n, 2) polyline (n >= 2)."""
    d = np.gradient(points.astype(np.float64), axis=0)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)


def infer_lane_graph(lanes: list[np.ndarray], config: LaneGraphConfig = LaneGraphConfig()
                     ) -> tuple[list[list[int]], np.ndarray, np.ndarray]:
    """For L lane polylines (each (n, 2), driving direction) return (successors, left, right).

    successors: L lists of lane indices; left, right: (L,) int64, -1 where none.
    """
    count = len(lanes)
    left = np.full(count, -1, np.int64)
    right = np.full(count, -1, np.int64)
    successors: list[list[int]] = [[] for _ in range(count)]
    usable = [i for i, p in enumerate(lanes) if len(p) >= 2]
    if not usable:
        return successors, left, right
    starts = np.array([lanes[i][0] for i in usable], np.float64)
    start_dirs = np.array([_directions(lanes[i])[0] for i in usable])
    start_tree = cKDTree(starts)
    cos_succ = np.cos(config.successor_angle_rad)
    cos_par = np.cos(config.neighbour_angle_rad)
    for a in usable:
        end, end_dir = lanes[a][-1], _directions(lanes[a])[-1]
        for j in start_tree.query_ball_point(end, config.successor_gap_m):
            b = usable[j]
            if b != a and start_dirs[j] @ end_dir >= cos_succ:
                successors[a].append(b)

    # Neighbours: at every lane vertex look for vertices of other lanes that run parallel, in the
    # same direction, at a lateral offset; per side, the lane seen at most vertices (nearest on
    # ties) wins.
    owner = np.concatenate([np.full(len(lanes[i]), i) for i in usable])
    pts = np.concatenate([lanes[i] for i in usable]).astype(np.float64)
    dirs = np.concatenate([_directions(lanes[i]) for i in usable])
    k = min(32, len(pts))
    dist, hit = cKDTree(pts).query(pts, k=k, distance_upper_bound=config.neighbour_max_m)
    src = np.repeat(np.arange(len(pts)), k).reshape(len(pts), k)
    found = np.isfinite(dist)
    src, hit = src[found], hit[found]
    delta = pts[hit] - pts[src]
    normal = np.stack([-dirs[src, 1], dirs[src, 0]], axis=1)
    offset = np.einsum('ij,ij->i', delta, normal)
    along = np.abs(np.einsum('ij,ij->i', delta, dirs[src]))
    keep = ((owner[hit] != owner[src]) & (np.einsum('ij,ij->i', dirs[hit], dirs[src]) >= cos_par)
            & (np.abs(offset) >= config.neighbour_min_m) & (along <= 2.0))
    a_idx, b_idx, off = owner[src][keep], owner[hit][keep], offset[keep]
    for side, target in ((1.0, left), (-1.0, right)):
        on_side = np.sign(off) == side
        if not on_side.any():
            continue
        pairs, inverse, votes = np.unique(np.stack([a_idx[on_side], b_idx[on_side]], 1), axis=0,
                                          return_inverse=True, return_counts=True)
        nearest = np.full(len(pairs), np.inf)
        np.minimum.at(nearest, inverse.ravel(), np.abs(off[on_side]))
        # Sort by (lane, votes, -distance) so the last row per lane is its best neighbour.
        order = np.lexsort((-nearest, votes, pairs[:, 0]))
        best = pairs[order]
        last = np.r_[best[1:, 0] != best[:-1, 0], True]
        target[best[last, 0]] = best[last, 1]
    return successors, left, right
