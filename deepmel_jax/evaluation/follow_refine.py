"""Path following with the second stage (follow --refine): the network's localization of the chosen teach keyframe
and its neighbours, and every VO step, refined (nets/refine), with the covariance calibrated on validation tables.

Only what follow needs per keyframe is refined, in fixed-shape batches; it never trains and never reads a test pair
to calibrate. follow.py wraps these callables in its Localizer and fuses by follow.Covariance.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from .. import geometry
from ..data import sampling
from ..errors import ConfigError
from ..nets import inference
from ..nets.refine.model import ANSWER_POINTS
from ..nets.refine.solver import FAILED_VARIANCE
from .evaluate import vo_drift
from .refine import Stage, load_stage  # noqa: F401  (follow loads the stage through this module)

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


def calibrate(stage: Stage, graph, cfg, model, params, pipe, max_rows: int = CALIBRATION_ROWS) -> dict:
    """One kind's calibration on its validation table (cfg.train.task's; evenly spaced max_rows rows), refined
    from the network's own predictions: per DOF, the RMS of error / sigma (sigma from the refinement's covariance)
    over the accepted pairs: the factor the protection level and the fusion multiply sigma by."""
    val = sampling.task_tables(graph, cfg)[1]
    if len(val) == 0:
        raise ConfigError(f"the {cfg.train.task} validation table is empty: the refinement cannot be calibrated")
    val = val[np.unique(np.linspace(0, len(val) - 1, min(max_rows, len(val))).astype(int))]
    init = inference.predict_table(model, params, pipe, val, cfg.eval.symmetric)
    res = stage.refine(val, init)
    ok = accepted(res)
    if not ok.any():
        raise ConfigError(f"no {cfg.train.task} validation pair refined: the refinement cannot be calibrated")
    d = np.asarray(res["xi"], np.float64) - sampling.labels(val).astype(np.float64)
    d[:, 2] = geometry.wrap_angle(d[:, 2])
    var = np.diagonal(np.asarray(res["covariance"], np.float64), axis1=1, axis2=2)
    scale = np.sqrt(np.mean(d[ok] ** 2 / var[ok], axis=0))
    return {
        "rows": int(len(val)),
        "accepted": int(ok.sum()),
        "scale": scale.tolist(),
        "rmse": np.sqrt(np.mean(d[ok] ** 2, axis=0)).tolist(),
    }


def scale_matrix(cov: np.ndarray, scale) -> np.ndarray:
    """cov [..., 3, 3] with each DOF's standard deviation multiplied by scale [3]: S cov S."""
    s = np.asarray(scale, np.float64)
    return np.asarray(cov, np.float64) * s[:, None] * s[None, :]


def refine_vo(stage: Stage, vo_table: np.ndarray, steps: np.ndarray, cal: dict) -> dict[str, np.ndarray]:
    """Every VO step T_{k, k-1} of the live run refined from the network's: "steps" [n-1, 3] and "covariance"
    [n-1, 3, 3] (calibrated). A step not accepted is refined again from the network's turned by each of
    RETRY_DEG (the basin is about +-5 degrees; the network under-turns in sharp turns) and the accepted one of least
    cost kept; one with none keeps the network's estimate with no information (FAILED_VARIANCE), so the next
    localization resets the filter. "accepted" [n-1], "retried" (how many steps were refined again)."""
    steps = np.asarray(steps, np.float64)
    res = stage.refine(vo_table, steps)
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
        again = stage.refine(vo_table[np.repeat(bad, len(turns))], starts)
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
    keyframes' points, and moves off it when it does not. A
    pair not `accepted` is no localization (None / NaN). many(k, cs) answers from what is kept and refines the rest
    from the network's answers (a relocalization's search). variance(k, c) is the diagonal of the refinement's own
    covariance (follow multiplies its sigma by the calibration's scale); covariance(k, c) is the full calibrated
    3x3, for follow.Covariance. Batches: one pair, then NEIGHBOURS pairs (padded): two static shapes.
    """

    def __init__(self, stage: Stage, first_stage: Callable, graph, teach_run, repeat_run, neighbours, T_0_teach, cal):
        self.stage, self.first_stage, self.neighbours, self.cal = stage, first_stage, neighbours, cal
        self.T_0_teach = np.asarray(T_0_teach, np.float64)
        self.live, self.teach = graph.poses(repeat_run), graph.poses(teach_run)
        self.teach_run, self.repeat_run = teach_run, repeat_run
        self.k, self.kept = -1, {}
        self.refined = self.rejected = 0

    def _rows(self, k: int, cs: np.ndarray) -> np.ndarray:
        rows = np.zeros(len(cs), dtype=sampling.PAIR_DTYPE)  # labels stay 0: the solver never reads them
        rows["src_run"], rows["src_pose"] = self.repeat_run, self.live[k]
        rows["tgt_run"], rows["tgt_pose"] = self.teach_run, self.teach[np.asarray(cs)]
        return rows

    def _keep(self, k: int, cs: list[int], init: np.ndarray, batch: int, one_start: bool = False) -> None:
        """Refine teach indices cs (at most `batch`) from init [len(cs), 3], padded to `batch` rows (one_start:
        from init alone, Stage.refine's)."""
        if k != self.k:
            self.k, self.kept = k, {}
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
            self.k, self.kept = k, {}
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
        nb = [int(s) for s in np.asarray(self.neighbours(c)).tolist() if int(s) not in self.kept]
        if xi is not None and nb:
            T_nb_c = geometry.se2_compose(geometry.se2_invert(self.T_0_teach[nb]), self.T_0_teach[c])
            self._keep(k, nb, geometry.se2_compose(T_nb_c, xi[None]), NEIGHBOURS, one_start=True)
        return xi

    def many(self, k: int, cs: np.ndarray) -> np.ndarray:
        self._from_network(k, cs)
        return np.stack([self.kept[int(s)][0] if self.kept[int(s)][0] is not None else np.full(3, np.nan) for s in cs])

    def variance(self, k: int, c: int) -> np.ndarray:
        self._from_network(k, [c])
        return np.diagonal(np.asarray(self.kept[int(c)][1], np.float64)).copy()

    def covariance(self, k: int, c: int) -> np.ndarray:
        self._from_network(k, [c])
        return scale_matrix(self.kept[int(c)][1], self.cal["scale"])


def drift(vo_table: np.ndarray, steps: dict[str, np.ndarray], run: int, name: str) -> dict:
    """Where each set of VO steps of one lap (name -> [n-1, 3] T_{k, k-1}) ends against the truth
    (evaluate.vo_drift's figures)."""
    gt = geometry.integrate_steps(sampling.labels(vo_table).astype(np.float64))
    return {
        key: vo_drift({run: {"gt": gt, "est": geometry.integrate_steps(np.asarray(s, np.float64))}}, {run: name})[0]
        for key, s in steps.items()
    }
