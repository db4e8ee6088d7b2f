"""The path-following loop: one `PathTracker.advance` per live keyframe (propagate by VO, choose the teach keyframe,
localize, gate, fuse, bound the error, relocalize when lost) and `follow_path`, the loop over a whole live run.

Networks come in as arrays and callables (a Localizer), so a test can feed it perfect or broken ones; it loads and
writes nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ... import geometry
from ...config import EvalConfig
from ...errors import ConfigError
from .. import integrity
from ..integrity import LOST, TRACKING, UNCERTAIN
from .fusion import Fusion, fuse
from .localizers import Localizer, pose_or_nan
from .monitor import IntegrityMonitor, localization_evidence
from .teach import Route, ground_truth_teach, pose_gap, relative_poses, search

SIGNALS = ("innovation_m", "innovation_deg", "consistency_m", "consistency_deg", "teach_distance_m")


@dataclass
class Track:
    """What path following carries from one live keyframe to the next, besides the integrity monitor's bound."""

    c: int  # the teach index the estimate is relative to
    est: np.ndarray  # T_{c, k}: the estimate
    carried: np.ndarray  # the last accepted localization, carried by VO: what the next one should agree with
    bad_run: int = 0  # bad keyframes in a row
    last_search: dict = field(default_factory=dict)  # the previous keyframe's search: teach index -> T_{s, k-1}


@dataclass
class Step:
    """One live keyframe's outcome, as follow.npz records it."""

    propagated: np.ndarray
    localized: np.ndarray
    fused: np.ndarray
    c: int
    status: int
    signals: tuple[float, ...]  # SIGNALS, in order
    protection: np.ndarray  # [3] the claimed bound: lateral m, heading deg, along-track teach keyframes
    sigma_loc: np.ndarray  # [3] the localization's sigma it rests on: x m, y m, theta rad
    neighbour_spread: np.ndarray  # [3] the localization's disagreement with its neighbours': x m, y m, theta rad
    protection_filter: np.ndarray  # [3] the model-based bound recorded beside `protection` (integrity.filter_bound)
    gate_ok: bool  # the gates passed (EvalConfig.follow_gate_m)
    relocalized: bool = False
    support: int = -1


def gate(
    loc: np.ndarray, propagated: np.ndarray, carried: np.ndarray, teach_distance_m: float, g: EvalConfig
) -> tuple[bool, tuple[float, ...]]:
    """(good, SIGNALS): a localization is good when it exists, is within eval.follow_gate_m / follow_gate_deg of
    the propagated pose and of the carried one, and it and the teach keyframe are within
    follow_max_teach_distance_m of the live keyframe."""
    inn_m, inn_deg = pose_gap(loc, propagated)
    con_m, con_deg = pose_gap(loc, carried)
    far = max(teach_distance_m, float(np.hypot(loc[0], loc[1])))
    good = bool(
        np.isfinite(loc).all()
        and max(inn_m, con_m) <= g.follow_gate_m
        and max(inn_deg, con_deg) <= g.follow_gate_deg
        and far <= g.follow_max_teach_distance_m
    )
    return good, (inn_m, inn_deg, con_m, con_deg, teach_distance_m)


def check_settings(gates: EvalConfig) -> None:
    """ConfigError naming the eval.follow_* setting (window, fusion, detection, alert limits) that cannot work."""
    integrity.check_limits(gates)
    if gates.follow_window < 0 or not 0.0 <= gates.follow_weight_loc <= 1.0:
        raise ConfigError(
            f"eval.follow_window must be >= 0 and eval.follow_weight_loc in [0, 1]; "
            f"got {gates.follow_window} and {gates.follow_weight_loc}"
        )
    if gates.follow_fusion not in ("fixed", "kalman", "variance"):
        raise ConfigError(f'eval.follow_fusion: expected "fixed", "kalman" or "variance", got {gates.follow_fusion!r}')
    for key in ("follow_gate_m", "follow_gate_deg", "follow_max_teach_distance_m"):
        if not getattr(gates, key) > 0:
            raise ConfigError(f"eval.{key} must be > 0, got {getattr(gates, key)}")
    for key, low in (
        ("follow_lost_after", 1),
        ("follow_search_stride", 1),
        ("follow_search_window", 0),
        ("follow_relocalize_support", 0),
    ):
        if getattr(gates, key) < low:
            raise ConfigError(f"eval.{key} must be >= {low}, got {getattr(gates, key)}")


def status_after(bad_run: int, g: EvalConfig) -> int:
    """tracking after a good keyframe, lost from eval.follow_lost_after bad ones in a row, uncertain before."""
    return TRACKING if bad_run == 0 else (LOST if bad_run >= g.follow_lost_after else UNCERTAIN)


