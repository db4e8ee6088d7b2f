"""Path following: the fusion's weights and circular mean, perfect networks giving zero error, the teach choice, and
the loss-of-localization detection and recovery against broken networks."""

from __future__ import annotations

import numpy as np
import pytest

from deepmel_jax import geometry
from deepmel_jax.config import EvalConfig
from deepmel_jax.data.posegraph import PoseGraph
from deepmel_jax.errors import ConfigError
from deepmel_jax.evaluation import follow as fo
from deepmel_jax.evaluation import integrity

from conftest import make_loop_world, write_world


def test_fuse_weights_and_circular_mean():
    p = np.array([1.0, -2.0, 0.2])
    q = np.array([2.0, 4.0, 0.4])
    np.testing.assert_allclose(fo.fuse(p, q, 0.7)[:2], 0.3 * p[:2] + 0.7 * q[:2])
    np.testing.assert_allclose(fo.fuse(p, q, 0.0), p)
    np.testing.assert_allclose(fo.fuse(p, q, 1.0), q)
    # equal weights of two small angles: their mean
    assert fo.fuse(p, q, 0.5)[2] == pytest.approx(0.3)
    # across the seam: 179 deg and -179 deg average to 180 deg, not 0
    a = np.array([0.0, 0.0, np.radians(179.0)])
    b = np.array([0.0, 0.0, np.radians(-179.0)])
    assert abs(geometry.wrap_angle(fo.fuse(a, b, 0.5)[2] - np.pi)) < 1e-9
    # weighted across the seam: 0.3 * 170 deg + 0.7 * (-170 deg) on the circle = -176 deg
    a[2], b[2] = np.radians(170.0), np.radians(-170.0)
    want = np.arctan2(0.3 * np.sin(a[2]) + 0.7 * np.sin(b[2]), 0.3 * np.cos(a[2]) + 0.7 * np.cos(b[2]))
    assert fo.fuse(a, b, 0.7)[2] == pytest.approx(want)
    assert np.degrees(want) == pytest.approx(-176.0, abs=0.1)
    # batched: row by row what the single poses give
    np.testing.assert_array_equal(
        fo.fuse(np.stack([p, a]), np.stack([q, b]), 0.7), [fo.fuse(p, q, 0.7), fo.fuse(a, b, 0.7)]
    )


def _perfect(graph, teach_run, repeat_run):
    live = graph.poses(repeat_run)
    teach = graph.poses(teach_run)
    a = np.stack([np.full(len(live) - 1, repeat_run), live[:-1]], 1)
    b = np.stack([np.full(len(live) - 1, repeat_run), live[1:]], 1)
    vo = geometry.se3_to_xytheta(graph.relative_transforms(a, b))  # T_{k, k-1}

    def localize(k, c):
        return geometry.se3_to_xytheta(graph.relative_transform((repeat_run, live[k]), (teach_run, teach[c])))

    return vo, localize


@pytest.mark.parametrize("teach_run,repeat_run", [(0, 1), (1, 2), (2, 1)])
def test_perfect_networks_give_zero_error_track_throughout_and_choose_the_nearest_teach_keyframe(
    loop_dataset, teach_run, repeat_run
):
    root, W, loc, n_teach = loop_dataset
    graph = PoseGraph.from_dataset(root, check_images=False)
    vo, localize = _perfect(graph, teach_run, repeat_run)
    # this loop's keyframes are 1.6-1.8 m apart: the live one may be more than the default 1 m from every teach one
    gates = EvalConfig(follow_max_teach_distance_m=2.0)
    path = fo.follow_path(graph, teach_run, repeat_run, vo, localize, fo.Fixed(0.7), window=3, gates=gates)
    n = len(graph.poses(repeat_run)) - 1
    assert path["target"].shape == (n, 3)
    for key in ("propagated", "localized", "fused"):
        d = path[key] - path["target"]
        d[:, 2] = geometry.wrap_angle(d[:, 2])
        assert np.abs(d).max() < 1e-9, key
    s = fo.summarize(path, teach_run, repeat_run, {teach_run: "t", repeat_run: "r"}, 3, fo.Fixed(0.7))
    assert s["rmse_fused"]["y_m"] < 1e-9 and s["rmse_loc"]["theta_deg"] < 1e-7
    # perfect networks track everywhere, and recovery (which acts only on bad keyframes) changes nothing
    assert s["status_counts"] == {"tracking": n, "uncertain": 0, "lost": 0} and s["relocalizations"] == 0
    # they claim no error (no variance) and show none (no gap to the fusion, no disagreement with neighbours)
    assert np.abs(path["protection"]).max() < 1e-6
    assert s["integrity"]["availability"] == 1.0 and s["integrity"]["hmi"] == 0
    rec = fo.follow_path(
        graph,
        teach_run,
        repeat_run,
        vo,
        localize,
        fo.Fixed(0.7),
        window=3,
        gates=EvalConfig(follow_max_teach_distance_m=2.0, follow_recovery=True),
    )
    for key in ("fused", "chosen_teach_index", "status"):
        np.testing.assert_array_equal(rec[key], path[key])
    # the chosen teach keyframe is the one nearest the live keyframe among the window around the last choice
    teach = graph.poses(teach_run)
    live = graph.poses(repeat_run)
    for k in range(n):
        c = path["chosen_teach_index"][k]
        prev = path["chosen_teach_index"][k - 1] if k else fo.ground_truth_teach(graph, repeat_run, teach_run)[0]
        dists = {}
        for cc in range(len(teach)):
            if graph.closed_loop:  # on a loop route the window wraps around
                off = min(abs(cc - prev), len(teach) - abs(cc - prev))
            else:
                off = abs(cc - prev)
            if off <= 3:
                T = graph.relative_transform((repeat_run, live[k + 1]), (teach_run, teach[cc]))
                dists[cc] = np.hypot(T[0, 3], T[1, 3])
        assert c == min(dists, key=dists.get)


