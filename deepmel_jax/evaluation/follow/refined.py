"""Path following with the second stage (follow --refine): the network's localization of the chosen teach keyframe
and its neighbours, and every VO step, refined (nets/refine), with the covariance calibrated on validation tables.

Only what follow needs per keyframe is refined, in fixed-shape batches; it never trains and never reads a test pair
to calibrate. sources.RefinedSource wraps these callables in a Localizer and fuses by fusion.Covariance.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from ... import geometry
from ...data import sampling
from ...errors import ConfigError
from ...nets import inference
from ...nets.refine.model import ANSWER_POINTS
from ...nets.refine.runtime import same_pose
from ...nets.refine.solver import FAILED_VARIANCE
from ..evaluate import vo_drift
from ..refine import Stage, load_stage  # noqa: F401  (follow loads the stage through this module)

NEIGHBOURS = 2  # the teach keyframes either side of the chosen one: the second static batch shape per keyframe
MIN_POINTS = ANSWER_POINTS  # a refined pair with fewer valid taught points is no localization (nor is a failed one)
RETRY_DEG = (-8.0, -4.0, 4.0, 8.0)  # a VO step not accepted is refined again from the network's turned by these
CALIBRATION_ROWS = 512  # validation rows (evenly spaced) each kind's calibration refines


def accepted(res: dict) -> np.ndarray:
    """[n] bool: refined pairs that count as a localization: not failed, with MIN_POINTS valid points or more. The
    final cost is no gate: its level is set by the conditions of the two images (an Evening or Snow pair costs
    more when right than a same-light pair when wrong), so follow's gates against the propagated pose and the
    neighbours' consistency judge the answer instead."""
    return ~np.asarray(res["failed"], bool) & (res["num_valid"] >= MIN_POINTS)


def calibrate(
    stage: Stage, graph, cfg, model, params, pipe, max_rows: int = CALIBRATION_ROWS, route_of: Callable | None = None
) -> dict:
    """One kind's calibration on its validation table (cfg.train.task's; evenly spaced max_rows rows), refined
    from the network's own predictions: per DOF, the RMS of error / sigma (sigma from the refinement's covariance)
    over the accepted pairs: the factor the protection level and the fusion multiply sigma by. route_of (run ->
    follow.Route; localization): each row's estimate is what follow uses, the row's refinement combined with its
    teach keyframe's neighbours' (`combine`), each refined from the row's refined pose carried to it, from that pose
    alone; "scale_single" and "rmse_single" are the row's own."""
    val = sampling.task_tables(graph, cfg)[1]
    if len(val) == 0:
        raise ConfigError(f"the {cfg.train.task} validation table is empty: the refinement cannot be calibrated")
    val = val[np.unique(np.linspace(0, len(val) - 1, min(max_rows, len(val))).astype(int))]
    init = inference.predict_table(model, params, pipe, val, cfg.eval.symmetric)
    res = stage.refine(val, init)
    ok = accepted(res)
    if not ok.any():
        raise ConfigError(f"no {cfg.train.task} validation pair refined: the refinement cannot be calibrated")
    xi, cov = np.asarray(res["xi"], np.float64), np.asarray(res["covariance"], np.float64)
    out = {"rows": int(len(val)), "accepted": int(ok.sum())}
    if route_of is not None:
        out["scale_single"], out["rmse_single"] = _scale(xi, cov, val, ok)
        xi, cov = _with_neighbours(stage, graph, route_of, val, xi, cov, ok)
    out["scale"], out["rmse"] = _scale(xi, cov, val, ok)
    return out


def _scale(xi, cov, table, ok) -> tuple[list, list]:
    d = geometry.se2_difference(xi, sampling.labels(table))
    var = np.diagonal(cov, axis1=1, axis2=2)
    return np.sqrt(np.mean(d[ok] ** 2 / var[ok], axis=0)).tolist(), np.sqrt(np.mean(d[ok] ** 2, axis=0)).tolist()


