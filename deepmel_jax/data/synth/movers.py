"""Moving objects of a run (the `movers` nuisance): pedestrians on the sidewalk, cyclists at the road's edges and
cars pulling out ahead of the robot, different in every run and at every instant, never in the robot's way.

Pure functions of (options, loop, the run's keyframes, its random stream); the renderer places them per frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .presets import Movers
from .world import CAR, HEAD, PERSON, PLAIN, LoopPath

PEDESTRIAN, CYCLIST, CAR_AHEAD = 0, 1, 2
_TAG = 901
_RANGE_M = 15.0  # a mover exists while it is within this many metres (along the loop) of where it meets the robot
_CLOTHES = np.array(
    [[0.05, 0.05, 0.06], [0.35, 0.04, 0.04], [0.05, 0.12, 0.35], [0.6, 0.55, 0.45], [0.1, 0.3, 0.12], [0.7, 0.5, 0.1]]
)
_SKIN = np.array([[0.55, 0.38, 0.28], [0.35, 0.22, 0.15], [0.7, 0.55, 0.45]])
_PAINT = np.array([[0.5, 0.04, 0.03], [0.05, 0.1, 0.35], [0.6, 0.6, 0.62], [0.04, 0.04, 0.05], [0.75, 0.75, 0.72]])


@dataclass
class MoverPlan:
    """A run's movers: kind, position (arc length s, lateral d) at time t0, velocity along s, and when each exists."""

    kind: np.ndarray  # [m] int
    s0: np.ndarray  # [m] arc length (m) at t0
    d: np.ndarray  # [m] lateral offset, left positive
    v: np.ndarray  # [m] speed along the loop (m/s), negative against the robot's direction
    t0: np.ndarray  # [m] s since the run's first keyframe
    t_start: np.ndarray  # [m] exists from ...
    t_end: np.ndarray  # [m] ... to
    size: np.ndarray  # [m] height of a person (m), length of a car
    color: np.ndarray  # [m,3] clothes or paint
    skin: np.ndarray  # [m,3]
    seed: np.ndarray  # [m] int


def plan(
    opts: Movers, road_half_width_m: float, loop_m: float, s_kf: np.ndarray, t_kf: np.ndarray, seed: int, run: int
) -> MoverPlan:
    """Movers of one run whose keyframes are at arc lengths s_kf (ascending) at times t_kf (s since the first), on a
    loop `loop_m` long.

    Each meets the robot where it is at a random moment: a pedestrian walks the sidewalk 3-15 m ahead, a cyclist
    rides towards the robot on the left edge or overtakes it on the right one, a car pulls out 4-8 m ahead and
    drives off faster than the robot. None crosses the robot's lane, whose lateral offsets stay within 0.4 m."""
    rng = np.random.default_rng([seed, run, _TAG])
    length = float(s_kf[-1] - s_kf[0])
    n = int(rng.poisson(opts.per_100m * length / 100.0))
    mix = np.array([opts.pedestrians, opts.cyclists, opts.cars], np.float64)
    kind = rng.choice(3, size=n, p=mix / mix.sum())
    s_meet = rng.uniform(s_kf[0], s_kf[-1], n)
    t_meet = np.interp(s_meet, s_kf, t_kf)
    kerb = road_half_width_m + 0.18
    s0, d, v = np.zeros(n), np.zeros(n), np.zeros(n)
    t_start, t_end = np.full(n, -np.inf), np.full(n, np.inf)
    size = np.zeros(n)
    for i in range(n):
        if kind[i] == PEDESTRIAN:
            s0[i] = s_meet[i] + rng.uniform(3.0, 15.0)
            d[i] = rng.uniform(kerb + 0.3, kerb + 1.3)
            v[i] = rng.choice([-1.0, 1.0]) * rng.uniform(0.9, 1.6)
            size[i] = rng.uniform(1.55, 1.9)
        elif kind[i] == CYCLIST:
            oncoming = rng.random() < 0.5
            s0[i] = s_meet[i] + (rng.uniform(8.0, 20.0) if oncoming else -rng.uniform(2.0, 6.0))
            d[i] = (road_half_width_m - 0.4) * (1.0 if oncoming else -1.0)
            v[i] = -rng.uniform(3.0, 5.0) if oncoming else rng.uniform(2.5, 4.0)
            size[i] = rng.uniform(1.6, 1.85)
        else:
            s0[i] = s_meet[i] + rng.uniform(4.0, 8.0)
            v[i] = rng.uniform(2.5, 4.0)
            t_start[i] = t_meet[i]  # pulls out then, from a driveway the world does not draw
            size[i] = rng.uniform(3.9, 4.6)
        span = min(_RANGE_M, 0.3 * loop_m) / abs(v[i])  # less on a small loop: a car must not lap the robot
        t_start[i] = max(t_start[i], t_meet[i] - span)
        t_end[i] = t_meet[i] + span
    return MoverPlan(
        kind=kind,
        s0=s0,
        d=d,
        v=v,
        t0=t_meet,
        t_start=t_start,
        t_end=t_end,
        size=size,
        color=np.where(
            (kind == CAR_AHEAD)[:, None],
            _PAINT[rng.integers(len(_PAINT), size=n)],
            _CLOTHES[rng.integers(len(_CLOTHES), size=n)],
        ),
        skin=_SKIN[rng.integers(len(_SKIN), size=n)],
        seed=rng.integers(1 << 30, size=n),
    )