def test_fusion_beats_noisy_localization_with_good_vo(loop_dataset):
    root, W, loc, n_teach = loop_dataset
    graph = PoseGraph.from_dataset(root, check_images=False)
    vo, perfect_loc = _perfect(graph, 0, 1)
    rng = np.random.default_rng(0)
    noise = rng.normal(0.0, [0.05, 0.05, 0.02], size=(64, 3))

    def noisy(k, c):
        return perfect_loc(k, c) + noise[k]

    path = fo.follow_path(graph, 0, 1, vo, noisy, fo.Fixed(0.7), window=2)
    s = fo.summarize(path, 0, 1, {0: "t", 1: "r"}, 2, fo.Fixed(0.7))
    assert s["rmse_fused"]["y_m"] < s["rmse_loc"]["y_m"]
    assert s["rmse_fused"]["theta_deg"] < s["rmse_loc"]["theta_deg"]
    # the teach keyframe each live one really localized to, from the pose graph, against the one follow chose
    gt = graph.localized_to(1, graph.poses(1)[1:])
    np.testing.assert_array_equal(path["gt_teach_index"], gt)
    assert s["teach_choice_differs"] == int((path["chosen_teach_index"] != gt).sum())
    assert s["teach_choice_differs_fraction"] == pytest.approx(float(np.mean(path["chosen_teach_index"] != gt)))


# ----------------------------------------------------------------------------------------------- detection, recovery

N_TEACH, N_LIVE = 64, 60  # teach keyframes 0.39 m apart on a 4 m loop, live ones 0.42 m apart


@pytest.fixture(scope="module")
def dense_loop(tmp_path_factory):
    """(graph, noisy VO steps T_{k,k-1}, the true localization (k, c) -> T_{c,k}, garbage [N_LIVE, N_TEACH, 3]) on a
    loop whose teach keyframes are closer together than a broken network's errors."""
    root = tmp_path_factory.mktemp("dense") / "loop"
    W, loc = make_loop_world(n_teach=N_TEACH, n_repeats=1, n_repeat_keyframes=N_LIVE)
    write_world(root, W, loc, N_TEACH, images=False)
    graph = PoseGraph.from_dataset(root, check_images=False)
    vo, truth = _perfect(graph, 0, 1)
    rng = np.random.default_rng(0)
    vo = vo + rng.normal(0.0, [0.01, 0.01, 0.005], vo.shape)
    # what a network says about images it cannot place (shuffled or unseen): answers spread like the labels
    garbage = rng.uniform([-1.0, -1.0, -0.5], [1.0, 1.0, 0.5], (N_LIVE, N_TEACH, 3))
    return graph, vo, truth, garbage


def _teach_offset(path) -> np.ndarray:
    off = np.abs(path["chosen_teach_index"] - path["gt_teach_index"])
    return np.minimum(off, N_TEACH - off)  # a loop


@pytest.mark.parametrize("recovery", [False, True])
def test_status_turns_lost_when_nothing_can_be_localized(dense_loop, recovery):
    graph, vo, _, garbage = dense_loop
    gates = EvalConfig(follow_recovery=recovery)
    path = fo.follow_path(graph, 0, 1, vo, lambda k, c: garbage[k, c], fo.Fixed(0.7), 5, gates)
    st = path["status"]
    # lost from the third bad keyframe on (follow_lost_after = 3), uncertain before; a rare garbage answer that
    # happens to agree with VO resets the count, nothing more
    assert st[0] != fo.TRACKING and st[2] == fo.LOST
    assert np.mean(st == fo.LOST) > 0.85 and np.mean(st == fo.TRACKING) < 0.05
    s = fo.summarize(path, 0, 1, {0: "t", 1: "r"}, 5, fo.Fixed(0.7))
    assert s["status_counts"]["lost"] == int(np.sum(st == fo.LOST)) and s["first_lost_keyframe"] == 3
    assert sum(s["status_counts"].values()) == s["n"]
    # random answers never agree with themselves across keyframes: the search relocalizes nowhere
    assert s["relocalizations"] == 0
    assert fo.summarize(path, 0, 1, {0: "t", 1: "r"}, 5, fo.Fixed(0.7), N_TEACH, True)["integrity"]["hmi"] == 0
    if recovery:  # and a localization that fails the gates is not fused: VO alone keeps to the path
        assert _teach_offset(path).max() <= 2  # VO's own drift over 60 keyframes
    else:  # the paper fuses every answer and is pulled off the path
        np.testing.assert_allclose(path["fused"], fo.fuse(path["propagated"], path["localized"], 0.7), atol=1e-12)
        assert _teach_offset(path).max() >= 5


def test_recovery_relocalizes_after_a_blackout(dense_loop):
    """Blank images for 20 keyframes: VO says the vehicle stands still, the localizer answers zero. That agrees with
    itself over time (no gate can tell it from a stop), so the estimate is left 20 teach keyframes behind; but a
    constant answer disagrees with itself across neighbouring teach keyframes by their spacing, so the protection
    level flags the blackout at once and nothing in it is `tracking`. Afterwards the localizer is right again, but
    only near its teach keyframe: the paper never finds the path again; recovery searches the whole teach run and
    comes back to the right keyframe."""
    graph, vo, truth, garbage = dense_loop
    blind = np.zeros_like(vo)
    blind[4:24] = 0.0
    vo_blind = np.where(np.arange(len(vo))[:, None] < 4, vo, np.where(np.arange(len(vo))[:, None] < 24, blind, vo))

    def localize(k, c):
        if 5 <= k < 25:
            return np.zeros(3)
        t = truth(k, c)
        return t if np.hypot(t[0], t[1]) <= 0.6 else garbage[k, c]

    paper = fo.follow_path(graph, 0, 1, vo_blind, localize, fo.Fixed(0.7), 5)
    rec = fo.follow_path(graph, 0, 1, vo_blind, localize, fo.Fixed(0.7), 5, EvalConfig(follow_recovery=True))
    for path in (paper, rec):
        assert _teach_offset(path)[22] >= 15  # both left behind by the blackout
        assert np.all(path["status"][:4] == fo.TRACKING)
        # the blackout's first keyframe is flagged: uncertain twice, then lost (follow_lost_after = 3) until it ends
        np.testing.assert_array_equal(path["status"][4:7], [fo.UNCERTAIN, fo.UNCERTAIN, fo.LOST])
        assert np.all(path["status"][6:27] == fo.LOST)
        s = fo.summarize(path, 0, 1, {0: "t", 1: "r"}, 5, fo.Fixed(0.7), N_TEACH, True)
        assert s["integrity"]["hmi"] == 0  # far off for most of the run, and never `tracking` while off
    assert _teach_offset(paper)[30:].min() >= 5 and np.mean(paper["status"][30:] == fo.LOST) > 0.8
    assert paper["relocalized"].sum() == 0
    # the first lost keyframe after the blackout searches; the second confirms a teach keyframe that agrees with
    # itself and VO, and whose protection level is within the alert limits
    assert rec["relocalized"].sum() == 1
    back = int(np.argmax(rec["relocalized"]))
    assert back == 27 and rec["relocalize_support"][back] >= 1
    assert np.all(rec["protection"][back] <= [0.3, 3.0, 1.0])
    np.testing.assert_array_equal(_teach_offset(rec)[back:], 0)
    assert np.all(rec["status"][back + 1 :] == fo.TRACKING)
    s = fo.summarize(rec, 0, 1, {0: "t", 1: "r"}, 5, fo.Fixed(0.7), N_TEACH, True)
    assert s["relocalizations"] == 1 and s["status_counts"]["lost"] == 22 and s["longest_lost_run"] == 22
    assert np.abs(rec["fused"][back:, :2] - rec["target"][back:, :2]).max() < 0.05  # metres, VO noise 0.01 m/step


