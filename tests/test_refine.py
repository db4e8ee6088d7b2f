"""The refinement stage: stereo depth against the renderer's truth, the camera model, the solver's fixed point,
convergence, NaN-free degenerate cases, and gradients to the feature network; all at tiny sizes."""

from __future__ import annotations

import dataclasses
import json

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from deepmel_jax.data import depth, synth
from deepmel_jax.data.synth import dataset, render, world
from deepmel_jax.nets.refine import geometry as G
from deepmel_jax.nets.refine import model as M
from deepmel_jax.nets.refine import solver as S

H, W, N = 24, 32, 64


@pytest.fixture(scope="module")
def cam():
    rig = render.make_rig(W, H)
    return G.Camera.from_intrinsics(depth.scaled_intrinsics(rig, W, H))


def ground_points(cam, n, seed=0):
    """n points of the ground plane seen in the lower half of the image."""
    rng = np.random.default_rng(seed)
    uv = np.stack([rng.uniform(2, W - 3, n), rng.uniform(H * 0.5, H - 3, n)], 1)
    T_v_s = np.linalg.inv(np.asarray(cam.T_s_v, np.float64))
    d = (
        np.stack([(uv[:, 0] - float(cam.cu)) / float(cam.f), (uv[:, 1] - float(cam.cv)) / float(cam.f), np.ones(n)], 1)
        @ T_v_s[:3, :3].T
    )
    c = T_v_s[:3, 3]
    return (c + (-c[2] / d[:, 2])[:, None] * d).astype(np.float32), uv.astype(np.float32)


def smooth_field(seed=0, c=4, sigma=4.0):
    f = cv2.GaussianBlur(np.random.default_rng(seed).standard_normal((H, W, c)).astype(np.float32), (0, 0), sigma)
    return f / np.linalg.norm(f, axis=-1, keepdims=True)


def exact_pair(cam, xi_true, seed=0):
    """A live map and taught features that agree exactly at the true pose: the minimum is xi_true."""
    pts, _ = ground_points(cam, N, seed)
    live = jnp.asarray(smooth_field(seed))
    uv, front, _ = G.project(cam, G.apply_pose(G.se2_invert(xi_true), jnp.asarray(pts)))
    val, _, inside = G.sample(live, uv)
    return jnp.asarray(pts), front & inside, S.Level(live, jnp.ones((H, W)), val, jnp.ones(N), 1.0)


def test_stereo_depth_matches_the_rendered_truth():
    """SGBM points at 128x96 on a rendered tiny-world keyframe: most cells have a point, within 10 % of the true
    depth at the median (catches a wrong baseline, focal length, disparity sign or left-right check)."""
    preset = synth.get_preset("tiny")
    w = world.build_world(preset, 0)
    _, kfs = dataset.plan(preset, 0)
    rig = render.make_rig(128, 96)
    ren = render.Renderer(w, rig)
    scene = render.make_run_scene(w, 0)
    T = kfs[0].T_w_v[3]
    left, right = ren.render_stereo(scene, T, [0, 0, 3])
    K = depth.scaled_intrinsics(rig, 128, 96)
    params = depth.DepthParams()
    pts = depth.keyframe_points(left, right, K, params)
    assert pts.xyz_v.shape == (params.num_points, 3) and pts.valid.sum() >= 0.5 * params.num_points
    truth = ren.depth(scene, T, "left")[pts.uv[pts.valid, 1].astype(int), pts.uv[pts.valid, 0].astype(int)]
    p_s = (K.T_s_v @ np.c_[pts.xyz_v[pts.valid], np.ones(pts.valid.sum())].T).T
    sky = ~np.isfinite(truth)  # a few cells match the distant hills; the renderer gives them no depth
    rel = np.abs(p_s[~sky, 2] - truth[~sky]) / truth[~sky]
    assert sky.mean() < 0.1
    assert np.median(rel) < 0.1, np.median(rel)
    assert np.abs(pts.xyz_v[~pts.valid]).max(initial=0) == 0


