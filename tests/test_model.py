"""DeepMEL's shapes and parameter counts at the paper size and a tiny width; SPP against a brute-force reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from deepmel_jax.config import ModelConfig
from deepmel_jax.errors import ConfigError
from deepmel_jax.nets.model import (
    DeepMEL,
    SpaceToDepthConv,
    adaptive_bin_edges,
    count_params,
    dense_dot_general,
    init_params,
    local_correlation,
    max_pool_fast_grad,
    model_from_config,
    num_spp_features,
    spatial_pyramid_pool,
)

TINY = dict(conv_features=(4, 6, 8, 8, 5), fc_features=(16, 12))


def expected_params(conv, fc, levels=(5, 3, 2, 1), in_ch=12):
    """Closed-form count: conv kernels + biases, then the dense layers on C5 * sum(n^2) SPP features."""
    kernels = (11, 5, 3, 3, 3)
    n, prev = 0, in_ch
    for k, c in zip(kernels, conv):
        n += k * k * prev * c + c
        prev = c
    prev = conv[-1] * sum(l * l for l in levels)
    for w in list(fc) + [3]:
        n += prev * w + w
        prev = w
    return n


def test_paper_size_parameter_count_without_running():
    model = DeepMEL()
    shapes = jax.eval_shape(lambda k: init_params(model, k, 384, 512), jax.random.key(0))
    assert num_spp_features(model) == 9984
    assert count_params(shapes) == 61_543_907
    assert shapes["params"]["fc1"]["kernel"].shape == (9984, 4096)
    out = jax.eval_shape(lambda p, x: model.apply(p, x), shapes, jax.ShapeDtypeStruct((2, 384, 512, 12), jnp.uint8))
    assert out.shape == (2, 3) and out.dtype == jnp.float32


def test_tiny_width_count_is_the_closed_form_at_any_image_size_and_dropout_acts_only_in_training():
    model = DeepMEL(**TINY)
    params = init_params(model, jax.random.key(0), 96, 128)
    assert count_params(params) == expected_params(TINY["conv_features"], TINY["fc_features"])
    x = jax.random.randint(jax.random.key(1), (3, 96, 128, 12), 0, 256).astype(jnp.uint8)
    apply = jax.jit(model.apply, static_argnames="train")  # eager apply compiles op by op: seconds
    y = apply(params, x)
    assert y.shape == (3, 3) and bool(jnp.all(jnp.isfinite(y)))
    # Dropout is active only in training, and then needs (and uses) the rng.
    y_train = apply(params, x, train=True, rngs={"dropout": jax.random.key(2)})
    assert not np.allclose(np.asarray(y_train), np.asarray(y))
    # The parameter count does not depend on the image size (SPP fixes the FC input).
    other = jax.eval_shape(lambda k: init_params(model, k, 131, 173), jax.random.key(0))
    assert count_params(other) == count_params(params)


def test_uint8_and_normalised_float_inputs_agree():
    model = DeepMEL(**TINY, use_lrn=True)
    params = init_params(model, jax.random.key(0), 96, 128)
    x = jax.random.randint(jax.random.key(1), (2, 96, 128, 12), 0, 256).astype(jnp.uint8)
    apply = jax.jit(model.apply)
    np.testing.assert_allclose(
        apply(params, x), apply(params, x.astype(jnp.float32) / 255.0 - 0.5), rtol=1e-5, atol=1e-6
    )


def brute_force_spp(x, levels):
    """Loop over every bin with PyTorch AdaptiveMaxPool2d's edges, levels concatenated, each [n, n, C] row-major."""
    b, h, w, c = x.shape
    feats = []
    for n in levels:
        grid = np.zeros((b, n, n, c), x.dtype)
        for i in range(n):
            for j in range(n):
                r0, r1 = int(np.floor(i * h / n)), int(np.ceil((i + 1) * h / n))
                c0, c1 = int(np.floor(j * w / n)), int(np.ceil((j + 1) * w / n))
                grid[:, i, j] = x[:, r0:r1, c0:c1].max(axis=(1, 2))
        feats.append(grid.reshape(b, -1))
    return np.concatenate(feats, axis=1)