class PathTracker:
    """Path following's state from one live keyframe to the next: the track (teach keyframe, estimate, detection),
    the fusion rule's and the integrity monitor's. `advance(k, vo_step, vo_var)` takes live keyframe k.

    A keyframe is good when the gates pass and its protection level is within the alert limits. With
    eval.follow_recovery a localization that fails the gates is not fused, and a lost keyframe searches the teach
    run (teach.search) and, when it finds a winner that the alert limits accept, restarts from that teach
    keyframe's localization; without it (the paper) every localization is fused. Without an estimate the step
    keeps the propagated pose (VO alone), recovery or not.
    """

    def __init__(
        self,
        route: Route,
        c: int,
        est: np.ndarray,
        localizer: Localizer,
        fusion: Fusion,
        window: int,
        g: EvalConfig,
        vo_variance_known: bool,
    ):
        self.route, self.localizer, self.fusion, self.window, self.g = route, localizer, fusion, window, g
        self.track = Track(c, est, est)
        self.monitor = IntegrityMonitor.start(est, g, vo_variance_known and localizer.variance is not None)

    def advance(self, k: int, vo_step: np.ndarray, vo_var: np.ndarray | None, noise=None) -> Step:
        """Live keyframe k, moved by the VO step T_{k, k-1} (vo_step [3]) of calibrated error variance vo_var [3]
        (None: none known, no bound through the fusion and no model-based bound); noise: the step's variance or
        covariance for a Variance or Covariance rule not given the run's."""
        track, route, g, monitor = self.track, self.route, self.g, self.monitor
        step_back = geometry.se2_invert(vo_step)
        p, teach_distance_m = self._choose_teach(step_back)
        loc = pose_or_nan(self.localizer.one(k, track.c))
        good, signals = gate(loc, p, track.carried, teach_distance_m, g)
        self.fusion.propagate(k, vo_step, noise)
        use = (good or not g.follow_recovery) and bool(np.isfinite(loc).all())
        w = self.fusion.weights(k, track.c) if use else 0.0
        track.est = fuse(p, loc, w) if use else p
        evidence = localization_evidence(route, self.localizer, k, track.c, loc, track.est, monitor.kappa)
        monitor.update(track.est, p, loc, use, w, vo_var, vo_step, evidence)
        spacing = float(route.spacing_m[track.c])
        protection = monitor.protection_level(spacing)
        track.bad_run = 0 if good and monitor.limits.within(protection) else track.bad_run + 1
        st = status_after(track.bad_run, g)
        if good:
            track.carried = loc
        searched, track.last_search = track.last_search, {}
        step = Step(
            p,
            loc,
            track.est,
            track.c,
            st,
            signals,
            protection,
            evidence[1],
            evidence[2],
            monitor.filter_protection(evidence[2], spacing),
            good,
        )
        if g.follow_recovery and st == LOST:
            self._recover(step, k, p, step_back, searched)
        return step

    def _choose_teach(self, step_back: np.ndarray) -> tuple[np.ndarray, float]:
        """Propagate the estimate by VO (step_back = T_{k-1, k}) and move it to the window's candidate teach
        keyframe nearest it: (T_{c, k} at the new track.c, its distance m). The carried localization and the
        monitor's shadow estimate move with it."""
        track, route = self.track, self.route
        o, p, dist = route.choose(track.c, geometry.se2_compose(track.est, step_back))
        track.carried = route.carry(track.c, o, track.carried, step_back)
        self.monitor.moved(route, track.c, o, step_back)
        track.c = int(route.cand_idx[track.c, o])
        return p, dist

    def _recover(self, step: Step, k: int, p: np.ndarray, step_back: np.ndarray, searched: dict) -> None:
        """A lost keyframe's relocalization (teach.search); a winner restarts the track, the fusion and the monitor
        from its localization, and `step` records it."""
        track = self.track
        found, track.last_search = search(
            self.route, track.c, k, p, step_back, searched, self.localizer, self.window, self.g, self.monitor.limits
        )
        if found is None:
            return
        track.c, loc, p, step.support, (own, step.sigma_loc, step.neighbour_spread) = found
        spacing = float(self.route.spacing_m[track.c])
        step.protection = integrity.as_protection(own, spacing)
        track.est = track.carried = loc
        self.monitor.restart(loc, own, step.sigma_loc)
        step.protection_filter = self.monitor.filter_protection(step.neighbour_spread, spacing)
        track.bad_run = 0
        self.fusion.restart(k, track.c)
        step.propagated, step.localized, step.fused, step.c, step.relocalized = p, loc, loc, track.c, True


def initial_estimate(graph, teach_run: int, repeat_run: int) -> tuple[np.ndarray, int, np.ndarray]:
    """(the ground-truth teach index of every live keyframe, the first one's c, T_{c, live 0}): the paper starts
    from a known first localization."""
    gt_c = ground_truth_teach(graph, repeat_run, teach_run)
    c = int(gt_c[0])
    est = relative_poses(graph, (repeat_run, graph.poses(repeat_run)[:1]), (teach_run, graph.poses(teach_run)[[c]]))
    return gt_c, c, est[0]