def test_projection_round_trip(cam):
    uv = jnp.array([[3.0, 20.0], [16.5, 12.25], [30.0, 2.0]])
    z = jnp.array([2.0, 5.0, 11.0])
    uv2, front, p_s = G.project(cam, G.backproject(cam, uv, z))
    np.testing.assert_allclose(uv2, uv, atol=1e-3)
    np.testing.assert_allclose(p_s[:, 2], z, rtol=1e-5)
    assert bool(front.all())
    q = jnp.array([0.3, -0.2, 0.1])
    p = jax.random.normal(jax.random.PRNGKey(0), (5, 3))
    np.testing.assert_allclose(G.apply_pose(G.se2_invert(q), G.apply_pose(q, p)), p, atol=1e-5)


def test_bilinear_sampling_matches_cv2_remap():
    img = np.random.default_rng(1).random((H, W, 3)).astype(np.float32)
    rng = np.random.default_rng(2)
    uv = np.stack([rng.uniform(0, W - 1, 50), rng.uniform(0, H - 1, 50)], 1).astype(np.float32)
    ref = cv2.remap(img, uv[:, 0][None], uv[:, 1][None], cv2.INTER_LINEAR)[0]
    val, _, inside = G.sample(jnp.asarray(img), jnp.asarray(uv))
    np.testing.assert_allclose(val, ref, atol=2e-3)  # cv2 quantises the weights to 1/32
    assert bool(inside.all())
    _, _, out = G.sample(jnp.asarray(img), jnp.array([[-1.0, 3.0], [3.0, H + 0.5]]))
    assert not bool(out.any())


def test_residual_jacobian_matches_finite_differences(cam):
    with jax.enable_x64(True):
        c64 = G.Camera(*(jnp.asarray(x, jnp.float64) for x in cam))
        xi = jnp.array([0.1, 0.05, 0.03], jnp.float64)
        pts, _ = ground_points(cam, N)
        live = jnp.asarray(smooth_field(), jnp.float64)
        lvl = S.Level(live, jnp.ones((H, W), jnp.float64), jnp.zeros((N, 4), jnp.float64), jnp.ones(N), 1.0)
        q = G.se2_invert(xi)
        pts = jnp.asarray(pts, jnp.float64)
        valid = jnp.ones(N, bool)
        lin = jax.jit(lambda q: S.linearize(c64, pts, valid, q, lvl, 0.1))
        r0, J, _, mask = lin(q)
        eps = 1e-6
        for k in range(3):
            d = jnp.zeros(3, jnp.float64).at[k].set(eps)
            rp = lin(G.se2_compose(d, q))[0]
            rm = lin(G.se2_compose(-d, q))[0]
            fd = (rp - rm) / (2 * eps)
            np.testing.assert_allclose(J[mask][..., k], fd[mask], atol=1e-5, rtol=1e-4)