def _with_neighbours(stage, graph, route_of, val, xi, cov, ok):
    """Each accepted row's (xi, cov) combined with its teach keyframe's neighbours', as RefinedPairs.one does."""
    routes, rows, owner, carried, T_c_nb = {}, [], [], [], []
    for i in np.flatnonzero(ok):
        run = int(val[i]["tgt_run"])
        if run not in routes:
            routes[run] = route_of(run)
        route, poses = routes[run], graph.poses(run)
        c = int(np.searchsorted(poses, val[i]["tgt_pose"]))
        nbs = route.neighbours(c)
        T = geometry.se2_between(route.T_0_teach[c], route.T_0_teach[nbs]).reshape(-1, 3)  # T_{c, c'}
        for nb, T_nb, x0 in zip(nbs.tolist(), T, geometry.se2_between(T, xi[i])):  # x0: T_{c', k} carried
            row = val[i].copy()
            row["tgt_pose"] = poses[nb]
            rows.append(row)
            owner.append(i)
            carried.append(x0)
            T_c_nb.append(T_nb)
    xi, cov = xi.copy(), cov.copy()
    if not rows:
        return xi, cov
    owner = np.asarray(owner)
    res = stage.refine(np.asarray(rows, dtype=val.dtype), np.asarray(carried), one_start=True)
    good = accepted(res)
    for i in np.unique(owner):
        j = np.flatnonzero((owner == i) & good)
        xi[i], cov[i] = combine(
            xi[i], cov[i], np.asarray(T_c_nb)[j], np.asarray(res["xi"], np.float64)[j], np.asarray(res["covariance"])[j]
        )
    return xi, cov


def combine(xi, cov, T_c_nb, xi_nb, cov_nb) -> tuple[np.ndarray, np.ndarray]:
    """One localization T_{c, k} from c's own (xi [3], cov [3, 3]) and its neighbours' T_{c', k} (xi_nb [m, 3],
    cov_nb [m, 3, 3]) placed in c's frame through T_c_nb [m, 3] (T_{c, c'}) that agree with xi (same_pose: within
    2 cm and 0.3 deg): the information-weighted mean, its heading taken about xi's, and its covariance (the sum of
    the informations, inverted). The same live image is in every term, so the errors are not independent; the
    calibration (on the same combination) absorbs that."""
    xi = np.asarray(xi, np.float64)
    zs, infos = [xi], [np.linalg.inv(np.asarray(cov, np.float64))]
    for T, x, P in zip(np.asarray(T_c_nb, np.float64), np.asarray(xi_nb, np.float64), np.asarray(cov_nb, np.float64)):
        z = geometry.se2_compose(T, x)
        z[2] = xi[2] + geometry.wrap_angle(z[2] - xi[2])
        if not bool(same_pose(z, xi)):
            continue  # an answer elsewhere is no second measurement of this one (the spread still sees it)
        c, s = np.cos(T[2]), np.sin(T[2])
        J = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # d z / d x
        zs.append(z)
        infos.append(np.linalg.inv(J @ P @ J.T))
    total = np.linalg.inv(sum(infos))
    z = total @ sum(L @ v for L, v in zip(infos, zs))
    z[2] = geometry.wrap_angle(z[2])
    return z, total


def scale_matrix(cov: np.ndarray, scale) -> np.ndarray:
    """cov [..., 3, 3] with each DOF's standard deviation multiplied by scale [3]: S cov S."""
    s = np.asarray(scale, np.float64)
    return np.asarray(cov, np.float64) * s[:, None] * s[None, :]


