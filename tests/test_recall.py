"""Recall at pose-error thresholds (evaluation/recall.py) against a brute-force count, and its checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from deepmel_jax.config import EvalConfig, load_config
from deepmel_jax.errors import ConfigError
from deepmel_jax.evaluation import recall, tables

RUNS = [3, 5, 8]
THRESHOLDS = ((0.05, 0.5), (0.1, 1.0), (0.25, 2.0), (0.5, 5.0), (5.0, 10.0))


def _hand_made(seed=0):
    """Targets and answers per cell with errors spread over every threshold, wrapped headings and missing answers."""
    rng = np.random.default_rng(seed)
    cells = tables.cell_index(RUNS)
    cell_ids = np.concatenate([np.full(7 + 3 * c, c) for c in range(len(cells))])
    n = len(cell_ids)
    target = np.stack([rng.uniform(-1, 1, n), rng.uniform(-0.5, 0.5, n), rng.uniform(-3.1, 3.1, n)], axis=1)
    trans = rng.choice([0.01, 0.07, 0.2, 0.4, 3.0, 8.0], n) * rng.uniform(0.8, 0.99, n)
    head = np.radians(rng.choice([0.3, 0.8, 1.5, 4.0, 9.0, 20.0], n) * rng.uniform(0.8, 0.99, n))
    ang = rng.uniform(0, 2 * np.pi, n)
    pred = target + np.stack([trans * np.cos(ang), trans * np.sin(ang), head * rng.choice([-1, 1], n)], axis=1)
    pred[::5, 2] += 2 * np.pi  # the same heading a turn away: no error
    pred[::9] = np.nan  # no answer: a miss at every threshold
    return pred, target, cell_ids


def _brute_force(pred, target, rows, t_m, h_deg) -> tuple[int, int]:
    k = 0
    for i in rows:
        if not all(math.isfinite(v) for v in pred[i]):
            continue
        dt = math.sqrt((pred[i][0] - target[i][0]) ** 2 + (pred[i][1] - target[i][1]) ** 2)
        d = pred[i][2] - target[i][2]
        dh = abs(math.degrees(math.atan2(math.sin(d), math.cos(d))))
        k += dt <= t_m and dh <= h_deg
    return k, len(rows)


def test_recall_per_cell_and_pooled_matches_a_brute_force_count():
    pred, target, cell_ids = _hand_made()
    unseen = np.array([r == 8 or m == 8 for r, m in tables.cell_index(RUNS)])
    res = recall.method_recall(pred, target, cell_ids, RUNS, THRESHOLDS, unseen)
    kinds = tables.cell_kinds(RUNS)
    seen_any = set()
    for t_m, h_deg in THRESHOLDS:
        key = recall.threshold_key(t_m, h_deg)
        for c in range(len(kinds)):
            k, n = _brute_force(pred, target, np.flatnonzero(cell_ids == c), t_m, h_deg)
            assert res["cells"][c][key] == k / n
            seen_any.add(k / n)
        for pool, select in (
            ("pooled", np.ones(len(kinds), bool)),
            ("pooled_seen", ~unseen),
            ("pooled_unseen", unseen),
        ):
            for kind in ("vo", "loc"):
                rows = np.flatnonzero(np.isin(cell_ids, np.flatnonzero((kinds == kind) & select)))
                k, n = _brute_force(pred, target, rows, t_m, h_deg)
                assert res[pool][kind] == {"n": n, "recall": res[pool][kind]["recall"]}
                assert res[pool][kind]["recall"][key] == k / n
    assert len(seen_any) > 10 and 0.0 in seen_any  # the errors cover the thresholds, not all hits or all misses


def test_by_condition_is_the_mean_over_the_cells_of_each_pair_seen_and_unseen_apart():
    pred, target, cell_ids = _hand_made(1)
    conditions = {3: "day, green", 5: "night, green", 8: "day, snow"}
    unseen = np.array([r == 8 or m == 8 for r, m in tables.cell_index(RUNS)])
    sec = recall.recall_section(
        {"network": pred, "baseline": pred[::-1]}, target, cell_ids, RUNS, THRESHOLDS, unseen, conditions
    )
    groups = {(g["condition_pair"], g["unseen"]): g for g in sec["by_condition"]}
    assert set(groups) == {
        ("day, green – night, green", False),
        ("day, green – day, snow", True),
        ("day, snow – night, green", True),
    }
    g = groups[("day, green – night, green", False)]
    cells = [tables.cell_index(RUNS).index(rm) for rm in ((3, 5), (5, 3))]
    assert g["cells"] == 2 and g["n"] == int(sum((cell_ids == c).sum() for c in cells))
    for method in ("network", "baseline"):
        per_cell = sec["methods"][method]["cells"]
        for key in g["recall"][method]:
            assert g["recall"][method][key] == pytest.approx(np.mean([per_cell[c][key] for c in cells]))
    # the baseline's answers (reversed rows) are another method's, not the network's
    assert sec["methods"]["baseline"]["cells"] != sec["methods"]["network"]["cells"]


def test_recall_thresholds_default_and_checks():
    assert recall.config_thresholds(EvalConfig()) == THRESHOLDS
    cfg = load_config("default", ["eval.recall_translation_m=[0.3]", "eval.recall_heading_deg=[3]"])
    assert recall.config_thresholds(cfg.eval) == ((0.3, 3.0),)
    for t, h in (([0.3], [3, 4]), ([0.3, 0.3], [3, 3])):  # unpaired, or a pair twice
        with pytest.raises(ConfigError, match="eval.recall_translation_m and eval.recall_heading_deg: expected"):
            load_config("default", [f"eval.recall_translation_m={t}", f"eval.recall_heading_deg={h}"])
    for over in (
        "eval.recall_translation_m=[]",
        "eval.recall_translation_m=[0.1, 0.2, 0.0, 0.5, 5]",
        "eval.recall_heading_deg=[0.5, 1, -2, 5, 10]",
    ):
        with pytest.raises(ConfigError, match=over.split("=")[0] + ": expected"):
            load_config("default", [over])
    for bad in ([], [[0.25]], [[0.25, 2.0, 1.0]], [[0.25, float("nan")]], [[0.0, 2.0]], [[0.1, 1], [0.1, 1]]):
        with pytest.raises(ConfigError, match="--recall"):  # evaluate --recall M DEG
            recall.check_thresholds(bad, "--recall")


def test_worst_pairs_rank_by_the_reference_threshold_and_misses_come_first():
    target = np.zeros((5, 3))
    pred = np.array([[0.1, 0, 0], [0.0, 0, np.radians(3.0)], [0.3, 0, 0], [np.nan] * 3, [0.0, 0, 0]])
    assert recall.reference_threshold(THRESHOLDS) == (0.25, 2.0)
    # scores: 0.4, 1.5, 1.2, inf, 0
    assert list(recall.worst_pairs(pred, target, np.arange(5), THRESHOLDS, k=3)) == [3, 1, 2]