def test_relocalize_picks_the_steady_supported_keyframe_nearest_the_prior_or_none():
    """The search's choice, on hand-made answers along a straight teach run (keyframes 1 m apart)."""
    T_0 = np.stack([np.arange(10.0), np.zeros(10), np.zeros(10)], 1)
    cands = np.arange(10)
    truth = np.array([4.3, 0.1, 0.02])  # the live keyframe in the teach frame
    loc = geometry.se2_compose(geometry.se2_invert(T_0), truth)  # T_{s,k} a perfect network gives
    wild = np.tile([0.2, 0.0, 0.0], (10, 1))  # a constant answer: consistent over time only if the vehicle stood
    args = dict(tol_m=0.3, tol_deg=5.0, max_dist_m=1.0, neighbours=2, min_support=1, num_teach=10, loop=False)
    prior = np.zeros(3)
    # right only near the truth (4 and 5 within 1 m), steady over the two keyframes: 4 and 5 support each other;
    # 5 places the vehicle 0.1 m further on, so a prior behind picks 4 and a prior ahead picks 5
    ans = np.where(np.hypot(loc[:, 0], loc[:, 1])[:, None] <= 1.0, loc, wild)
    ans[5, 0] += 0.1
    assert fo.relocalize(T_0, cands, ans, ans, prior, **args) == (4, 1)
    assert fo.relocalize(T_0, cands, ans, ans, np.array([9.0, 0, 0]), **args) == (5, 1)
    # without last keyframe's answers (first lost keyframe) or when they moved, nothing counts yet
    assert fo.relocalize(T_0, cands, ans, np.full((10, 3), np.nan), prior, **args) is None
    assert fo.relocalize(T_0, cands, ans, ans + [0.5, 0, 0], prior, **args) is None
    # the constant answer alone, steady as it is, places the vehicle 1 m apart from each keyframe: no support
    assert fo.relocalize(T_0, cands, wild, wild, prior, **args) is None
    # a lone right answer is not enough with min_support 1, and is with 0
    lone, lone_before = wild.copy(), wild + [0.5, 0.0, 0.0]  # the others not steady
    lone[4] = lone_before[4] = loc[4]
    assert fo.relocalize(T_0, cands, lone, lone_before, prior, **args) is None
    assert fo.relocalize(T_0, cands, lone, lone_before, prior, **{**args, "min_support": 0}) == (4, 0)


def test_summary_lines_survive_a_path_without_any_localization():
    """follow.json holds null RMSEs when no keyframe was localized; the printed lines say "-" instead of failing."""
    from deepmel_jax import demo

    none = {"x_m": None, "y_m": None, "theta_deg": None}
    summary = {
        "repeat_name": "Night",
        "teach_name": "Morning",
        "n": 12,
        "rmse_fused": {"x_m": 1.0, "y_m": 0.25, "theta_deg": 3.5},
        "rmse_loc": none,
    }
    line = demo.headline({}, summary)[-1]
    assert line == (
        "path following, Night on Morning (12 keyframes): fused y 0.250 m / θ 3.50° vs localization alone y - m / θ -°"
    )
    assert fo.fmt(None, ".4f") == "-" and fo.fmt(0.5, ".2f") == "0.50"
    refined = {
        **summary,
        "rmse_fused": {"x_m": 0.004, "y_m": 0.005, "theta_deg": 0.131},
        "integrity": {"availability": 102 / 134, "n": 134, **integrity.hmi_record(0, 134)},
        "status_counts": {"tracking": 102, "uncertain": 8, "lost": 24},
    }
    assert demo.refined_follow_line(refined) == (
        "path following with refinement, Night on Morning: fused y 0.005 m / θ 0.13°, tracking 76.1%, "
        "0 HMI in 134 keyframes (95 % bound 2.2e-02 per keyframe), 24 lost"
    )


def test_steady_state_gains_solve_the_riccati_fixed_point_and_minimise_a_simulated_error():
    vo = np.array([0.026, 0.0028, np.radians(1.0)])
    loc = np.array([0.035, 0.057, np.radians(1.7)])
    k = fo.steady_state_gains(vo, loc, step_m=0.0)
    q, r = vo**2, loc**2
    prior = q / k  # K = Q / P-
    np.testing.assert_allclose(prior, prior * r / (prior + r) + q, rtol=1e-12)  # P- = P+ + Q, P+ = P- R / (P- + R)
    assert np.all((0 < k) & (k < 1)) and k[1] < 0.1  # VO's lateral error is 20x smaller than localization's
    # the heading error left after fusing moves the lateral one along each step: more weight on localizing y
    coupled = fo.steady_state_gains(vo, loc, step_m=0.27)
    assert coupled[1] > k[1] and coupled[0] == k[0] and coupled[2] == k[2]
    # the error of a constant-gain filter: VO adds white noise of variance Q each step, then the estimate is
    # averaged with a localization of white noise R. K gives the smallest error, and its variance is (1 - K) P-.
    rng = np.random.default_rng(0)
    n, qs, rs = 100_000, 0.01, 0.05
    e, v = rng.normal(0, qs, n), rng.normal(0, rs, n)
    kk = fo.steady_state_gains(np.full(3, qs), np.full(3, rs), 0.0)[0]

    def filtered_mse(gain):
        err, sq = 0.0, 0.0
        for i in range(n):
            err = (1 - gain) * (err + e[i]) + gain * v[i]
            sq += err * err if i >= 1000 else 0.0
        return sq / (n - 1000)

    mse = {g: filtered_mse(g) for g in (kk, 0.5 * kk, 2 * kk, 0.7)}
    assert min(mse, key=mse.get) == kk
    assert mse[kk] == pytest.approx((1 - kk) * qs**2 / kk, rel=0.05)