def test_the_solver_s_normal_equations_are_those_of_the_explicit_jacobian(cam):
    """normal_equations (channel sums per point, no [N, C, 3] Jacobian) against J^T W J and J^T W r formed from
    linearize's J, in float64, with Cauchy weights and both confidences far from 1 and some points masked."""
    with jax.enable_x64(True):
        c64 = G.Camera(*(jnp.asarray(x, jnp.float64) for x in cam))
        pts = jnp.asarray(ground_points(cam, N)[0], jnp.float64)
        rng = np.random.default_rng(3)
        live = jnp.asarray(smooth_field(), jnp.float64)
        conf = jnp.asarray(rng.uniform(0.2, 1.0, (H, W)))
        lvl = S.Level(live, conf, jnp.asarray(rng.normal(0, 0.3, (N, 4))), jnp.asarray(rng.uniform(0.2, 1, N)), 1.0)
        valid = jnp.asarray(rng.uniform(size=N) > 0.2)
        q = G.se2_invert(jnp.array([0.1, 0.05, 0.03], jnp.float64))
        r, J, w, mask = S.linearize(c64, pts, valid, q, lvl, 0.1)
        H_, g, sq, w2, mask2 = S.normal_equations(c64, pts, valid, q, lvl, 0.1)
        assert 0 < int(mask.sum()) < N and float(w[mask].max()) > 1.5 * float(w[mask].min())  # weights differ
        np.testing.assert_array_equal(mask, mask2)
        np.testing.assert_allclose(w2, w, rtol=1e-12)
        np.testing.assert_allclose(sq, jnp.sum(r * r, -1), rtol=1e-12)
        np.testing.assert_allclose(H_, jnp.einsum("n,nci,ncj->ij", w, J, J), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(g, jnp.einsum("n,nci,nc->i", w, J, r), rtol=1e-10, atol=1e-12)


def test_one_step_solves_a_linear_problem_exactly(cam):
    """Undamped, unit weights: the step is the least-squares solution of the linearised residuals r + J delta
    (numpy's lstsq on the same r and J), and on a live map linear in u, v it removes all but the projection's
    curvature (a tiny offset is solved to 1e-3 of its error in one step)."""
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    live = jnp.asarray(np.stack([0.05 * uu, 0.05 * vv, 0.02 * (uu + vv)], -1))
    pts = jnp.asarray(ground_points(cam, N)[0])
    valid = jnp.ones(N, bool)
    uv, _, _ = G.project(cam, pts)
    lvl = S.Level(live, jnp.ones((H, W)), G.sample(live, uv)[0], jnp.ones(N), 1.0)
    xi0 = jnp.array([0.01, -0.01, 0.005])
    q0 = G.se2_invert(xi0)
    r, J, w, mask = _linearize(cam, pts, valid, q0, lvl)
    q1 = _step(cam, pts, valid, q0, lvl)
    delta = np.linalg.lstsq(np.asarray(J[mask]).reshape(-1, 3), -np.asarray(r[mask]).reshape(-1), rcond=None)[0]
    np.testing.assert_allclose(G.se2_compose(jnp.asarray(delta, jnp.float32), q0), q1, atol=1e-5)
    err0, _ = _reproj(cam, pts, valid, xi0, jnp.zeros(3))
    err1, m = _reproj(cam, pts, valid, G.se2_invert(q1), jnp.zeros(3))
    assert float(err0.max()) > 0.1 and float(jnp.where(m, err1, 0).max()) < 1e-2 * float(err0.max())


_reproj = jax.jit(M.reprojection_errors)


@jax.jit
def _linearize(cam, pts, valid, q, lvl):
    return S.linearize(cam, pts, valid, q, lvl, 1e9)


@jax.jit
def _step(cam, pts, valid, q, lvl):
    return S.lm_step(cam, pts, valid, q, lvl, jnp.zeros(3), 1e9)[0]


def test_true_pose_is_a_fixed_point(cam):
    xi_true = jnp.array([0.2, -0.1, 0.04])
    pts, valid, lvl = exact_pair(cam, xi_true)
    res = jax.jit(lambda: S.refine_pair(cam, pts, valid, xi_true, [lvl], jnp.full((1, 3), -2.0), [5]))()
    np.testing.assert_allclose(res.xi, xi_true, atol=1e-5)
    assert not bool(res.failed) and float(res.cost) < 1e-6


@pytest.mark.parametrize("offset", [(0.2, 0.2, 3.0), (-0.2, 0.2, -3.0), (0.2, -0.2, -3.0), (-0.2, -0.2, 3.0)])
def test_converges_from_3_deg_and_20_cm(cam, offset):
    """A pair related by a known planar motion converges to < 0.05 px from +-3 deg / +-0.2 m (coarse level: the
    map blurred more; fine: the map itself)."""
    xi_true = jnp.array([0.1, 0.05, np.deg2rad(1.0)])
    pts, valid, fine = exact_pair(cam, xi_true)
    coarse_map = jnp.asarray(cv2.GaussianBlur(np.asarray(fine.live), (0, 0), 2.0))
    uv, _, _ = G.project(cam, G.apply_pose(G.se2_invert(xi_true), pts))
    coarse = S.Level(coarse_map, fine.live_conf, G.sample(coarse_map, uv)[0], fine.taught_conf, 1.0)
    xi0 = xi_true + jnp.array([offset[0], offset[1], np.deg2rad(offset[2])])
    res = _refine2(cam, pts, valid, xi0, coarse, fine)
    err, m = _reproj(cam, pts, valid, res.xi, xi_true)
    assert float(jnp.where(m, err, 0).max()) < 0.05, (res.xi, xi_true)


@jax.jit
def _refine2(cam, pts, valid, xi0, coarse, fine):
    return S.refine_pair(cam, pts, valid, xi0, [coarse, fine], jnp.full((2, 3), -2.0), [15, 10])


def _degenerate_cases(cam):
    xi = jnp.array([0.1, 0.0, 0.02])
    pts, valid, lvl = exact_pair(cam, xi)
    behind = pts.at[:, 0].set(-3.0)  # every point behind the camera (the camera looks along vehicle +x)
    return {
        "all masked": (pts, jnp.zeros(N, bool), lvl),
        "behind the camera": (behind, valid, lvl),
        "flat map": (pts, valid, lvl._replace(live=jnp.zeros_like(lvl.live))),
        "zero confidence": (pts, valid, lvl._replace(taught_conf=jnp.zeros(N))),
    }, xi


def test_degenerate_pairs_fail_without_nan(cam):
    cases, xi = _degenerate_cases(cam)
    xi0 = xi + 0.05

    def f(live, xi0, pts, valid, lvl):
        r = S.refine_pair(cam, pts, valid, xi0, [lvl._replace(live=live)], jnp.full((1, 3), -2.0), [3])
        return jnp.sum(r.xi) + r.cost, r

    f = jax.jit(jax.value_and_grad(f, argnums=(0, 1), has_aux=True))
    for what, (pts, valid, lvl) in cases.items():
        (val, r), grads = f(lvl.live, xi0, pts, valid, lvl)
        assert bool(r.failed), what
        np.testing.assert_allclose(r.xi, xi0, err_msg=what)
        for x in (val, *grads, r.covariance, r.cost):
            assert bool(jnp.all(jnp.isfinite(x))), what


def _tiny_batch(cam, dtype):
    rng = np.random.default_rng(3)
    B = 2
    pts, uv = ground_points(cam, N)
    img = (255 * np.clip(0.5 + smooth_field(4, 3, 1.5) * 0.5, 0, 1)).astype(np.uint8)
    labels = np.array([[0.05, 0.02, 0.01], [-0.03, 0.04, -0.02]])
    batch = {
        "live": np.stack([img] * B),
        "taught": np.stack([img] * B),
        "points": np.stack([pts] * B).astype(dtype),
        "valid": np.ones((B, N), bool),
        "uv": np.stack([uv] * B).astype(dtype),
        "labels": labels.astype(dtype),
        "init": (labels + rng.normal(0, 0.02, (B, 3))).astype(dtype),
        "mask": np.ones(B, bool),
    }
    return jax.tree.map(jnp.asarray, batch)


TINY = M.RefineSettings(widths=(4, 4, 4), out_features=(4, 4), iterations=(1, 1))


def test_feature_net_gradient_matches_finite_differences_and_one_batch_overfits(cam):
    """In float64, one compiled value-and-gradient of the coarse level's reprojection error (no stop_gradient on
    its path): every leaf of the network's gradient finite, the whole non-zero and equal to a central difference
    along it; then Adam on that one batch brings the error below a third of its start."""
    with jax.enable_x64(True):
        c64 = G.Camera(*(jnp.asarray(x, jnp.float64) for x in cam))
        ref = M.Refiner(c64, TINY, (H, W))
        params = jax.tree.map(lambda x: x.astype(jnp.float64), ref.init(jax.random.PRNGKey(0)))
        batch = _tiny_batch(cam, np.float64)

        def coarse_error(p):
            res = ref.apply(p, batch)
            err, m = M.reprojection_errors(c64, batch["points"], batch["valid"], res.xi_levels[:, 0], batch["labels"])
            return jnp.sum(err * m) / jnp.sum(m)

        vg = jax.jit(jax.value_and_grad(coarse_error))
        first, g = vg(params)
        leaves = jax.tree.leaves(g["net"])
        assert all(bool(jnp.all(jnp.isfinite(x))) for x in leaves)
        norm = jnp.sqrt(sum(jnp.sum(x * x) for x in jax.tree.leaves(g)))
        assert float(norm) > 0
        d = jax.tree.map(lambda x: x / norm, g)
        eps = 1e-6
        fd = (
            vg(jax.tree.map(lambda p, v: p + eps * v, params, d))[0]
            - vg(jax.tree.map(lambda p, v: p - eps * v, params, d))[0]
        ) / (2 * eps)
        np.testing.assert_allclose(fd, norm, rtol=1e-3)
        opt = optax.adam(3e-3)
        state = opt.init(params)

        @jax.jit
        def adam(params, state, g):
            upd, state = opt.update(g, state)
            return optax.apply_updates(params, upd), state

        for _ in range(40):
            loss, g = vg(params)
            params, state = adam(params, state, g)
        assert float(loss) < 0.3 * float(first), (float(first), float(loss))


def test_select_keeps_the_lowest_cost_start_that_did_not_fail_and_kept_its_points():
    """Per pair of a multi-start Result: the lowest cost among starts that did not fail and kept min_points, every
    field taken from that one start; where none kept min_points, the lowest cost of those not failed; where every
    start failed, the first start, still failed."""
    cost = jnp.array([[0.3, 0.1, 0.2], [0.3, 0.05, 0.2], [0.3, 0.1, 0.2], [0.3, 0.01, 0.2], [0.3, 0.1, 0.2]])
    failed = jnp.array([[0, 0, 0], [0, 0, 0], [1, 1, 1], [0, 1, 0], [0, 0, 0]], bool)
    num_valid = jnp.array([[50, 50, 50], [50, 10, 50], [50, 50, 50], [50, 50, 50], [10, 20, 5]])
    B, K = cost.shape
    xi = jnp.arange(B * K * 3, dtype=jnp.float32).reshape(B, K, 3)
    res = S.Result(xi, xi[:, :, None], jnp.broadcast_to(xi[..., None], (B, K, 3, 3)), cost, num_valid, failed)
    picked, k = M.select(res, min_points=32)
    np.testing.assert_array_equal(k, [1, 2, 0, 2, 1])
    rows = np.arange(B)
    np.testing.assert_array_equal(picked.xi, xi[rows, k])
    np.testing.assert_array_equal(picked.xi_levels, xi[rows, k][:, None])
    np.testing.assert_array_equal(picked.covariance, res.covariance[rows, k])
    np.testing.assert_array_equal(picked.cost, cost[rows, k])
    np.testing.assert_array_equal(picked.num_valid, num_valid[rows, k])
    np.testing.assert_array_equal(picked.failed, [False, False, True, False, False])


def test_a_start_outside_the_basin_is_recovered_by_the_turned_starts(tiny_synth):
    """On a rendered pair of the tiny world (unlearned features), a first-stage pose 12 deg off stays off from its
    one start; with starts turned by 0, -12 and +12 deg the lowest-cost answer is the one started at the truth's
    heading, kept as the lowest-cost start after the coarse level (refine.carry_starts = 1): the same answer as one
    start at the truth's heading."""
    from deepmel_jax.config import load_config
    from deepmel_jax.data import sampling
    from deepmel_jax.data.posegraph import PoseGraph
    from deepmel_jax.evaluation.baseline import load_calibration
    from deepmel_jax.nets.refine.inputs import RefineData
    from deepmel_jax.nets.refine.runtime import make_refine_fn

    cfg = load_config("tiny", ["refine.features=gradient", "refine.iterations=[12,10]"])
    graph = PoseGraph.from_dataset(tiny_synth, check_images=False)
    data = RefineData(graph, load_calibration(tiny_synth), cfg)
    table = sampling.task_tables(graph, cfg)[0][:4]
    labels = sampling.labels(table)
    init = labels + np.float32([0.0, 0.0, np.deg2rad(12.0)])
    # every start runs the coarse level; the one of lowest cost there goes on (every start through both levels is
    # the table test's, below)
    turned = M.RefineSettings(
        features="gradient", iterations=(12, 10), start_heading_deg=(0.0, -12.0, 12.0), carry_starts=1
    )
    one = dataclasses.replace(turned, start_heading_deg=(0.0,))
    params = {"log10_damping": jnp.full((2, 3), -1.0)}
    hw = (cfg.data.image_height, cfg.data.image_width)
    out = {}
    for name, settings, x0 in (("one", one, init), ("turned", turned, init), ("at truth", one, labels)):
        fn = make_refine_fn(M.Refiner(data.cam, settings, hw))
        out[name] = jax.device_get(fn(params, data.batch(table, np.arange(4), x0)))
    assert (np.rad2deg(np.abs(out["one"]["xi"] - labels)[:, 2]) > 3.0).all(), out["one"]["xi"] - labels
    np.testing.assert_array_equal(out["turned"]["start"], 1)
    np.testing.assert_array_equal(out["one"]["agree"], 1)
    # the carried start, alone through the fine level, answers exactly as that start refined by itself
    for k in ("xi", "cost", "covariance"):
        np.testing.assert_allclose(out["turned"][k], out["at truth"][k], rtol=1e-4, atol=1e-6, err_msg=k)


def test_a_table_refined_with_one_feature_pass_per_keyframe_equals_it_refined_pair_by_pair(tiny_synth):
    """RefineFn.table (one feature pass per keyframe for both roles, rows regrouped by live keyframe, batches
    padded), with its live maps kept or (no budget) encoded again, and RefineFn.tables over two parts, against
    RefineFn on each pair's own batch: the same answer for every row, in the table's order, with the learned
    features (random weights) and three starts."""
    from deepmel_jax.config import load_config
    from deepmel_jax.data import sampling
    from deepmel_jax.data.posegraph import PoseGraph
    from deepmel_jax.evaluation.baseline import load_calibration
    from deepmel_jax.nets.refine.inputs import RefineData
    from deepmel_jax.nets.refine.runtime import make_refine_fn

    cfg = load_config("tiny")
    graph = PoseGraph.from_dataset(tiny_synth, check_images=False)
    data = RefineData(graph, load_calibration(tiny_synth), cfg)
    train, val = sampling.task_tables(graph, cfg)
    table = np.concatenate([val[:4], train[:3], val[:1]])  # a repeated row; live keyframes shared and not
    init = (sampling.labels(table) + np.random.default_rng(0).normal(0, [0.03, 0.05, 0.03], (len(table), 3))).astype(
        np.float32
    )
    settings = dataclasses.replace(TINY, iterations=(3, 2), start_heading_deg=(0.0, -5.0, 5.0))
    ref = M.Refiner(data.cam, settings, (cfg.data.image_height, cfg.data.image_width))
    params = ref.init(jax.random.PRNGKey(1))
    fn = make_refine_fn(ref)
    src, tgt = sampling.vertices(table)
    keyframes = len(set(map(tuple, src.tolist())) | set(map(tuple, tgt.tolist())))
    whole = fn.table(params, data, table, init, batch_size=3)
    assert fn.encoded == keyframes  # one feature pass per keyframe, live and taught roles both
    fn.encoded = 0
    # no room for any live map: each live keyframe encoded a second time, when its rows are solved; same answers
    starved = fn.table(params, data, table, init, batch_size=3, map_budget_mb=0)
    assert fn.encoded == keyframes + len(set(map(tuple, src.tolist())))
    # two parts sharing keyframes (a table split in two): one pass per keyframe for both, each part's rows back
    fn.encoded = 0
    parts = fn.tables(params, data, [(table[:5], init[:5]), (table[5:], init[5:])], batch_size=3)
    assert fn.encoded == keyframes and [len(p["xi"]) for p in parts] == [5, len(table) - 5]
    alone = fn.table(params, data, table, init, batch_size=3, threads=1)  # one call in flight at a time
    data.points._items.clear()
    fn.prepare(params, data, table, batch_size=3)  # points and programs started ahead, then used by table
    ahead = fn.table(params, data, table, init, batch_size=3)
    for k in whole:
        np.testing.assert_array_equal(alone[k], whole[k], err_msg=k)
        np.testing.assert_array_equal(ahead[k], whole[k], err_msg=k)
    for i in range(len(table)):
        one = jax.device_get(fn(params, data.batch(table, np.array([i]), init[i : i + 1])))
        part, j = (parts[0], i) if i < 5 else (parts[1], i - 5)
        for k in ("xi", "covariance", "cost", "num_valid", "failed", "start", "agree"):
            for name, got in (("table", whole[k][i]), ("starved", starved[k][i]), ("tables", part[k][j])):
                np.testing.assert_allclose(got, one[k][0], rtol=1e-4, atol=1e-6, err_msg=f"{name} row {i}: {k}")
    assert len(set(map(tuple, src.tolist()))) < len(table)  # live keyframes are shared


def test_the_feature_pass_in_chunks_equals_one_pass(tiny_synth):
    """RefineFn encodes a batch ENCODE_CHUNK images at a time (lax.map): the same maps and point features as one
    call over the whole batch."""
    from deepmel_jax.nets.refine import runtime

    rng = np.random.default_rng(4)
    ref = M.Refiner(G.Camera(97.0, 63.5, 47.5, jnp.eye(4)), TINY, (96, 128))
    params = ref.init(jax.random.PRNGKey(3))
    images = rng.integers(0, 255, (8, 96, 128, 3), dtype=np.uint8)
    uv = rng.uniform(0, 95, (8, 16, 2)).astype(np.float32)
    chunked = jax.jit(lambda p, i, u: runtime._in_chunks(ref.keyframe_levels, p, i, u))(params, images, uv)
    whole = jax.jit(ref.keyframe_levels)(params, images, uv)
    for a, b in zip(jax.tree_util.tree_leaves(chunked), jax.tree_util.tree_leaves(whole)):
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_the_u_net_s_upsampling_is_bilinear_resize_at_a_factor_of_2():
    """features._upsample2 (a fixed stencil) against jax.image.resize's "bilinear", edges included."""
    from deepmel_jax.nets.refine import features

    x = jnp.asarray(np.random.default_rng(5).standard_normal((2, 6, 8, 3)), jnp.float32)
    like = jnp.zeros((2, 12, 16, 5))
    want = jax.image.resize(x, (2, 12, 16, 3), "bilinear")
    np.testing.assert_allclose(features._upsample2(x, like), want, rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="does not double"):
        features._upsample2(x, jnp.zeros((2, 12, 15, 5)))


def test_a_workdir_with_a_refine_key_this_version_does_not_know_is_a_clear_error(tmp_path):
    """A refinement workdir written by another version ([refine] with a key this one lacks, or an earlier one's
    params.npz and no checkpoint) is refused naming the file and the key, not with a TypeError from the dataclass."""
    from deepmel_jax.config import RefineConfig, load_config
    from deepmel_jax.data import workdirs
    from deepmel_jax.errors import ConfigError
    from deepmel_jax.nets.checkpoints import Checkpoints
    from deepmel_jax.training import refine as refine_training

    np.savez(tmp_path / "params.npz", x=np.zeros(1))
    with pytest.raises(ConfigError, match=r"trained by an earlier version \(params\.npz, no checkpoints/\); retrain"):
        workdirs.read_refinement(tmp_path, RefineConfig(), 12)
    with pytest.raises(ConfigError, match=r"earlier version \(params\.npz, no checkpoints/\), which this one neither"):
        refine_training.train_and_evaluate(load_config("tiny"), tmp_path, data_root=tmp_path, progress=False)
    with Checkpoints(tmp_path) as ck:
        ck.save(ck.latest, 0, {"params": {"x": np.zeros(1, np.float32)}}, {})
    saved = {"refine": {**dataclasses.asdict(RefineConfig()), "race_after": 4}, "train": {"batch_size": 3}}
    (tmp_path / "config.json").write_text(json.dumps(saved))
    with pytest.raises(ConfigError, match=r"config\.json: \[refine\] race_after unknown"):
        workdirs.read_refinement(tmp_path, RefineConfig(), 12)
    del saved["refine"]["race_after"]
    (tmp_path / "config.json").write_text(json.dumps(saved))
    rc, batch_size, _ = workdirs.read_refinement(tmp_path, RefineConfig(carry_starts=1), 12)
    assert rc.carry_starts == 1 and batch_size == 3  # a run key comes from the caller, the batch from the workdir
