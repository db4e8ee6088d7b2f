"""The pose loss and the squared-error sums against their formulas written out in numpy."""

import jax.numpy as jnp
import numpy as np
import pytest

from deepmel_jax.nets.loss import pose_loss, segment_squared_error_sums


def _data(n=7, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, 3)).astype(np.float32), rng.normal(size=(n, 3)).astype(np.float32)


def test_pose_loss_is_the_weighted_quadratic_form():
    pred, target = _data()
    W = np.diag([1.0, 1.0, 10.0])
    want = np.mean([0.5 * (p - t) @ W @ (p - t) for p, t in zip(pred, target)])
    np.testing.assert_allclose(pose_loss(jnp.asarray(pred), jnp.asarray(target)), want, rtol=1e-5)
    W2 = np.diag([2.0, 0.5, 3.0])
    want2 = np.mean([0.5 * (p - t) @ W2 @ (p - t) for p, t in zip(pred, target)])
    np.testing.assert_allclose(pose_loss(pred, target, weights=(2.0, 0.5, 3.0)), want2, rtol=1e-5)


def test_pose_loss_masked_mean_ignores_padding():
    pred, target = _data()
    mask = np.array([1, 1, 0, 1, 0, 0, 1], bool)
    padded = pred.copy()
    padded[~mask] = 1e6  # padding rows must not count whatever they hold
    np.testing.assert_allclose(pose_loss(padded, target, mask=mask), pose_loss(pred[mask], target[mask]), rtol=1e-5)
    assert float(pose_loss(pred, target, mask=np.zeros(7, bool))) == 0.0


def test_squared_error_sums_wrap_theta():
    pred = np.array([[1.0, 2.0, np.pi - 0.1], [0.0, 0.0, 0.0]], np.float32)
    target = np.array([[0.5, 0.0, -np.pi + 0.1], [1.0, -1.0, 0.3]], np.float32)
    one_cell = np.zeros(2, np.int32)
    got, counts = segment_squared_error_sums(pred, target, None, one_cell, 1)
    np.testing.assert_allclose(np.asarray(got)[0], [0.25 + 1.0, 4.0 + 1.0, 0.2**2 + 0.3**2], rtol=1e-4)
    assert np.asarray(counts).tolist() == [2]
    got_masked, _ = segment_squared_error_sums(pred, target, np.array([False, True]), one_cell, 1)
    np.testing.assert_allclose(np.asarray(got_masked)[0], [1.0, 1.0, 0.09], rtol=1e-5)


def test_segment_sums_match_a_loop():
    pred, target = _data(n=9, seed=1)
    seg = np.array([0, 2, 2, 1, 0, 2, 3, 3, 0])
    mask = np.array([1, 1, 1, 0, 1, 1, 1, 0, 1], bool)
    sums, counts = segment_squared_error_sums(pred, target, mask, seg, 5)
    d = pred - target
    d[:, 2] = (d[:, 2] + np.pi) % (2 * np.pi) - np.pi
    for s in range(5):
        rows = (seg == s) & mask
        np.testing.assert_allclose(np.asarray(sums)[s], (d[rows] ** 2).sum(axis=0), rtol=1e-5, atol=1e-7)
        assert float(counts[s]) == rows.sum()


def test_gaussian_nll_is_smallest_at_the_squared_error_and_ignores_masked_rows():
    from deepmel_jax.nets.loss import gaussian_nll

    sq = jnp.array([[0.04, 0.01, 0.0009], [0.09, 0.04, 0.0004]])
    best = float(gaussian_nll(jnp.log(sq), sq))
    for shift in (-0.5, 0.5):
        assert float(gaussian_nll(jnp.log(sq) + shift, sq)) > best
    # 0.5 sum (1 + log e^2) per row at the minimum, averaged over rows
    assert best == pytest.approx(float(jnp.mean(0.5 * jnp.sum(1.0 + jnp.log(sq), axis=-1))), rel=1e-6)
    masked = gaussian_nll(jnp.log(sq), sq.at[1].set(1e6), jnp.array([True, False]))
    assert float(masked) == pytest.approx(float(0.5 * jnp.sum(1.0 + jnp.log(sq[0]))), rel=1e-6)