def path_arrays(graph, teach_run: int, repeat_run: int, gt_c, steps: list[Step], with_filter: bool, fusion) -> dict:
    """follow.npz's per-keyframe arrays of live keyframes 1..n-1 from their Steps."""
    live, teach = graph.poses(repeat_run), graph.poses(teach_run)
    n = len(live)
    chosen = np.array([s.c for s in steps], np.int64)
    return {
        "live_pose": live[1:],
        "chosen_teach_index": chosen,
        "chosen_teach_pose": teach[chosen],
        "gt_teach_index": gt_c[1:],
        "gt_teach_pose": teach[gt_c[1:]],
        **{
            key: np.array([getattr(s, key) for s in steps]).reshape(n - 1, 3)
            for key in ("propagated", "localized", "fused")
        },
        "target": relative_poses(graph, (repeat_run, live[1:]), (teach_run, teach[chosen])),
        "status": np.array([s.status for s in steps], np.int8),
        "relocalized": np.array([s.relocalized for s in steps], bool),
        "relocalize_support": np.array([s.support for s in steps], np.int64),
        **{
            key: np.array([getattr(s, key) for s in steps], np.float64).reshape(n - 1, 3)
            for key in ("protection", "sigma_loc", "neighbour_spread")
        },
        **(
            {
                "protection_filter": np.array([s.protection_filter for s in steps], np.float64).reshape(n - 1, 3),
                "gate_ok": np.array([s.gate_ok for s in steps], bool),
            }
            if with_filter
            else {}
        ),
        **{key: np.array([s.signals[i] for s in steps], np.float64) for i, key in enumerate(SIGNALS)},
        **fusion.arrays(),
    }


def follow_path(
    graph,
    teach_run: int,
    repeat_run: int,
    vo_steps: np.ndarray,
    localizer: Localizer | Callable[[int, int], np.ndarray],
    fusion: Fusion,
    window: int,
    gates: EvalConfig | None = None,
    vo_variance: np.ndarray | None = None,
    route: Route | None = None,
) -> dict:
    """Follow `repeat_run` (live) along `teach_run`; returns per-step arrays (keyframes 1..n-1 of the live run).

    vo_steps [n-1, 3]: the VO network's T_{k, k-1} (x_m, y_m, theta_rad) for consecutive live keyframes.
    localizer: a Localizer, or its `one(k, c)` alone. Each step (PathTracker.advance) propagates the last fused
    T_{c, k-1} by VO to T_{c, k}, moves it to the teach keyframe nearest it within `window` of c, localizes
    against it, gates it and fuses by `fusion` (a Fusion: Fixed, Kalman, Variance); "protection" [n-1, 3] is the
    error bound each keyframe claims (lateral m, heading deg, along-track keyframes; the IntegrityMonitor's), and
    each keyframe is tracking, uncertain or lost ("status": the gates of EvalConfig.follow_gate_m and the alert
    limits); with gates.follow_recovery a lost keyframe searches the teach run and, when it finds a winner that the
    alert limits accept, restarts from that teach keyframe's localization.
    gates: an EvalConfig (default: its defaults). The initial estimate is exact: the ground truth to the teach
    keyframe matched with the first live one. vo_variance [n-1, 3]: each VO step's calibrated error variance, for
    the model-based bound recorded beside the status's ("protection_filter"; None: not recorded). route: the
    teach run's Route.of(graph, teach_run, window, gates) where the caller has it already.
    """
    g = gates if gates is not None else EvalConfig()
    localizer = localizer if isinstance(localizer, Localizer) else Localizer(localizer)
    n = len(graph.poses(repeat_run))
    if n < 2:
        raise ConfigError(f"run {repeat_run} has {n} keyframe(s); path following needs at least 2")
    vo_steps = np.asarray(vo_steps, np.float64).reshape(-1, 3)
    if len(vo_steps) != n - 1:
        raise ValueError(f"vo_steps has {len(vo_steps)} rows for {n} live keyframes")
    route = route if route is not None else Route.of(graph, teach_run, window, g)
    gt_c, c, est = initial_estimate(graph, teach_run, repeat_run)
    vo_var = None if vo_variance is None else np.asarray(vo_variance, np.float64).reshape(n - 1, 3)
    tracker = PathTracker(route, c, est, localizer, fusion, window, g, vo_var is not None)
    steps = [tracker.advance(k, vo_steps[k - 1], None if vo_var is None else vo_var[k - 1]) for k in range(1, n)]
    return path_arrays(graph, teach_run, repeat_run, gt_c, steps, vo_var is not None, fusion)
