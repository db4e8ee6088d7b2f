"""The teach run as path following sees it: each keyframe's window of candidates, the choice of the teach keyframe
nearest the propagated estimate, and the relocalization of a lost keyframe by a wide search of the teach run.

Geometry of the pose graph and pure numpy; the localizations a search needs come from the caller's localizer.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ... import geometry
from ...config import EvalConfig
from ...data import sampling
from .. import integrity
from .monitor import localization_evidence


def teach_window(graph, teach_run: int, window: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Candidates around each teach keyframe: (index [n, 2w+1], valid [n, 2w+1], T_{cand, c} planar [n, 2w+1, 3]).

    The teach experience's own motion between its keyframes (the map), from the graph in one vectorised call.
    On a closed-loop route indices wrap around: a repeat that drives the whole loop ends where it began, so its
    last keyframes neighbour its first. A wrapped candidate that is not near costs nothing: its relative pose
    comes from the graph, so it is simply not the nearest.
    """
    poses = graph.poses(teach_run)
    n = len(poses)
    offsets = np.arange(-window, window + 1)
    idx = np.arange(n)[:, None] + offsets[None, :]
    wrap = graph.closed_loop
    if wrap:
        valid = np.ones_like(idx, bool)
        idx = idx % n
    else:
        valid = (idx >= 0) & (idx < n)
        idx = np.clip(idx, 0, n - 1)
    a = np.stack([np.full(idx.size, teach_run), np.repeat(poses, len(offsets))], 1)
    b = np.stack([np.full(idx.size, teach_run), poses[idx.reshape(-1)]], 1)
    rel = geometry.se3_to_xytheta(graph.relative_transforms(a, b)).reshape(n, len(offsets), 3)
    return idx, valid, rel


def ground_truth_teach(graph, repeat_run: int, teach_run: int) -> np.ndarray:
    """Per live keyframe of `repeat_run` (in order), the index into graph.poses(teach_run) of the teach keyframe
    the test-time pairs match it with (same teach vertex, or the nearest along the chain)."""
    return np.searchsorted(graph.poses(teach_run), sampling.matched_poses(graph, repeat_run, teach_run))


def pose_gap(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(translation m, |heading| deg) between planar poses a and b [..., 3] expressed in the same frame."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return (
        np.hypot(a[..., 0] - b[..., 0], a[..., 1] - b[..., 1]),
        np.degrees(np.abs(geometry.wrap_angle(a[..., 2] - b[..., 2]))),
    )


def teach_in_first_frame(graph, teach_run: int) -> np.ndarray:
    """[n, 3] T_{0, c}: every teach keyframe in the first teach keyframe's frame, through the teach chain."""
    teach = graph.poses(teach_run)
    a = np.stack([np.full(len(teach), teach_run), teach], 1)
    b = np.stack([np.full(len(teach), teach_run), np.full(len(teach), teach[0])], 1)
    return geometry.se3_to_xytheta(graph.relative_transforms(a, b))


def relative_poses(graph, a: tuple[int, np.ndarray], b: tuple[int, np.ndarray]) -> np.ndarray:
    """[m, 3] T_{b_i, a_i} planar, for a = (run, poses [m]) and b = (run, poses [m])."""
    (ra, pa), (rb, pb) = a, b
    return geometry.se3_to_xytheta(
        graph.relative_transforms(np.stack([np.full(len(pa), ra), pa], 1), np.stack([np.full(len(pb), rb), pb], 1))
    )


def agreement_tol_m(T_0_teach: np.ndarray, gate_m: float) -> float:
    """A relocalization's agreement tolerance (m): eval.follow_gate_m, and below half the median keyframe spacing,
    so a constant answer placed from two neighbours never agrees with itself."""
    spacing = np.hypot(*np.diff(T_0_teach[:, :2], axis=0).T)
    return min(gate_m, 0.5 * float(np.median(spacing))) if len(spacing) else gate_m