def refine_vo(
    stage: Stage, vo_table: np.ndarray, steps: np.ndarray, cal: dict, live: bool = False
) -> dict[str, np.ndarray]:
    """Every VO step T_{k, k-1} of the live run refined from the network's: "steps" [n-1, 3] and "covariance"
    [n-1, 3, 3] (calibrated). A step not accepted is refined again from the network's turned by each of
    RETRY_DEG (the basin is about +-5 degrees; the network under-turns in sharp turns) and the accepted one of least
    cost kept; one with none keeps the network's estimate with no information (FAILED_VARIANCE), so the next
    localization resets the filter. "accepted" [n-1], "retried" (how many steps were refined again).
    live: the table is one live pair, refined in batches of its own rows (1, then len(RETRY_DEG)) instead of the
    stage's batch size."""
    steps = np.asarray(steps, np.float64)
    res = stage.refine(vo_table, steps, len(vo_table) if live else None)
    xi, cov, ok = (
        np.asarray(res["xi"], np.float64),
        np.asarray(res["covariance"], np.float64),
        accepted(res),
    )
    bad = np.flatnonzero(~ok)
    if len(bad):
        turns = np.deg2rad(np.asarray(RETRY_DEG, np.float64))
        starts = np.repeat(steps[bad], len(turns), axis=0)
        starts[:, 2] += np.tile(turns, len(bad))
        again = stage.refine(vo_table[np.repeat(bad, len(turns))], starts, len(starts) if live else None)
        cost = np.where(accepted(again), again["cost"], np.inf).reshape(len(bad), len(turns))
        best = np.argmin(cost, axis=1)
        for i, j in zip(bad, np.flatnonzero(np.isfinite(cost[np.arange(len(bad)), best]))):
            row = j * len(turns) + best[j]
            xi[i], cov[i], ok[i] = again["xi"][row], again["covariance"][row], True
    return {
        "steps": np.where(ok[:, None], xi, steps),
        "covariance": np.where(ok[:, None, None], scale_matrix(cov, cal["scale"]), FAILED_VARIANCE * np.eye(3)),
        "accepted": ok,
        "retried": int(len(bad)),
    }


