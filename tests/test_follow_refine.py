"""Path following with the refinement (follow --refine): the covariance fusion on hand numbers, and the whole
command on the tiny synthetic world with an unlearned refinement and random networks."""

from __future__ import annotations

import base64
import dataclasses
import json
import re
import subprocess

import numpy as np
import pytest

from deepmel_jax.config import RefineConfig
from deepmel_jax.errors import ConfigError
from deepmel_jax.evaluation import follow as fo
from deepmel_jax.evaluation import integrity
from deepmel_jax.evaluation.tables import fmt_sig, pct
from deepmel_jax.nets.checkpoints import Checkpoints

from conftest import chromium


def test_covariance_fusion_weights_by_the_full_covariance():
    # one VO step 1 m straight ahead, covariance diag(0.04 m^2, 0.01 m^2, 0.0004 rad^2): the inverse step's
    # Jacobian J = [[-1, 0, 0], [0, -1, 1], [0, 0, -1]] puts the heading's variance into y, correlated -0.0004
    q = np.diag([0.04, 0.01, 0.0004])[None]
    R = np.diag([0.04, 1e6, 1e-12])  # the localization: as good as VO in x, nothing in y, exact in heading
    fusion = fo.Covariance(q, lambda k, c: R)
    fusion.propagate(1, np.array([1.0, 0.0, 0.0]))
    np.testing.assert_allclose(fusion.P, [[0.04, 0, 0], [0, 0.0104, -0.0004], [0, -0.0004, 0.0004]], atol=1e-15)
    K = fusion.weights(1, 0)
    # x: equal variances, half the weight; heading: all of it; y: nothing from its own measurement, but the
    # heading's correction moves it by P_y0 / P_00 = -1 per radian (the correlation the per-DOF filters drop)
    np.testing.assert_allclose(K, [[0.5, 0, 0], [0, 0, -1], [0, 0, 1]], atol=1e-6)
    np.testing.assert_allclose(np.diag(fusion.P), [0.02, 0.01, 0.0], atol=1e-8)
    np.testing.assert_allclose(fusion.arrays()["gain"][0], [0.5, 0.0, 1.0], atol=1e-6)
    fused = fo.fuse(np.zeros(3), np.array([0.2, 0.5, 0.01]), K)
    np.testing.assert_allclose(fused, [0.1, -0.01, 0.01], atol=1e-6)
    # the fused variance follow records for the model-based bound: the same Joseph form on the diagonals
    np.testing.assert_allclose(
        integrity.fused_variance(np.array([0.04, 0.0104, 0.0004]), K, np.diag(R)),
        [0.02, 0.0104 + 0.0004, 0.0],
        atol=1e-6,
    )
    # a restart takes the localization's covariance
    fusion.restart(2, 0)
    np.testing.assert_array_equal(fusion.P, R)


def test_a_gain_matrix_wraps_the_heading_and_per_dof_weights_are_unchanged():
    p, z = np.array([0.0, 0.0, np.pi - 0.1]), np.array([1.0, 2.0, -np.pi + 0.1])
    out = fo.fuse(p, z, np.eye(3) * 0.5)
    np.testing.assert_allclose(out[:2], [0.5, 1.0], atol=1e-12)
    assert abs(np.cos(out[2]) + 1.0) < 1e-12  # at +-pi: across the seam, not through 0
    # the paper's and the per-DOF weights keep their circular mean (the default path is the code it was)
    w = np.array([0.7, 0.3, 0.5])
    s = (1 - w[2]) * np.sin(p[2]) + w[2] * np.sin(z[2])
    c = (1 - w[2]) * np.cos(p[2]) + w[2] * np.cos(z[2])
    np.testing.assert_array_equal(fo.fuse(p, z, w), [0.7, 0.6, np.arctan2(s, c)])
    P, R = np.array([0.04, 0.01, 0.0004]), np.array([0.01, 0.09, 0.0001])
    np.testing.assert_array_equal(integrity.fused_variance(P, 0.7, R), (1 - 0.7) ** 2 * P + 0.7**2 * R)
    np.testing.assert_array_equal(integrity.fused_variance(P, w, R), (1 - w) ** 2 * P + w**2 * R)