@pytest.mark.parametrize("h,w", [(5, 7), (7, 5), (11, 13), (23, 31), (6, 9)])
def test_spp_matches_brute_force_on_odd_sizes(h, w):
    x = np.random.default_rng(h * 100 + w).normal(size=(2, h, w, 3)).astype(np.float32)
    levels = (5, 3, 2, 1)
    got = np.asarray(spatial_pyramid_pool(jnp.asarray(x), levels))
    assert got.shape == (2, 3 * 39)
    np.testing.assert_array_equal(got, brute_force_spp(x, levels))


def test_bin_edges_cover_and_overlap_like_pytorch():
    # 7 cells in 5 bins: ceil/floor edges overlap instead of dropping a cell.
    assert adaptive_bin_edges(7, 5) == [(0, 2), (1, 3), (2, 5), (4, 6), (5, 7)]
    assert adaptive_bin_edges(5, 5) == [(i, i + 1) for i in range(5)]


def test_spp_rejects_a_map_smaller_than_the_finest_level():
    with pytest.raises(ValueError, match="smaller than the finest level"):
        spatial_pyramid_pool(jnp.zeros((1, 4, 9, 2)), (5, 1))


def test_model_from_config_and_its_errors():
    m = model_from_config(ModelConfig(conv_features=[4, 6, 8, 8, 5], fc_features=[16], dropout_rate=0.1))
    assert m.conv_features == (4, 6, 8, 8, 5) and m.fc_features == (16,) and m.dropout_rate == 0.1
    with pytest.raises(ConfigError, match="model.conv_features"):
        model_from_config(ModelConfig(conv_features=[4, 6, 8]))
    with pytest.raises(ConfigError, match="model.dropout_rate"):
        model_from_config(ModelConfig(dropout_rate=1.0))
    with pytest.raises(ConfigError, match="model.fusion"):
        model_from_config(ModelConfig(fusion="late"))
    with pytest.raises(ConfigError, match="model.corr_max_disp"):
        model_from_config(ModelConfig(fusion="correlation", corr_max_disp=0))


def test_local_correlation_matches_a_loop():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(2, 2, 5, 7, 3)).astype(np.float32)
    d = 2
    got = np.asarray(local_correlation(jnp.asarray(a), jnp.asarray(b), d))
    assert got.shape == (2, 5, 7, 25)
    want = np.zeros_like(got)
    for k, (dy, dx) in enumerate((dy, dx) for dy in range(-d, d + 1) for dx in range(-d, d + 1)):
        for y in range(5):
            for x in range(7):
                if 0 <= y + dy < 5 and 0 <= x + dx < 7:
                    want[:, y, x, k] = (a[:, y, x] * b[:, y + dy, x + dx]).mean(-1)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_correlation_fusion_runs_one_set_of_lower_convs_on_each_stereo_pair():
    conv, d = (4, 6, 8, 8, 5), 3
    m = model_from_config(
        ModelConfig(conv_features=list(conv), fc_features=[16, 12], fusion="correlation", corr_max_disp=d)
    )
    params = init_params(m, jax.random.key(0), 96, 128)
    p = params["params"]
    assert p["conv1"]["kernel"].shape == (11, 11, 6, 4)  # one stereo pair's 6 channels, shared by both pairs
    assert p["conv3"]["kernel"].shape == (3, 3, (2 * d + 1) ** 2 + 2 * 6, 8)  # correlation + both conv2 maps
    # the early-fusion network's count with conv1 on 6 channels and conv3 on the wider input
    early = expected_params(conv, (16, 12))
    assert count_params(params) == early - 11 * 11 * 6 * 4 + 3 * 3 * ((2 * d + 1) ** 2 + 12 - 6) * 8
    x = jax.random.randint(jax.random.key(1), (3, 96, 128, 12), 0, 256).astype(jnp.uint8)
    y = jax.jit(m.apply)(params, x)
    assert y.shape == (3, 3) and np.isfinite(np.asarray(y)).all()
    # the two pairs are not interchangeable: swapping source and target changes the answer
    swapped = jnp.concatenate([x[..., 6:], x[..., :6]], axis=-1)
    assert not np.allclose(np.asarray(jax.jit(m.apply)(params, swapped)), np.asarray(y))
    # hybrid: the early-fusion conv1-2 (12 channels) beside the pairs' own, all four maps into conv3
    h = model_from_config(ModelConfig(conv_features=list(conv), fc_features=[16, 12], fusion="hybrid", corr_max_disp=d))
    hp = jax.eval_shape(lambda k: init_params(h, k, 96, 128), jax.random.key(0))["params"]
    assert hp["conv1"]["kernel"].shape == (11, 11, 12, 4) and hp["pair_conv1"]["kernel"].shape == (11, 11, 6, 4)
    assert hp["conv3"]["kernel"].shape == (3, 3, (2 * d + 1) ** 2 + 3 * 6, 8)


