"""Test-time symmetry: averaging the prediction for (a, b) with the inverted prediction for (b, a)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from deepmel_jax import geometry
from deepmel_jax.nets import inference
from deepmel_jax.nets.model import DeepMEL, init_params

H, W = 32, 32  # with a one-level pyramid: the smallest model, fast to compile


def _images(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, H, W, 12), dtype=np.uint8)


def _place(images6: jax.Array) -> jax.Array:
    """A made-up 'where was this stereo pair taken' from its channel means: (x_m, y_m, theta_rad) [B, 3]."""
    m = jnp.mean(images6.astype(jnp.float32), axis=(1, 2)) / 255.0
    return jnp.stack([2.0 * m[:, 0] - 1.0, m[:, 1] - m[:, 4], 2.0 * (m[:, 2] - m[:, 5])], axis=-1)


def _antisymmetric(params, images):
    """T_tgt_src = P_tgt^-1 P_src of the two made-up places: f(b, a) is exactly the inverse of f(a, b)."""
    src, tgt = _place(images[..., :6]), _place(images[..., 6:])
    c, s = jnp.cos(tgt[:, 2]), jnp.sin(tgt[:, 2])
    dx, dy = src[:, 0] - tgt[:, 0], src[:, 1] - tgt[:, 1]
    return jnp.stack([c * dx + s * dy, -s * dx + c * dy, src[:, 2] - tgt[:, 2]], axis=-1)


def test_swap_pairs_exchanges_source_and_target():
    x = _images(2)
    sw = np.asarray(inference.swap_pairs(jnp.asarray(x)))
    np.testing.assert_array_equal(sw[..., :6], x[..., 6:])
    np.testing.assert_array_equal(sw[..., 6:], x[..., :6])


def test_exactly_antisymmetric_network_is_unchanged():
    x = jnp.asarray(_images(5)[:, :8, :8])
    f = jax.jit(_antisymmetric)
    plain = np.asarray(f(None, x))
    assert np.abs(plain).max() > 0.01  # not a trivial all-zero answer
    # the made-up network really is antisymmetric: its swapped prediction is the inverse
    np.testing.assert_allclose(geometry.se2_invert(np.asarray(f(None, inference.swap_pairs(x)))), plain, atol=1e-5)
    np.testing.assert_allclose(np.asarray(jax.jit(inference.symmetrized(_antisymmetric))(None, x)), plain, atol=1e-5)


def test_symmetric_prediction_equals_the_manual_formula():
    """On a real (tiny, random) DeepMEL, which is not antisymmetric: predict(symmetric=True) gives
    0.5 (f(a,b) + inv(f(b,a))) in x, y and the circular mean in theta. (Two compiled shapes: the model is slow
    to compile on a shared CPU.)"""
    model = DeepMEL(conv_features=(4, 6, 8, 8, 5), fc_features=(16, 12), spp_levels=(1,), dropout_rate=0.0)
    # random weights without compiling model.init (tens of seconds on a shared CPU)
    shapes = jax.eval_shape(lambda k: init_params(model, k, H, W), jax.random.key(0))
    rng = np.random.default_rng(0)
    params = jax.tree_util.tree_map(lambda a: rng.normal(0.0, 0.3, a.shape).astype(np.float32), shapes)
    x = _images(3, seed=1)
    both = inference.predict(model, params, np.concatenate([x, np.concatenate([x[..., 6:], x[..., :6]], -1)]))
    ab, inv = both[:3], geometry.se2_invert(both[3:].astype(np.float64))
    assert np.abs(inv - ab).max() > 1e-4  # the symmetry has something to average
    want = np.concatenate(
        [
            0.5 * (ab[:, :2] + inv[:, :2]),
            np.arctan2(np.sin(ab[:, 2]) + np.sin(inv[:, 2]), np.cos(ab[:, 2]) + np.cos(inv[:, 2]))[:, None],
        ],
        axis=1,
    )
    np.testing.assert_allclose(inference.predict(model, params, x, symmetric=True), want, atol=1e-5)


def test_average_with_swapped_takes_theta_on_the_circle():
    a = jnp.array([[0.0, 0.0, np.radians(179.0)]])
    b = jnp.array([[0.0, 0.0, np.radians(179.0)]])  # inverse: -179 deg; the mean of 179 and -179 is 180, not 0
    th = float(jax.jit(inference.average_with_swapped)(a, b)[0, 2])
    assert abs(geometry.wrap_angle(th - np.pi)) < 1e-6