def refine_workdir(path):
    """An unlearned refinement (gradient features: no network to train) at a small size, as train writes it."""
    path.mkdir(parents=True)
    rc = RefineConfig(features="gradient", iterations=[1], gradient_sigmas=[1.0], grid_rows=12, grid_cols=12)
    saved = {
        "refine": dataclasses.asdict(rc),
        "train": {"batch_size": 2},
        "data": {"image_width": 128, "image_height": 96},
    }
    (path / "config.json").write_text(json.dumps(saved))
    with Checkpoints(path) as ck:
        ck.save(ck.latest, 0, {"params": {"log10_damping": np.full((1, 3), -1.0, np.float32)}}, {})
    return path


def test_refined_follow_on_the_tiny_world(tiny_synth, tmp_path):
    from conftest import random_workdir

    vo, _ = random_workdir(tmp_path / "vo", "vo", 1)
    loc, _ = random_workdir(tmp_path / "loc", "loc", 2)
    ref = refine_workdir(tmp_path / "ref")
    kw = dict(teach_run=0, repeat_run=3, data_root=tiny_synth, progress=False)
    cache = fo.RefineCache()
    res = fo.follow(vo, loc, out=tmp_path / "refined", refine=ref, refine_cache=cache, **kw)
    path = np.load(tmp_path / "refined" / "follow.npz")
    # follow --all's next pair reuses the loaded refinement (its programs, images and points) and answers the same
    stage = cache.stage
    fo.follow(vo, loc, out=tmp_path / "again", refine=ref, refine_cache=cache, **kw)
    assert cache.stage is stage
    again = np.load(tmp_path / "again" / "follow.npz")
    assert set(again.files) == set(path.files)
    for key in path.files:
        np.testing.assert_array_equal(again[key], path[key], err_msg=key)
    other = refine_workdir(tmp_path / "other")
    assert fo.refine_stage(cache, other, stage.data.graph, stage.cfg, stage.data.images).workdir == str(other.resolve())
    n = res["n"]
    assert np.isfinite(path["fused"]).all() and np.isfinite(path["propagated"]).all()
    assert set(np.unique(path["status"])) <= {fo.TRACKING, fo.UNCERTAIN, fo.LOST}
    assert sum(res["status_counts"].values()) == n and res["weight_loc"] == "covariance"
    r = res["refine"]
    # the chosen teach keyframe and its neighbours, refined once per keyframe; every VO step refined
    assert n <= r["localizations_refined"] <= 3 * n and set(r["vo_drift"]) == {"network", "refined"}
    for kind in ("loc", "vo"):
        cal = r["calibration"][kind]
        assert 0 < cal["accepted"] <= cal["rows"] and all(np.isfinite(cal["scale"])) and min(cal["scale"]) > 0
    # a keyframe whose refined localization was not accepted has none (NaN), and is counted as such
    ok = np.isfinite(path["localized"]).all(1)
    assert (~ok).sum() == res["localization_failures"] <= r["localizations_rejected"]
    # the refined VO steps are the ones propagated: the lap they integrate to is not the network's
    assert r["vo_drift"]["refined"]["end_error_m"] != r["vo_drift"]["network"]["end_error_m"]
    saved = json.loads((tmp_path / "refined" / "follow.json").read_text())
    assert r["vo_steps_accepted"] <= n and saved["refine"]
    # the record says how the status's bound was formed: the refinement's variances make it the fused one
    assert saved["integrity"]["bound"] == {
        "protection": "fused",
        "protection_used": "fused",
        "vo_walk": ["theta"],
        "shadow": True,
        "observed_coupling": True,
    }
    # a user's mistakes: no trained refinement there, or nothing for it to refine
    with pytest.raises(ConfigError, match="no trained refinement there"):
        fo.follow(vo, loc, out=tmp_path / "none", refine=tmp_path / "no-such-refinement", **kw)
    with pytest.raises(ConfigError, match="--localizer network"):
        fo.follow(vo, None, out=tmp_path / "base", localizer="baseline", refine=ref, **kw)