def test_bfloat16_compute_keeps_float32_params_and_output():
    f32 = DeepMEL(**TINY)
    bf16 = DeepMEL(**TINY, dtype="bfloat16")
    params = init_params(f32, jax.random.key(0), 96, 128)
    shapes = jax.eval_shape(lambda k: init_params(bf16, k, 96, 128), jax.random.key(0))
    assert all(p.dtype == jnp.float32 for p in jax.tree_util.tree_leaves(shapes))
    x = jax.random.randint(jax.random.key(1), (2, 96, 128, 12), 0, 256).astype(jnp.uint8)
    y16 = jax.jit(bf16.apply)(params, x)
    assert y16.dtype == jnp.float32  # bf16's values, bounded and unlike f32's: test_model_values


def test_space_to_depth_conv1_equals_the_plain_conv_with_the_same_params():
    import flax.linen as nn

    rng = np.random.default_rng(0)
    for h, w in ((96, 128), (97, 131)):  # an odd size exercises the block padding
        x = jnp.asarray(rng.normal(size=(2, h, w, 12)).astype(np.float32))
        plain = nn.Conv(16, (11, 11), strides=(4, 4), padding=((2, 2), (2, 2)))
        params = plain.init(jax.random.key(0), x)
        s2d = SpaceToDepthConv(16, 11, 4, 2)
        assert jax.tree_util.tree_all(
            jax.tree_util.tree_map(  # same pytree and initial values as nn.Conv's
                lambda a, b: a.shape == b.shape and bool((a == b).all()), params, s2d.init(jax.random.key(0), x)
            )
        )
        ref = np.asarray(jax.jit(plain.apply)(params, x))
        np.testing.assert_allclose(np.asarray(jax.jit(s2d.apply)(params, x)), ref, rtol=1e-4, atol=1e-5)


def test_dense_gradient_form_equals_plain_matmul():
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(5, 40)).astype(np.float32))
    w = jnp.asarray(rng.normal(size=(40, 24)).astype(np.float32))
    dn = (((1,), (0,)), ((), ()))
    loss = lambda dot: lambda x, w: jnp.sum(jnp.sin(dot(x, w, dn)))  # noqa: E731
    got = jax.grad(loss(dense_dot_general), argnums=(0, 1))(x, w)
    want = jax.grad(loss(jax.lax.dot_general), argnums=(0, 1))(x, w)
    np.testing.assert_allclose(dense_dot_general(x, w, dn), x @ w, rtol=1e-6)
    for g, r in zip(got, want):
        np.testing.assert_allclose(g, r, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("shape, ties", [((2, 23, 31, 5), False), ((2, 11, 15, 4), True), ((1, 12, 12, 3), True)])
def test_fast_max_pool_gradient_equals_select_and_scatter(shape, ties):
    import flax.linen as nn

    x = jax.random.normal(jax.random.key(0), shape)
    if ties:  # ReLU zeros and repeated values: the gradient must go to the first max of each window, as XLA's
        x = jnp.round(jax.nn.relu(x) * 2) / 2
    oh, ow = (shape[1] - 3) // 2 + 1, (shape[2] - 3) // 2 + 1
    g = jax.random.normal(jax.random.key(1), (shape[0], oh, ow, shape[3]))
    plain = lambda x: nn.max_pool(x, window_shape=(3, 3), strides=(2, 2), padding="VALID")  # noqa: E731
    np.testing.assert_array_equal(max_pool_fast_grad(x, 3, 2), plain(x))
    got = jax.grad(lambda x: jnp.sum(max_pool_fast_grad(x, 3, 2) * g))(x)
    want = jax.grad(lambda x: jnp.sum(plain(x) * g))(x)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)  # overlapping windows summed in another order
    if ties:
        assert int(jnp.sum(got != 0)) <= g.size  # one input per window at most, ties or not