class RefinedPairs:
    """The refined localizations of one live run against one teach run, for follow's Localizer.

    one(k, c) refines the network's answer for c, then its neighbours (neighbours(c): the ones follow's protection
    level asks for next) from that refined pose carried along the teach run (T_{c', c} T_{c, k}, T_0_teach [n, 3]
    each teach keyframe in the first one's frame), from that pose alone (no heading starts: those cover the first
    stage's errors, and from an already refined pose a wrong start of lower cost is a false disagreement), and
    keeps them for keyframe k: a neighbour's refinement then asks whether c's pose also explains the next taught
    keyframes' points, and moves off it when it does not. with_neighbours: one(k, c) answers c's refinement combined
    with the neighbours' that agree with it (`combine`; follow --refine, calibrated the same way: calibrate's
    route_of), else c's own. A pair not `accepted` is no localization (None / NaN). many(k, cs) answers
    from what is kept (each keyframe's own refinement) and refines the rest from the network's answers (a
    relocalization's search). variance(k, c) is the diagonal of the covariance of one(k, c)'s answer (follow
    multiplies its sigma by the calibration's scale); covariance(k, c) is the full calibrated
    3x3, for fusion.Covariance. Batches: one pair, then NEIGHBOURS pairs (padded): two static shapes. live_vertex(k):
    the vertex of live keyframe k whose images the stage reads (default graph.poses(repeat_run)[k]; a Follower's).
    """

    def __init__(
        self,
        stage: Stage,
        first_stage: Callable,
        graph,
        teach_run,
        repeat_run,
        neighbours,
        T_0_teach,
        cal,
        with_neighbours: bool = False,
        live_vertex: Callable[[int], tuple[int, int]] | None = None,
    ):
        self.stage, self.first_stage, self.neighbours, self.cal = stage, first_stage, neighbours, cal
        self.with_neighbours = with_neighbours
        self.combined: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.T_0_teach = np.asarray(T_0_teach, np.float64)
        self.teach = graph.poses(teach_run)
        if live_vertex is None:
            live = graph.poses(repeat_run)
            live_vertex = lambda k: (repeat_run, live[k])  # noqa: E731
        self.live_vertex, self.teach_run = live_vertex, teach_run
        self.k, self.kept = -1, {}
        self.refined = self.rejected = 0

    def _rows(self, k: int, cs: np.ndarray) -> np.ndarray:
        rows = np.zeros(len(cs), dtype=sampling.PAIR_DTYPE)  # labels stay 0: the solver never reads them
        rows["src_run"], rows["src_pose"] = self.live_vertex(k)
        rows["tgt_run"], rows["tgt_pose"] = self.teach_run, self.teach[np.asarray(cs)]
        return rows

    def _keep(self, k: int, cs: list[int], init: np.ndarray, batch: int, one_start: bool = False) -> None:
        """Refine teach indices cs (at most `batch`) from init [len(cs), 3], padded to `batch` rows (one_start:
        from init alone, Stage.refine's)."""
        if k != self.k:
            self.k, self.kept, self.combined = k, {}, {}
        pad = batch - len(cs)
        padded = np.asarray(cs + [cs[-1]] * pad)
        init = np.concatenate([np.asarray(init, np.float64), np.repeat(init[-1:], pad, 0)])
        res = self.stage.refine(self._rows(k, padded), init, batch, one_start)
        ok = accepted(res) & np.isfinite(init).all(axis=1)
        for j, s in enumerate(cs):
            self.kept[s] = (np.asarray(res["xi"][j], np.float64) if ok[j] else None, res["covariance"][j])
            self.refined += 1
            self.rejected += int(not ok[j])

    def _from_network(self, k: int, cs) -> None:
        if k != self.k:
            self.k, self.kept, self.combined = k, {}, {}
        todo = [s for s in dict.fromkeys(int(s) for s in cs) if s not in self.kept]
        for i in range(0, len(todo), NEIGHBOURS):
            chunk = todo[i : i + NEIGHBOURS]
            padded = np.asarray(chunk + [chunk[-1]] * (NEIGHBOURS - len(chunk)))
            init = np.asarray(self.first_stage(k, padded), np.float64).reshape(NEIGHBOURS, 3)
            self._keep(k, chunk, init[: len(chunk)], NEIGHBOURS)

    def one(self, k: int, c: int) -> np.ndarray | None:
        c = int(c)
        if k != self.k or c not in self.kept:
            init = np.asarray(self.first_stage(k, np.full(NEIGHBOURS, c)), np.float64).reshape(NEIGHBOURS, 3)[:1]
            self._keep(k, [c], init, 1)
        xi = self.kept[c][0]
        if xi is None:
            return None
        around = [int(s) for s in np.asarray(self.neighbours(c)).tolist()]
        T_c_nb = dict(zip(around, geometry.se2_between(self.T_0_teach[c], self.T_0_teach[around]).reshape(-1, 3)))
        nb = [s for s in around if s not in self.kept]
        if nb:  # refined from T_{c', k} = T_{c, c'}^-1 T_{c, k}
            self._keep(k, nb, geometry.se2_between(np.stack([T_c_nb[s] for s in nb]), xi), NEIGHBOURS, one_start=True)
        if not self.with_neighbours:
            return xi
        got = [s for s in around if self.kept[s][0] is not None]
        self.combined[c] = combine(
            xi,
            self.kept[c][1],
            np.asarray([T_c_nb[s] for s in got]).reshape(-1, 3),
            np.asarray([self.kept[s][0] for s in got]).reshape(-1, 3),
            np.asarray([self.kept[s][1] for s in got]).reshape(-1, 3, 3),
        )
        return self.combined[c][0]

    def many(self, k: int, cs: np.ndarray) -> np.ndarray:
        self._from_network(k, cs)
        return np.stack([self.kept[int(s)][0] if self.kept[int(s)][0] is not None else np.full(3, np.nan) for s in cs])

    def _cov(self, k: int, c: int) -> np.ndarray:
        """The covariance of one(k, c)'s answer: the combined one where one(k, c) combined, else c's own."""
        self._from_network(k, [c])  # keyframe k's answers from here on (self.combined too)
        hit = self.combined.get(int(c))
        return np.asarray(hit[1] if hit is not None else self.kept[int(c)][1], np.float64)

    def variance(self, k: int, c: int) -> np.ndarray:
        return np.diagonal(self._cov(k, c)).copy()

    def covariance(self, k: int, c: int) -> np.ndarray:
        return scale_matrix(self._cov(k, c), self.cal["scale"])


def drift(vo_table: np.ndarray, steps: dict[str, np.ndarray], run: int, name: str) -> dict:
    """Where each set of VO steps of one lap (name -> [n-1, 3] T_{k, k-1}) ends against the truth
    (evaluate.vo_drift's figures)."""
    gt = geometry.integrate_steps(sampling.labels(vo_table).astype(np.float64))
    return {
        key: vo_drift({run: {"gt": gt, "est": geometry.integrate_steps(np.asarray(s, np.float64))}}, {run: name})[0]
        for key, s in steps.items()
    }