def at(
    plan: MoverPlan, path: LoopPath, t_s: float, tree, kerb_m: float
) -> list[tuple[int, np.ndarray, list, list, list]]:
    """The movers that exist at time t_s: per mover (its index in the plan, bounding-box corners [8,3], box rows,
    cylinder rows, ellipsoid rows), rows as world.Prims.from_rows takes them. `tree` is a KD-tree of path.xy:
    where the loop bends back closer than a mover's own offset (a pedestrian on another stretch of road), it is not
    there."""
    live = np.flatnonzero((plan.t_start <= t_s) & (t_s <= plan.t_end))
    out = []
    for i in live:
        s = plan.s0[i] + plan.v[i] * (t_s - plan.t0[i])
        P, h, N = path.sample(np.array([s]))
        c = P[0] + plan.d[i] * N[0]
        if tree.query(c)[0] < min(abs(plan.d[i]), kerb_m + 0.2) - 0.1:
            continue
        yaw = float(h[0]) + (np.pi if plan.v[i] < 0 else 0.0)
        fwd = np.array([np.cos(yaw), np.sin(yaw)])
        col, skin, sd = plan.color[i].astype(np.float32), plan.skin[i].astype(np.float32), int(plan.seed[i])
        none = [0, 0, 0, 0]
        boxes, cyls, ells = [], [], []
        if plan.kind[i] == CAR_AHEAD:
            hx, hy, hz = plan.size[i] / 2, 0.9, 0.75
            boxes.append(([c[0], c[1], yaw, hx, hy, hz], CAR, col, sd, none))
            r, z1 = np.hypot(hx, hy), 2 * hz
        else:
            height = plan.size[i]
            seat = 0.0
            if plan.kind[i] == CYCLIST:
                boxes.append(([c[0], c[1], yaw, 0.85, 0.04, 0.36], PLAIN, np.float32([0.08, 0.08, 0.09]), sd, none))
                seat = 0.75
                c = c - 0.15 * fwd  # the rider sits behind the bicycle's middle
            top = seat + height * (0.5 if seat else 0.87)
            cyls.append(([c[0], c[1], 0.21, seat, top], PERSON, col, sd, none))
            ells.append(([c[0], c[1], top + 0.12, 0.11, 0.13], HEAD, skin, sd, none))
            r, z1 = (0.9 if seat else 0.25), top + 0.25
        lo = np.array([c[0] - r, c[1] - r, 0.0])
        hi = np.array([c[0] + r, c[1] + r, z1])
        k = np.arange(8)
        sel = np.stack([(k >> 0) & 1, (k >> 1) & 1, (k >> 2) & 1], axis=1).astype(bool)
        out.append((int(i), np.where(sel, hi, lo), boxes, cyls, ells))
    return out