def test_steady_state_gains_reject_a_missing_rmse():
    with pytest.raises(ConfigError, match="kalman"):
        fo.steady_state_gains([0.01, 0.0, 0.02], [0.03, 0.05, 0.03], 0.2)


def test_variance_fusion_is_a_kalman_filter_that_settles_on_the_steady_state_gains(loop_dataset):
    """eval.follow_fusion = "variance" with constant noise: the per-keyframe gains converge to
    steady_state_gains (the same filter's fixed point), and with noisy VO and localization it beats both."""
    root, W, loc, n_teach = loop_dataset
    graph = PoseGraph.from_dataset(root, check_images=False)
    vo, perfect_loc = _perfect(graph, 0, 1)
    sd_vo, sd_loc = np.array([0.01, 0.002, 0.004]), np.array([0.05, 0.05, 0.02])
    rng = np.random.default_rng(1)
    vo_noisy = vo + rng.normal(0.0, sd_vo, size=vo.shape)
    loc_noise = rng.normal(0.0, sd_loc, size=(64, 3))

    def noisy(k, c):
        return perfect_loc(k, c) + loc_noise[k]

    q = np.tile(sd_vo**2, (len(vo), 1))
    fusion = fo.Variance(q, lambda k, c: sd_loc**2)
    path = fo.follow_path(graph, 0, 1, vo_noisy, noisy, fusion, window=2)
    gains = path["gain"]
    step = float(np.hypot(vo_noisy[-1, 0], vo_noisy[-1, 1]))
    np.testing.assert_allclose(gains[-1], fo.steady_state_gains(sd_vo, sd_loc, step), rtol=0.05)
    assert np.all(np.diff(gains[:5, 1]) > 0)  # from an exact start, the prior variance grows: more weight each step
    for k in range(len(gains)):  # each keyframe fused with its own gains
        np.testing.assert_allclose(
            path["fused"][k], fo.fuse(path["propagated"][k], path["localized"][k], gains[k]), atol=1e-12
        )
    s = fo.summarize(path, 0, 1, {0: "t", 1: "r"}, 2, fusion)
    assert s["weight_loc"] == "variance"
    assert s["rmse_fused"]["y_m"] < s["rmse_loc"]["y_m"] and s["rmse_fused"]["y_m"] < s["rmse_propagated"]["y_m"]


# ----------------------------------------------------------------------------------------------------- integrity