@dataclass(frozen=True)
class Route:
    """The teach run as path following sees it: each keyframe's window of candidates (teach_window), every
    keyframe in the first one's frame, and the agreement tolerance of a relocalization."""

    cand_idx: np.ndarray
    cand_valid: np.ndarray
    cand_rel: np.ndarray
    T_0_teach: np.ndarray
    loop: bool
    tol_m: float
    spacing_m: np.ndarray  # [n] each teach keyframe's mean distance to its neighbours

    @classmethod
    def of(cls, graph, teach_run: int, window: int, gates: EvalConfig) -> "Route":
        T_0_teach = teach_in_first_frame(graph, teach_run)
        spacing = np.hypot(*np.diff(T_0_teach[:, :2], axis=0).T)
        tol_m = agreement_tol_m(T_0_teach, gates.follow_gate_m)
        if graph.closed_loop and len(spacing):
            gaps = np.concatenate([[np.hypot(*(T_0_teach[0, :2] - T_0_teach[-1, :2]))], spacing])
            each = (gaps + np.roll(gaps, -1)) / 2.0
        else:
            each = (
                np.concatenate([spacing[:1], (spacing[:-1] + spacing[1:]) / 2.0, spacing[-1:]])
                if len(spacing)
                else np.zeros(len(T_0_teach))
            )
        return cls(*teach_window(graph, teach_run, window), T_0_teach, graph.closed_loop, tol_m, each)

    @property
    def size(self) -> int:
        return len(self.T_0_teach)

    @property
    def window(self) -> int:
        """The candidate teach keyframes either side of the current one (eval.follow_window)."""
        return (self.cand_idx.shape[1] - 1) // 2

    def with_gate(self, gate_m: float) -> "Route":
        """This route with the agreement tolerance of eval.follow_gate_m = gate_m."""
        return dataclasses.replace(self, tol_m=agreement_tol_m(self.T_0_teach, gate_m))

    def neighbours(self, c: int) -> np.ndarray:
        """The teach keyframes either side of c (wrapping on a loop route)."""
        nb = np.array([c - 1, c + 1])
        return nb % self.size if self.loop else nb[(nb >= 0) & (nb < self.size)]

    def choose(self, c: int, p: np.ndarray) -> tuple[int, np.ndarray, float]:
        """The window's candidate teach keyframe nearest the estimate p = T_{c, k}: (its column o in c's window,
        T_{c', k}, its distance m); cand_idx[c, o] is its teach index."""
        cands = geometry.se2_compose(self.cand_rel[c], p[None])  # T_{c', k} for every candidate c'
        dist = np.where(self.cand_valid[c], np.hypot(cands[:, 0], cands[:, 1]), np.inf)
        o = int(np.argmin(dist))
        return o, cands[o], float(dist[o])

    def carry(self, c: int, o: int, pose: np.ndarray, step_back: np.ndarray) -> np.ndarray:
        """A pose T_{c, k-1} carried by VO (step_back = T_{k-1, k}) and moved to candidate o of c's window."""
        return geometry.se2_compose(self.cand_rel[c, o], geometry.se2_compose(pose, step_back))


def search_candidates(c: int, n: int, search_window: int, stride: int, loop: bool) -> np.ndarray:
    """Teach indices a relocalization tries: every `stride`-th of the whole run (search_window 0) or of c's
    neighbourhood (wrapping on a loop route)."""
    if search_window <= 0:
        return np.arange(0, n, max(1, stride))
    idx = c + np.arange(-search_window, search_window + 1, max(1, stride))
    return np.unique(idx % n) if loop else np.unique(idx[(idx >= 0) & (idx < n)])