@pytest.fixture(scope="module")
def refined_evaluation(tiny_synth, tmp_path_factory):
    """evaluate --refine --baseline on runs 0 and 3 of the tiny world: random networks, the unlearned refinement and
    the classical baseline: (evaluate's result, its folder)."""
    from deepmel_jax.config import load_config
    from deepmel_jax.data.posegraph import PoseGraph
    from deepmel_jax.evaluation import baseline as bl
    from deepmel_jax.evaluation import evaluate as ev

    from conftest import random_workdir

    base = tmp_path_factory.mktemp("refined-evaluation")
    graph = PoseGraph.from_dataset(tiny_synth, check_images=False)
    calib, params = bl.load_calibration(tiny_synth), bl.BaselineParams()
    bl.run_baseline(graph, load_config("tiny"), calib, params, [0, 3], base / "baseline", workers=1, progress=False)
    vo, _ = random_workdir(base / "vo", "vo", 1)
    loc, _ = random_workdir(base / "loc", "loc", 2)
    ref = refine_workdir(base / "ref")
    kw = dict(runs=[0, 3], progress=False, refine=ref, baseline=base / "baseline")
    return ev.evaluate(vo, loc, data_root=tiny_synth, out=base / "eval", **kw), base / "eval"


def test_evaluate_with_refine_refines_every_cell_from_the_networks_own_predictions(refined_evaluation):
    """evaluate --refine on the tiny world: the refinement's table has every cell of rmse.json, and its first-stage
    RMSE per cell is rmse.json's (it starts from the predictions evaluate wrote, not from noise); the refined
    poses move off the network's."""
    res, out = refined_evaluation
    refined = json.loads((out / "refine" / "refine.json").read_text())
    assert refined["runs"] == [0, 3] and set(refined["kinds"]) == {"vo", "loc"} == set(res["refine"]["kinds"])
    names = res["run_names"]
    cells = {f"{names[str(c['repeat'])]} on {names[str(c['teach'])]}": c for c in res["cells"]}
    for kind, k in refined["kinds"].items():
        assert k["init"].startswith("network (")
        rows = {r["cell"]: r for r in k["rows"] if not r["cell"].startswith("pooled")}
        assert set(rows) == {name for name, c in cells.items() if c["kind"] == kind}
        for name, row in rows.items():
            for dof in ("x_m", "y_m", "theta_deg"):
                assert row["first_stage"][dof] == pytest.approx(cells[name]["rmse"][dof], rel=1e-5)
        # the cells with a condition the networks never trained on, pooled apart (as rmse.json flags them)
        split = {r["cell"]: r["n"] for r in k["rows"] if r["cell"].startswith("pooled, ")}
        unseen = sum(c["n"] for c in cells.values() if c["kind"] == kind and c["unseen_condition"])
        if 0 < unseen < k["rows"][-1]["n"]:
            assert split == {"pooled, unseen condition": unseen, "pooled, seen conditions": k["rows"][-1]["n"] - unseen}
        else:
            assert split == {}
    assert any(r["cell"] == "pooled, unseen condition" for k in refined["kinds"].values() for r in k["rows"])
    pooled = refined["kinds"]["loc"]["rows"][-1]
    assert pooled["n"] == sum(c["n"] for c in res["cells"] if c["kind"] == "loc")
    assert pooled["first_stage"] != pooled["refined"]  # the refinement moved the poses


def _cells_text(row: str) -> list[str]:
    """A table row's <td> texts, tags stripped (a cell's x, y, θ divs run together)."""
    return [re.sub(r"<[^>]+>", "", td).strip() for td in re.findall(r"<td[^>]*>(.*?)</td>", row, re.S)]


def _dofs_text(rmse: dict) -> str:
    dofs = (("x_m", "x", "m"), ("y_m", "y", "m"), ("theta_deg", "θ", "°"))
    return "".join(f"{s} {fmt_sig(rmse[k])}{u}" for k, s, u in dofs)