def _broken_sequence(sequence, vo, truth):
    """(which keyframe's images each live keyframe k shows, the VO steps those images give): blank (VO sees no
    motion), shuffled (a random order) or swapped (another run's, a quarter of the loop out of step)."""
    k_of = {
        "blank": np.arange(N_LIVE),
        "shuffled": np.random.default_rng(1).permutation(N_LIVE),
        "swapped": (np.arange(N_LIVE) + N_LIVE // 4) % N_LIVE,
    }[sequence]
    k_of[0] = 0
    if sequence == "blank":
        return k_of, np.zeros_like(vo)
    steps = vo.copy()
    j = k_of[1:]
    steps[1:] = [
        geometry.se2_compose(
            geometry.se2_invert(np.asarray(truth(a, 0), np.float64)), np.asarray(truth(b, 0), np.float64)
        )
        for a, b in zip(j[:-1], j[1:])
    ]
    return k_of, steps


@pytest.mark.parametrize("recovery", [False, True])
@pytest.mark.parametrize("sequence", ["blank", "shuffled", "swapped"])
def test_broken_image_sequences_end_lost_without_misleading(dense_loop, sequence, recovery):
    """What a network answers for images it cannot place, from the second live keyframe on. blank: VO sees no
    motion and the localizer answers a constant (zero). shuffled: the live images in a random order, so the
    localizer answers the truth of some other keyframe when that one is near the teach keyframe asked, garbage
    otherwise, and VO the motion between two random keyframes. swapped: the images of another run, out of step by
    a quarter of the loop: true answers, of the wrong place. Each ends lost, and no keyframe is `tracking` with an
    error above its alert limit (HMI)."""
    graph, vo, truth, garbage = dense_loop
    k_of, steps = _broken_sequence(sequence, vo, truth)

    def localize(k, c):
        if k == 0 or sequence == "blank":
            return np.zeros(3) if k else truth(k, c)
        t = truth(k_of[k], c)
        return t if np.hypot(t[0], t[1]) <= 0.6 else garbage[k, c]

    path = fo.follow_path(graph, 0, 1, steps, localize, fo.Fixed(0.7), 5, EvalConfig(follow_recovery=recovery))
    s = fo.summarize(path, 0, 1, {0: "t", 1: "r"}, 5, fo.Fixed(0.7), N_TEACH, True)
    assert path["status"][-1] == fo.LOST and np.mean(path["status"] == fo.LOST) > 0.8
    assert s["integrity"]["hmi"] == 0


def test_relocalization_needs_a_protection_level_within_the_alert_limits(dense_loop):
    """The blackout's recovery again, with a localizer that claims a heading sigma of 0.57 deg (kappa sigma =
    2.05 deg): under the default 3 deg heading limit it relocalizes as before; under a 1 deg limit the search finds
    the same winner, but its evidence cannot bound the error under the limit, so the path stays lost."""
    graph, vo, truth, garbage = dense_loop
    vo_blind = np.where((np.arange(len(vo)) >= 4)[:, None] & (np.arange(len(vo)) < 24)[:, None], 0.0, vo)

    def localize(k, c):
        t = truth(k, c)
        return np.zeros(3) if 5 <= k < 25 else (t if np.hypot(t[0], t[1]) <= 0.6 else garbage[k, c])

    claims = fo.Localizer(localize, variance=lambda k, c: np.array([1e-4, 1e-4, 1e-4]))
    default = fo.follow_path(graph, 0, 1, vo_blind, claims, fo.Fixed(0.7), 5, EvalConfig(follow_recovery=True))
    assert default["relocalized"].sum() == 1 and default["status"][-1] == fo.TRACKING
    strict = EvalConfig(follow_recovery=True, follow_alert_heading_deg=1.0)
    path = fo.follow_path(graph, 0, 1, vo_blind, claims, fo.Fixed(0.7), 5, strict)
    assert path["relocalized"].sum() == 0 and np.all(path["status"][2:] == fo.LOST)


def test_integrity_summary_counts_hmi_only_while_tracking():
    """HMI: an error above its alert limit on a `tracking` keyframe; availability: the share tracking."""
    fused = np.array([[0, 0.1, 0], [0, 0.5, 0], [0, 0.5, 0], [0, 0, np.radians(5.0)], [0, 0, 0]], np.float64)
    path = {
        "fused": fused,
        "target": np.zeros((5, 3)),
        "chosen_teach_index": np.array([0, 1, 2, 3, 9]),
        "gt_teach_index": np.array([0, 1, 2, 3, 6]),
        "status": np.array([0, 0, 2, 0, 0], np.int8),
    }
    s = integrity.summary(path, integrity.Limits(0.3, 3.0, 1.0, 1e-3), num_teach=10, loop=True)
    # keyframe 1: 0.5 m lateral while tracking; 3: 5 deg; 4: 3 keyframes off (wrapped: |9 - 6| = 3); 2 is lost
    assert s["hmi"] == 3 and s["hmi_rate"] == pytest.approx(0.6) and s["availability"] == pytest.approx(0.8)
    assert s["hmi_per_component"] == {"lateral_m": 1, "heading_deg": 1, "along_keyframes": 1}
    assert s["flagged_over_limit"] == 1 and s["per_status"]["lost"]["n"] == 1
    assert s["per_status"]["tracking"]["lateral_m"]["max"] == pytest.approx(0.5)
    assert integrity.Limits(0.3, 3.0, 1.0, 1e-3).kappa == pytest.approx(3.588, abs=1e-3)
    # 3 events in 5 keyframes: the 95 % Clopper-Pearson upper bound (the Beta(4, 2) quantile at 0.95)
    assert s["hmi_bound"] == pytest.approx(integrity.rate_upper_bound(3, 5)) and s["hmi_bound_confidence"] == 0.95


def test_rate_upper_bound_against_known_values():
    """The 95 % one-sided Clopper-Pearson bound: 1 - 0.05^(1/N) with no event (about 3/N, the rule of three), and
    the Beta(k + 1, N - k) quantile with k events, checked against an independent implementation (scipy)."""
    from scipy.special import betaincinv

    ub = integrity.rate_upper_bound
    assert ub(0, 4065) == pytest.approx(1 - 0.05 ** (1 / 4065), rel=1e-12)
    assert ub(0, 4065) == pytest.approx(3 / 4065, rel=2e-3)  # 7.37e-4: the rule of three
    assert ub(0, 15000) <= 2e-4 < ub(0, 14000)  # the goal needs 15,000 keyframes with no event
    for k, n in ((1, 100), (3, 5), (4, 4175), (28, 4175), (10, 10**6), (1, 2)):
        assert ub(k, n) == pytest.approx(float(betaincinv(k + 1, n - k, 0.95)), rel=1e-8), (k, n)
    assert ub(1, 100) == pytest.approx(0.0466, abs=1e-4)  # the textbook figure for 1 in 100
    assert ub(5, 5) == 1.0 and ub(0, 0) == 1.0  # every trial an event, or none seen: nothing bounded
    assert ub(3, 100, confidence=0.99) > ub(3, 100) > 3 / 100  # more confidence, a wider bound, above the rate
    with pytest.raises(ValueError):
        ub(6, 5)
    rec = integrity.hmi_record(0, 4065)
    assert integrity.hmi_text({**rec, "n": 4065}) == "0 HMI in 4065 keyframes (95 % bound 7.4e-04 per keyframe)"


@pytest.mark.parametrize(
    "key,value",
    [
        ("follow_alert_lateral_m", 0.0),
        ("follow_alert_heading_deg", -1.0),
        ("follow_alert_along_keyframes", float("inf")),
        ("follow_integrity_risk", 1.0),
    ],
)
def test_alert_limits_out_of_range_are_config_errors_naming_the_key(key, value):
    with pytest.raises(ConfigError, match=key):
        fo.check_settings(EvalConfig(**{key: value}))


def test_a_repeat_under_a_condition_absent_from_training_gives_no_hmi(tmp_path):
    """The tiny world with a repeat rendered at night without headlights in a bare season (no run has either),
    followed by an untrained network with a variance head through the real pieces: rendering, pipeline, VO steps
    and their variances, the head's validation calibration (with_sigma), the neighbours' localizations and the
    integrity account. A network that cannot place the images must not say `tracking` while off the path."""
    from dataclasses import replace

    import jax

    from deepmel_jax.config import Config
    from deepmel_jax.data import sampling, synth
    from deepmel_jax.data.pipeline import Pipeline
    from deepmel_jax.data.synth.presets import RunSpec, get_preset
    from deepmel_jax.nets.model import init_params, model_from_config

    tiny = get_preset("tiny")
    dark = RunSpec("Night, no headlights", 23.0, "bare", "overcast", split="test", day_of_year=340)
    runs = tuple(r for r in tiny.runs if r.split != "test") + (dark,)  # teach, train, val (the calibration), dark
    root = synth.generate(
        replace(tiny, name="tiny-dark", runs=runs, path_length_m=5.0),
        tmp_path / "data",
        seed=0,
        workers=1,
        progress=False,
    )
    cfg = Config()
    cfg.train.task, cfg.sampling.loc_val_size, cfg.pipeline.workers, cfg.eval.batch_size = "loc", 32, 1, 8
    cfg.model.conv_features, cfg.model.fc_features, cfg.model.variance_head = [8, 8, 8, 8, 8], [16, 16], True
    model = model_from_config(cfg.model)
    params = init_params(model, jax.random.key(2), 96, 128)
    graph = PoseGraph.from_dataset(root)
    dark_run = len(runs) - 1
    with Pipeline(graph, cfg) as pipe:
        steps, q = fo.vo_steps_and_variance(
            model, params, pipe, sampling.vo_pairs(graph, [dark_run]), None, False, True
        )
        localize = fo.network_localizer(graph, model, params, pipe, 0, dark_run, variance=True)
        localize, sigma = fo.with_sigma(localize, graph, cfg, (model, params, cfg), pipe, None)
        path = fo.follow_path(graph, 0, dark_run, steps, localize, fo.Variance(q, localize.variance), 2, cfg.eval)
    s = fo.summarize(path, 0, dark_run, {0: "t", dark_run: "d"}, 2, fo.Fixed(0.7), len(graph.poses(0)), True)
    assert sigma["sigma_source"].startswith("the variance head") and s["n"] > 5
    assert s["integrity"]["hmi"] == 0 and s["status_counts"]["lost"] > 0


def test_model_based_bound_tracks_the_fused_variance(loop_dataset):
    """The recorded model-based bound: the Joseph form equals the Kalman posterior at the Kalman gain, and a path
    fused by variance with the same noise carries exactly that filter's variance (its gains' posterior)."""
    p, r = np.array([0.04, 0.01, 0.002]), np.array([0.01, 0.03, 0.001])
    k = p / (p + r)
    np.testing.assert_allclose(integrity.fused_variance(p, k, r), (1 - k) * p, rtol=1e-12)
    assert np.all(integrity.fused_variance(p, 0.0, r) == p) and np.all(integrity.fused_variance(p, 1.0, r) == r)
    root, W, loc, n_teach = loop_dataset
    graph = PoseGraph.from_dataset(root, check_images=False)
    vo, perfect_loc = _perfect(graph, 0, 1)
    sd_vo, sd_loc = np.array([0.01, 0.002, 0.004]), np.array([0.05, 0.05, 0.02])
    q = np.tile(sd_vo**2, (len(vo), 1))
    localizer = fo.Localizer(perfect_loc, variance=lambda k, c: sd_loc**2)
    path = fo.follow_path(
        graph,
        0,
        1,
        vo,
        localizer,
        fo.Variance(q, localizer.variance),
        2,
        EvalConfig(follow_max_teach_distance_m=2.0),
        vo_variance=q,
    )
    kappa = integrity.Limits.of(EvalConfig()).kappa
    # perfect answers: no disagreement, so the bound is kappa times the filter's own sigma, below the status's
    post_var_y = (path["protection_filter"][:, 0] / kappa) ** 2
    assert np.all(path["protection_filter"][:, 0] <= path["protection"][:, 0] + 1e-12)
    assert post_var_y[-1] == pytest.approx(sd_loc[1] ** 2 * path["gain"][-1, 1], rel=1e-6)  # P+ = K R
    assert path["gate_ok"].all()


def test_alert_limits_are_checked_when_the_config_loads():
    from deepmel_jax.config import load_config

    with pytest.raises(ConfigError, match="follow_alert_heading_deg"):
        load_config("tiny", ["eval.follow_alert_heading_deg=0.0"])
    assert load_config("tiny", ["eval.follow_integrity_risk=1e-4"]).eval.follow_integrity_risk == 1e-4


def test_fused_bound_is_the_fusion_s_own_error_decomposition():
    """e_f = (I - W) e_p + W e_z for the fused estimate, so |I - W| B_p + |W| B_z bounds it for any errors within
    their bounds (and is reached when the signs line up); a zero weight on an infinite bound adds nothing; a VO
    step adds its own bound, and its length times the heading bound to y."""
    rng = np.random.default_rng(3)
    b_p, b_z = np.array([0.05, 0.02, 0.01]), np.array([0.01, 0.04, 0.03])
    for W in (0.7, np.array([0.2, 0.5, 0.9]), np.array([[0.6, 0.1, 0.0], [-0.2, 0.5, 0.3], [0.0, 0.05, 0.4]])):
        bound = integrity.fused_bound(b_p, W, b_z)
        Wm = np.asarray(W) if np.ndim(W) == 2 else np.diag(np.broadcast_to(W, (3,)))
        e_p = rng.uniform(-1, 1, (2000, 3)) * b_p
        e_z = rng.uniform(-1, 1, (2000, 3)) * b_z
        e_f = e_p @ (np.eye(3) - Wm).T + e_z @ Wm.T
        assert np.all(np.abs(e_f) <= bound + 1e-15)
        worst = np.sign(np.eye(3) - Wm) * b_p, np.sign(Wm) * b_z  # row i's worst case, per DOF
        for i in range(3):
            reach = (np.eye(3) - Wm)[i] @ worst[0][i] + Wm[i] @ worst[1][i]
            assert reach == pytest.approx(bound[i], rel=1e-12)
    assert np.array_equal(integrity.fused_bound(np.full(3, np.inf), 1.0, b_z), b_z)
    assert np.array_equal(integrity.fused_bound(b_p, 0.0, np.full(3, np.inf)), b_p)
    step, kappa = np.array([0.3, 0.4, 0.0]), 2.0  # 0.5 m
    after = integrity.ChainBound.of(b_p).propagated(b_z**2, step, kappa, np.zeros(3, bool))
    np.testing.assert_allclose(after.value(kappa), b_p + kappa * b_z + np.array([0.0, 0.5 * b_p[2], 0.0]), rtol=1e-12)
    assert not after.walk.any()


def test_a_walked_dof_carries_the_vo_errors_as_their_exact_covariance():
    """Through a chain of VO steps and fusions (one with a gain matrix that mixes DOFs) the error is a part bounded
    by `worst` (the localization's errors, here all +B_z, and the unwalked DOF's steps, here all +kappa sigma) plus
    a Gaussian part from the walked DOFs' independent VO errors, whose variance over many draws is the walk's
    diagonal. The walk is tighter than adding kappa sigma per step; tightened takes the smaller bound per DOF and
    drops that DOF's walk."""
    rng = np.random.default_rng(0)
    kappa, n, draws = 2.5, 12, 20000
    walked = integrity.walked_dofs(["x", "theta"])
    sd_vo, b_z = np.array([0.01, 0.02, 0.003]), np.array([0.05, 0.04, 0.01])
    W = [np.diag(rng.uniform(0.0, 0.6, 3)) for _ in range(n)]
    W[5] = np.array([[0.5, 0.1, 0.0], [0.0, 0.3, 0.0], [0.3, 0.0, 0.2]])
    no_lever = np.zeros(3)  # a zero-length step: y takes no heading error
    chain, d, m = integrity.ChainBound.of(np.zeros(3)), np.zeros(3), np.zeros((draws, 3))
    for Wk in W:
        chain = chain.propagated(sd_vo**2, no_lever, kappa, walked).fused(Wk, b_z)
        A = np.eye(3) - Wk
        d = A @ (d + np.where(walked, 0.0, kappa * sd_vo)) + Wk @ b_z
        m = (m + rng.normal(0.0, np.where(walked, sd_vo, 0.0), (draws, 3))) @ A.T
        assert np.all(np.abs(d) <= chain.worst + 1e-12)
        np.testing.assert_allclose(m.var(0)[walked], np.diag(chain.walk)[walked], rtol=0.05)
    assert not chain.walk[1].any() and not chain.walk[:, 1].any()
    plain = integrity.ChainBound.of(np.zeros(3))
    for Wk in W:
        plain = plain.propagated(sd_vo**2, no_lever, kappa, np.zeros(3, bool)).fused(Wk, b_z)
    assert np.all(chain.value(kappa)[walked] < plain.value(kappa)[walked])
    assert chain.value(kappa)[1] == pytest.approx(plain.value(kappa)[1], rel=1e-12)
    own = chain.value(kappa) * np.array([0.5, 2.0, 2.0])  # x's smaller than the chain's
    tight = chain.tightened(own, kappa)
    np.testing.assert_allclose(tight.value(kappa), np.minimum(own, chain.value(kappa)), rtol=1e-12)
    assert not tight.walk[0].any() and not tight.walk[:, 0].any() and tight.walk[2, 2] == chain.walk[2, 2]


def test_the_gains_cross_terms_on_the_observed_innovation_are_a_known_offset():
    """e_f = (I - W) e_p + W e_z, and nu = e_z - e_p is observed: row i is (1 - W_ii) e_p,i + W_ii e_z,i plus the
    known sum_{j != i} W_ij nu_j. Over random gain matrices that mix DOFs and errors anywhere within their bounds
    (a walked heading part drawn Gaussian), the bound with the innovation holds like the one without (the worst
    case always, the walk at its Gaussian rate), is never larger, and is smaller where the cross terms weigh;
    a diagonal gain gives the same bound."""
    rng = np.random.default_rng(3)
    kappa, draws = 2.5, 20
    b_p, b_z, sd_walk = np.array([0.05, 0.2, 0.01]), np.array([0.03, 0.1, 0.06]), np.array([0.0, 0.0, 0.02])
    prior = integrity.ChainBound(b_p, np.diag(sd_walk**2))
    over, ratio = np.zeros(3), []
    for _ in range(50):  # 1,000 draws in all
        W = np.diag(rng.uniform(0.05, 0.5, 3)) + rng.uniform(-0.3, 0.3, (3, 3)) * (1 - np.eye(3))
        coupled = prior.fused(W, b_z).value(kappa)
        e_p = rng.uniform(-1, 1, (draws, 3)) * b_p + rng.normal(0.0, 1.0, (draws, 3)) * sd_walk
        e_z = rng.uniform(-1, 1, (draws, 3)) * b_z
        for p_, z_ in zip(e_p, e_z):
            bound = prior.fused(W, b_z, z_ - p_, kappa).value(kappa)
            assert np.all(bound <= coupled + 1e-12)
            over += np.abs((np.eye(3) - W) @ p_ + W @ z_) > bound + 1e-12
            ratio.append(bound / coupled)
    # the walked heading's Gaussian tail: 2 (1 - Phi(2.5)) = 1.2 % of 1,000 draws; x and y, all worst case: none
    assert over[0] == 0 and over[1] == 0 and over[2] <= 0.03 * 1000
    assert np.mean(np.asarray(ratio)[:, 2]) < 0.8
    D = np.diag([0.2, 0.3, 0.4])
    np.testing.assert_allclose(
        prior.fused(D, b_z, np.array([0.1, -0.2, 0.3]), kappa).value(kappa), prior.fused(D, b_z).value(kappa)
    )


def test_the_record_names_the_bound_the_status_rested_on():
    """follow.json's integrity "bound": the settings that formed the status's bound, as given; without both
    networks' variances "fused" falls back to the localization's own bound, and the record says so."""
    g = EvalConfig(follow_vo_walk=[], follow_shadow=False, follow_observed_coupling=False)
    assert fo.bound_settings(g, True) == {
        "protection": "fused",
        "protection_used": "fused",
        "vo_walk": [],
        "shadow": False,
        "observed_coupling": False,
    }
    assert fo.bound_settings(g, False) == {"protection": "fused", "protection_used": "localization"}
    assert fo.bound_settings(EvalConfig(follow_protection="localization"), True)["protection_used"] == "localization"


WEAK = (4, 8)  # the weak stretch's first and last live keyframes


def _weak_stretch(graph, sd_weak):
    """Perfect networks whose localization claims sd_weak (a large sigma) on live keyframes WEAK and a small one
    elsewhere: (vo, VO variances, the Localizer, which of follow_path's keyframes are weak)."""
    vo, perfect_loc = _perfect(graph, 0, 1)
    sd_vo, sd_good = np.array([0.01, 0.002, 0.0005]), np.array([0.02, 0.02, 0.002])
    q = np.tile(sd_vo**2, (len(vo), 1))
    is_weak = lambda k: WEAK[0] <= k <= WEAK[1]  # noqa: E731
    localizer = fo.Localizer(perfect_loc, variance=lambda k, c: (sd_weak if is_weak(k) else sd_good) ** 2)
    return vo, q, localizer, np.array([is_weak(k) for k in range(1, len(vo) + 1)])


@pytest.mark.parametrize("protection", ["localization", "fused"])
def test_a_weak_localization_carried_by_vo_tracks_only_with_the_fused_bound(loop_dataset, protection):
    """The localization claims a heading sigma of 1.1 deg (kappa sigma ~4 deg, over the 3 deg limit) on 5 live
    keyframes while its answers and VO stay right. The localization's own bound cannot hold those keyframes under
    the limit; the bound through the fusion can, since the estimate then rests on VO (small weight on the weak
    answer), and it claims more there than elsewhere (VO's steps added in the worst case, eval.follow_vo_walk
    empty, no shadow). Neither misleads, and with a localizer that claims no variance "fused" is "localization"."""
    root, W, loc, n_teach = loop_dataset
    graph = PoseGraph.from_dataset(root, check_images=False)
    vo, q, localizer, weak = _weak_stretch(graph, np.array([0.02, 0.02, np.radians(1.1)]))
    gates = EvalConfig(
        follow_max_teach_distance_m=2.0, follow_protection=protection, follow_vo_walk=[], follow_shadow=False
    )
    path = fo.follow_path(graph, 0, 1, vo, localizer, fo.Variance(q, localizer.variance), 2, gates, vo_variance=q)
    s = fo.summarize(path, 0, 1, {0: "t", 1: "r"}, 2, fo.Variance(q, localizer.variance), n_teach, True)
    heading_pl = path["protection"][:, 1]
    assert s["integrity"]["hmi"] == 0 and path["gate_ok"].all()
    assert np.all(path["status"][~weak] == fo.TRACKING)
    if protection == "localization":
        assert np.all(heading_pl[weak] > 3.0) and np.all(path["status"][weak] != fo.TRACKING)
    else:
        assert np.all(path["status"] == fo.TRACKING)
        assert heading_pl[weak].min() > heading_pl[~weak].max()  # the weak stretch still claims more
    plain = fo.Localizer(localizer.one)  # claims nothing: no bound through the fusion
    a, b = (
        fo.follow_path(
            graph,
            0,
            1,
            vo,
            plain,
            fo.Fixed(0.7),
            2,
            EvalConfig(follow_max_teach_distance_m=2.0, follow_protection=m),
            vo_variance=q,
        )
        for m in ("localization", "fused")
    )
    np.testing.assert_array_equal(a["protection"], b["protection"])


def test_a_heading_walk_holds_a_weak_stretch_that_the_worst_case_chain_cannot(loop_dataset):
    """The weak stretch again with a noisier VO heading (kappa sigma 0.6 deg a step): adding that per step takes
    the heading bound over the 3 deg limit within the stretch; adding the steps' variances (eval.follow_vo_walk)
    holds it under, still claiming more there than elsewhere. Neither misleads; x and y are unchanged."""
    root, W, loc, n_teach = loop_dataset
    graph = PoseGraph.from_dataset(root, check_images=False)
    vo, _, localizer, weak = _weak_stretch(graph, np.array([0.02, 0.02, np.radians(1.1)]))
    q = np.tile(np.array([0.01, 0.002, 0.003]) ** 2, (len(vo), 1))
    paths = {}
    for walk in ([], ["theta"]):
        gates = EvalConfig(follow_max_teach_distance_m=2.0, follow_vo_walk=walk)
        path = fo.follow_path(graph, 0, 1, vo, localizer, fo.Variance(q, localizer.variance), 2, gates, vo_variance=q)
        s = fo.summarize(path, 0, 1, {0: "t", 1: "r"}, 2, fo.Variance(q, localizer.variance), n_teach, True)
        assert s["integrity"]["hmi"] == 0 and path["gate_ok"].all()
        paths[bool(walk)] = path
    chain, walked = paths[False], paths[True]
    assert chain["protection"][weak, 1].max() > 3.0 and np.any(chain["status"][weak] != fo.TRACKING)
    assert np.all(walked["status"] == fo.TRACKING)
    assert walked["protection"][weak, 1].max() > walked["protection"][~weak, 1].max()
    assert np.all(walked["protection"][:, 1] <= chain["protection"][:, 1] + 1e-12)
    np.testing.assert_allclose(walked["protection"][:, 2], chain["protection"][:, 2], rtol=1e-12)


def test_the_shadow_estimate_only_tightens_the_bound_and_never_misleads(loop_dataset):
    """The weak stretch with its answers biased by 2 deg in heading (inside the weak sigma): the shadow estimate
    skips them, so the estimate's bound (its own, or the shadow's plus their gap, the smaller) is never larger
    than without the shadow and smaller somewhere in the stretch, and neither misleads."""
    root, W, loc, n_teach = loop_dataset
    graph = PoseGraph.from_dataset(root, check_images=False)
    vo, q, localizer, weak = _weak_stretch(graph, np.array([0.02, 0.02, np.radians(1.1)]))
    good = localizer.one
    biased = fo.Localizer(
        lambda k, c: good(k, c) + (np.array([0.0, 0.0, np.radians(2.0)]) if WEAK[0] <= k <= WEAK[1] else 0.0),
        variance=localizer.variance,
    )
    paths = {}
    for shadow in (False, True):
        gates = EvalConfig(follow_max_teach_distance_m=2.0, follow_vo_walk=[], follow_shadow=shadow)
        path = fo.follow_path(graph, 0, 1, vo, biased, fo.Variance(q, biased.variance), 2, gates, vo_variance=q)
        s = fo.summarize(path, 0, 1, {0: "t", 1: "r"}, 2, fo.Variance(q, biased.variance), n_teach, True)
        assert s["integrity"]["hmi"] == 0
        paths[shadow] = path
    on, off = paths[True]["protection"], paths[False]["protection"]
    assert np.all(on <= off + 1e-12) and np.any(on[weak, 1] < off[weak, 1] - 1e-6)
    np.testing.assert_array_equal(paths[True]["fused"], paths[False]["fused"])  # the estimate itself is the same


@pytest.mark.parametrize("sequence", ["shuffled", "swapped"])
def test_broken_localizations_claiming_small_sigmas_stay_lost_with_the_fused_bound(dense_loop, sequence):
    """The broken sequences again, the localizer claiming a small sigma and VO a calibrated one, under "fused": a
    wrong answer that claims to be precise gets a large weight, so its disagreement with its neighbours still
    counts in full and nothing misleads."""
    graph, vo, truth, garbage = dense_loop
    k_of, steps = _broken_sequence(sequence, vo, truth)

    def localize(k, c):
        t = truth(k_of[k], c)
        return t if k == 0 or np.hypot(t[0], t[1]) <= 0.6 else garbage[k, c]

    sd = np.array([0.01, 0.01, 0.002])
    q = np.tile(np.array([0.01, 0.01, 0.005]) ** 2, (len(vo), 1))
    claims = fo.Localizer(localize, variance=lambda k, c: sd**2)
    gates = EvalConfig(follow_protection="fused")
    path = fo.follow_path(graph, 0, 1, steps, claims, fo.Variance(q, claims.variance), 5, gates, vo_variance=q)
    s = fo.summarize(path, 0, 1, {0: "t", 1: "r"}, 5, fo.Variance(q, claims.variance), N_TEACH, True)
    assert path["status"][-1] == fo.LOST and np.mean(path["status"] == fo.LOST) > 0.8
    assert s["integrity"]["hmi"] == 0