def relocalize(
    T_0_teach: np.ndarray,
    cands: np.ndarray,
    loc: np.ndarray,
    loc_before: np.ndarray,
    prior_0: np.ndarray,
    tol_m: float,
    tol_deg: float,
    max_dist_m: float,
    neighbours: int,
    min_support: int,
    num_teach: int,
    loop: bool,
) -> tuple[int, int] | None:
    """The most self-consistent candidate of a wide search, or None: (row into cands, its support).

    loc [m, 3]: the localization network's T_{s, k} against each candidate teach keyframe s at this live keyframe;
    loc_before [m, 3]: its T_{s, k} from the previous live keyframe's search carried by VO (NaN where there was none).
    A candidate counts only when it claims to be near (translation <= max_dist_m: beyond that the network has no
    say) and agrees with itself across the two keyframes (within tol_m and tol_deg): a network that is right about
    s stays right as the vehicle moves, random answers almost never do, and a constant answer (blank images) does
    not follow the motion. Each candidate places the live keyframe in the teach frame (T_{0,s} T_{s,k}); its
    support is the number of counting candidates within `neighbours` teach keyframes that place it within tol_m
    and tol_deg of the same pose (tol_m is below the keyframe spacing, so a constant answer placed from two
    neighbours never agrees). The winner has the most support, ties broken by the placement nearest `prior_0` (the
    VO-propagated pose in the teach frame), and needs at least `min_support`.
    """
    steady_m, steady_deg = pose_gap(loc, loc_before)
    counts = (np.hypot(loc[:, 0], loc[:, 1]) <= max_dist_m) & (steady_m <= tol_m) & (steady_deg <= tol_deg)
    if not counts.any():
        return None
    placed = geometry.se2_compose(T_0_teach[cands], loc)
    d_m, d_deg = pose_gap(placed[:, None], placed[None, :])
    gap = np.abs(cands[:, None] - cands[None, :])
    if loop:
        gap = np.minimum(gap, num_teach - gap)
    agree = (d_m <= tol_m) & (d_deg <= tol_deg) & (gap <= neighbours) & counts[:, None] & counts[None, :]
    np.fill_diagonal(agree, False)
    support = np.where(counts, agree.sum(1), -1)
    to_prior = np.hypot(placed[:, 0] - prior_0[0], placed[:, 1] - prior_0[1])
    best = int(np.lexsort((to_prior, -support))[0])
    return (best, int(support[best])) if support[best] >= min_support else None


def search(
    route: Route,
    c: int,
    k: int,
    propagated: np.ndarray,
    step_back: np.ndarray,
    searched: dict,
    localizer,
    window: int,
    g: EvalConfig,
    limits: integrity.Limits,
) -> tuple[tuple[int, np.ndarray, np.ndarray, int, tuple] | None, dict]:
    """A lost keyframe's relocalization from teach index c: localize against the search candidates, and `relocalize`
    among them with the previous keyframe's answers (`searched`) carried by VO. The winner is accepted only when its
    own protection level is within the alert limits (a wrong restart is worse than staying lost). Returns (found,
    this search's answers: teach index -> T_{s, k}, for the next keyframe); found is (teach index s, T_{s, k}
    localized, T_{s, k} propagated, support, localization_evidence's (bound, sigma, spread)) or None."""
    tries = search_candidates(c, route.size, g.follow_search_window, g.follow_search_stride, route.loop)
    found_loc = localizer.search(k, tries)
    answers = dict(zip(tries.tolist(), found_loc))
    before = np.stack(
        [geometry.se2_compose(searched[s], step_back) if s in searched else np.full(3, np.nan) for s in tries.tolist()]
    )
    prior_0 = geometry.se2_compose(route.T_0_teach[c], propagated)
    found = relocalize(
        route.T_0_teach,
        tries,
        found_loc,
        before,
        prior_0,
        route.tol_m,
        g.follow_gate_deg,
        g.follow_max_teach_distance_m,
        max(window, g.follow_search_stride),
        g.follow_relocalize_support,
        route.size,
        route.loop,
    )
    if found is None:
        return None, answers
    row, support = found
    s = int(tries[row])
    evidence = localization_evidence(route, localizer, k, s, found_loc[row], found_loc[row], limits.kappa)
    if not limits.within(integrity.as_protection(evidence[0], float(route.spacing_m[s]))):
        return None, answers
    # the propagated pose against the new teach keyframe, for the record: T_{s,k} = T_{0,s}^-1 T_{0,c} p
    return (s, found_loc[row], geometry.se2_between(route.T_0_teach[s], prior_0), support, evidence), answers