@pytest.mark.skipif(chromium() is None, reason="no chromium on PATH (apt-get install -y chromium)")
def test_the_report_with_a_refinement_shows_its_rows_and_recall_in_chromium(refined_evaluation, tmp_path):
    """evaluate --refine --baseline's report.html as headless Chromium renders it: each row of refine.json (the first
    stage, the refinement and the baseline on its pairs) with its figures, the recall of all three by condition pair
    (the first stage's being rmse.json's network recall), and the alignment figure, after the first stage's table."""
    from deepmel_jax.evaluation import report

    res, out = refined_evaluation
    refined = json.loads((out / "refine" / "refine.json").read_text())
    shot = tmp_path / "shot.png"
    cmd = [chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars"]
    cmd += [f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1400,2400", f"--screenshot={shot}"]
    dom = subprocess.run(
        cmd + ["--dump-dom", (out / "report.html").as_uri()], check=True, capture_output=True, text=True, timeout=120
    ).stdout
    assert shot.stat().st_size > 10000
    # the system sections sit after the first stage's table, before its own recall
    assert dom.index("RMSE table") < dom.index(report.SYSTEM_BEGIN) < dom.index("Recall at pose-error thresholds")
    system = dom.split(report.SYSTEM_BEGIN)[1].split(report.SYSTEM_END)[0]
    for kind, k in refined["kinds"].items():
        table = re.search(rf'<table class="rmse" id="refine-{kind}">(.*?)</table>', system, re.S).group(1)
        shown = {
            re.search(r"<th>(.*?)</th>", row).group(1): _cells_text(row)
            for row in re.findall(r"<tr[^>]*>(.*?)</tr>", table.split("<tbody>")[1], re.S)
        }
        assert list(shown) == [r["cell"] for r in k["rows"]]
        for r in k["rows"]:
            b = r["on_baseline_pairs"]
            assert shown[r["cell"]] == [
                str(r["n"]),
                _dofs_text(r["first_stage"]),
                _dofs_text(r["refined"]),
                str(r["refine_failed"]),
                f"{b['n']} ({pct(r['baseline_coverage'])})",
                _dofs_text(b["baseline"]),
                _dofs_text(b["first_stage"]),
                _dofs_text(b["refined"]),
            ], r["cell"]
    # recall of all three by condition pair, at evaluate's thresholds; the first stage's is the network's own
    sec = refined["recall"]
    assert [th["key"] for th in sec["thresholds"]] == [th["key"] for th in res["recall"]["thresholds"]]
    groups = sec["by_condition"]
    assert groups and all(set(g["recall"]) == {"first stage", "refined", "baseline"} for g in groups)
    for g, net in zip(groups, res["recall"]["by_condition"], strict=True):
        assert g["recall"]["first stage"] == pytest.approx(net["recall"]["network"])
        assert g["recall"]["baseline"] == pytest.approx(net["recall"]["baseline"])
    assert any(g["recall"]["refined"] != g["recall"]["first stage"] for g in groups)
    rows = [_cells_text(row) for row in re.findall(r"<tr[^>]*>(.*?)</tr>", system, re.S)]
    for g in groups:
        for method, rec in g["recall"].items():
            want = [method] + [pct(rec[th["key"]]) for th in sec["thresholds"]]
            assert any(row[-len(want) :] == want for row in rows), (g["condition_pair"], method)
    # the refinement's alignment figure, embedded as evaluate_refinement drew it
    b64 = re.search(r'alt="alignment.png" src="data:image/png;base64,([^"]+)"', system).group(1)
    assert base64.b64decode(b64) == (out / "refine" / "alignment.png").read_bytes()


def test_the_refined_localizer_regresses_then_refines_in_one_call(tiny_synth, tmp_path):
    """RefinedLocalizer on the tiny world: its first stage is deepmel_jax.predict of the network (as evaluate runs
    it), its answer the evaluation's refinement of the same pairs from that first stage, in any batch count; a
    callable first stage (a deployed Localizer) is used as given; a wrong image size is a one-line error."""
    import deepmel_jax
    from deepmel_jax.config import load_config
    from deepmel_jax.data import sampling
    from deepmel_jax.data.pipeline import ImageCache, load_batch
    from deepmel_jax.data.posegraph import PoseGraph
    from deepmel_jax.evaluation.refine import load_stage
    from deepmel_jax.nets.refine.localizer import RefinedLocalizer

    from conftest import random_workdir

    loc, _ = random_workdir(tmp_path / "loc", "loc", 2)
    ref = refine_workdir(tmp_path / "ref")
    graph = PoseGraph.from_dataset(tiny_synth, check_images=False)
    cfg = load_config("tiny")
    rows = sampling.task_tables(graph, cfg)[1][:3]  # 3 pairs: the refinement's batch of 2, and one padded
    images = load_batch(ImageCache(graph, 128, 96, 64 << 20), rows, np.arange(3))["images"]
    model, params, net_cfg = deepmel_jax.load(loc)
    first = deepmel_jax.predict(model, params, images, symmetric=net_cfg.eval.symmetric)
    stage = load_stage(ref, graph, cfg)
    localizer = RefinedLocalizer.open(ref, loc, calibration=tiny_synth)
    out = localizer.localize(images)
    np.testing.assert_allclose(out["first_stage"], first, atol=1e-6)
    want = stage.refine(rows, first)
    for k in ("xi", "cost", "covariance"):
        np.testing.assert_allclose(out[k], want[k], rtol=1e-4, atol=1e-6, err_msg=k)
    np.testing.assert_array_equal(out["num_valid"], want["num_valid"])
    assert not np.allclose(out["xi"], first)  # it refined
    np.testing.assert_allclose(localizer.predict(images), out["xi"])
    labels = sampling.labels(rows)
    given = RefinedLocalizer.open(ref, lambda im: labels[: len(im)], calibration=tiny_synth)
    np.testing.assert_allclose(given(images), stage.refine(rows, labels)["xi"], rtol=1e-4, atol=1e-6)
    with pytest.raises(ConfigError, match=r"\[B, 96, 128, 12\]"):
        localizer.predict(images[:, :48])


def test_a_refined_pair_counts_unless_it_failed_or_kept_too_few_points():
    """follow's acceptance of a refined pair: not failed and MIN_POINTS valid points; its cost is no gate (a right
    Evening or Snow pair costs more than a wrong same-light one)."""
    from deepmel_jax.evaluation.follow import refined as fr

    res = {
        "failed": np.array([False, True, False, False, False]),
        "num_valid": np.array([40, 40, fr.MIN_POINTS - 1, fr.MIN_POINTS, 200]),
        "cost": np.array([9.0, 0.0, 0.0, 0.01, 0.3]),
    }
    np.testing.assert_array_equal(fr.accepted(res), [True, False, False, True, True])


def test_a_localization_s_neighbours_are_refined_from_its_refined_pose_alone():
    """RefinedPairs.one(k, c): c refined from the network's answer with the heading starts, then c's neighbours
    from c's refined pose carried along the teach run, from that pose alone (one_start: a turned start of lower
    cost would be a false disagreement); a refined pair not accepted is no localization."""
    from deepmel_jax import geometry
    from deepmel_jax.evaluation.follow import refined as fr

    calls = []

    class Stage:
        def refine(self, rows, init, batch_size=None, one_start=False):
            calls.append((rows["tgt_pose"].tolist(), np.asarray(init, np.float64), one_start))
            n = len(rows)
            xi = np.asarray(init, np.float64) + [0.01, 0.0, 0.0]  # the refinement moves every pose by 1 cm
            return {
                "xi": xi,
                "covariance": np.tile(np.eye(3) * 1e-4, (n, 1, 1)),
                "failed": np.zeros(n, bool),
                "num_valid": np.full(n, fr.MIN_POINTS if not one_start else fr.MIN_POINTS - 1),
            }

    class Graph:
        def poses(self, run):
            return np.arange(10) + 100 * run

    T_0_teach = np.stack([np.arange(10) * 0.25, np.zeros(10), np.zeros(10)], 1)  # a straight teach run
    network = np.array([0.05, 0.02, 0.01])

    def refined_pairs(stage, **kw):  # live run 2 along teach run 1, the network's answer constant
        return fr.RefinedPairs(
            stage,
            lambda k, cs: np.tile(network, (len(cs), 1)),
            Graph(),
            1,
            2,
            lambda c: np.array([c - 1, c + 1]),
            T_0_teach,
            {"scale": [1.0, 1.0, 1.0]},
            **kw,
        )

    pairs = refined_pairs(Stage())
    xi = pairs.one(3, 4)
    np.testing.assert_allclose(xi, network + [0.01, 0, 0])
    (c_rows, c_init, c_one), (nb_rows, nb_init, nb_one) = calls
    assert c_rows == [104] and not c_one and nb_rows == [103, 105] and nb_one
    np.testing.assert_allclose(c_init[0], network)
    T_nb_c = geometry.se2_compose(geometry.se2_invert(T_0_teach[[3, 5]]), T_0_teach[4])
    np.testing.assert_allclose(nb_init, geometry.se2_compose(T_nb_c, xi[None]), atol=1e-6)
    # the neighbours kept too few points here: no localization against them, and they are not refined again
    assert np.isnan(pairs.many(3, np.array([3, 5]))).all() and len(calls) == 2

    # with_neighbours (follow --refine): the answer is c's combined with the neighbours' that agree with it; each
    # neighbour's answer, placed in c's frame, is 1 cm further along x than c's, so with equal covariances the
    # combination is 2/3 cm past c's own, and its variance a third
    class Accepting(Stage):
        def refine(self, rows, init, batch_size=None, one_start=False):
            out = super().refine(rows, init, batch_size, one_start)
            out["num_valid"] = np.full(len(rows), fr.MIN_POINTS)
            return out

    pairs = refined_pairs(Accepting(), with_neighbours=True)
    z = pairs.one(3, 4)
    np.testing.assert_allclose(z, network + [0.01 + 0.02 / 3, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(pairs.variance(3, 4), np.full(3, 1e-4 / 3), rtol=1e-9)
    np.testing.assert_allclose(pairs.many(3, np.array([4]))[0], network + [0.01, 0.0, 0.0])  # c's own, for spread


def test_combine_weights_each_answer_by_its_information_in_c_s_frame():
    """refined.combine on hand numbers: c's answer and a neighbour's placed through T_{c, c'} (a quarter turn,
    so the neighbour's x variance becomes y's), the information-weighted mean, the heading taken about c's across
    +-pi, and the summed information's inverse; a neighbour's answer elsewhere (beyond same_pose) is left out."""
    from deepmel_jax import geometry
    from deepmel_jax.evaluation.follow import refined as fr

    xi = np.array([1.0, 2.0, np.pi - 0.001])
    cov = np.diag([1e-4, 1e-4, 1e-4])
    T_c_nb = np.array([[0.5, 0.0, np.pi / 2]])

    def neighbour(offset):  # the neighbour's T_{c', k} that places at xi + offset
        return geometry.se2_compose(geometry.se2_invert(T_c_nb[0]), xi + offset)[None]

    cov_nb = np.diag([4e-4, 1e-4, 1e-4])[None]  # x (along c') is 4x less sure: y in c's frame
    z, P = fr.combine(xi, cov, T_c_nb, neighbour([0.01, 0.0, 0.004]), cov_nb)
    np.testing.assert_allclose(P, np.diag([0.5e-4, 0.8e-4, 0.5e-4]), rtol=1e-9, atol=1e-15)
    # x: equal information, the mean half way; y: both agree; heading: half way, wrapped across pi
    np.testing.assert_allclose(z[:2], [1.005, 2.0], atol=1e-9)
    np.testing.assert_allclose(geometry.wrap_angle(z[2] - xi[2]), 0.002, atol=1e-9)
    assert -np.pi <= z[2] <= np.pi
    for far in ([0.03, 0.0, 0.0], [0.0, 0.0, np.radians(0.5)]):  # elsewhere: c's own answer back
        z1, P1 = fr.combine(xi, cov, T_c_nb, neighbour(far), cov_nb)
        np.testing.assert_allclose(z1, xi, atol=1e-12)
        np.testing.assert_allclose(P1, cov, rtol=1e-12)


def test_the_refinement_table_of_one_test_run_has_its_vo_pairs_and_no_figure(tiny_synth, tmp_path):
    """One test run gives VO pairs only: the table has them and no localization kind, draws no alignment figure
    (it draws localization pairs), and a basin, measured on localization pairs, is refused in one line."""
    from deepmel_jax.evaluation import refine as rv

    ref = refine_workdir(tmp_path / "ref")
    res = rv.evaluate_refinement(ref, tiny_synth, "tiny", runs=[3], max_pairs=2, out=tmp_path / "out")
    assert set(res["kinds"]) == {"vo"} and res["kinds"]["vo"]["rows"][-1]["n"] == 2
    assert "alignment_figure" not in res and not (tmp_path / "out" / "alignment.png").exists()
    assert json.loads((tmp_path / "out" / "refine.json").read_text())["kinds"].keys() == {"vo"}
    with pytest.raises(ConfigError, match=r"--basin-pairs 8: .* test runs \[3\] give none"):
        rv.evaluate_refinement(ref, tiny_synth, "tiny", runs=[3], max_pairs=2, basin_pairs=8)
