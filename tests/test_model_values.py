"""The network's geometry and values, not only its output shape: every layer's map size at the paper's 512x384 and
the default 128x96 (worked out by hand from AlexNet's strides, paddings and pools), the outputs against the
PyTorch twin (benchmarks/torch_deepmel.py, the [bench] extra), and bfloat16 compute bounded against float32."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from deepmel_jax.nets.model import DeepMEL, init_params

TINY = dict(conv_features=(4, 6, 8, 8, 5), fc_features=(16, 12))

# (H, W) after each layer, by hand: conv1 11x11/4 pad 2: floor((H + 4 - 11) / 4) + 1; pool 3x3/2 VALID:
# floor((H - 3) / 2) + 1; conv2 5x5 pad 2 and conv3-5 3x3 pad 1 keep the size.
#   384: 377/4 -> 94 + 1 = 95; pool 92/2 + 1 = 47; conv2 47; pool 44/2 + 1 = 23; conv3-5 23
#   512: 505/4 -> 126 + 1 = 127; pool 124/2 + 1 = 63; conv2 63; pool 60/2 + 1 = 31; conv3-5 31
#   96: 89/4 -> 22 + 1 = 23; pool 20/2 + 1 = 11; conv2 11; pool 8/2 + 1 = 5; conv3-5 5
#   128: 121/4 -> 30 + 1 = 31; pool 28/2 + 1 = 15; conv2 15; pool 12/2 + 1 = 7; conv3-5 7
MAP_SIZES = {
    (384, 512): {"conv1": (95, 127), "conv2": (47, 63), "conv3": (23, 31), "conv4": (23, 31), "conv5": (23, 31)},
    (96, 128): {"conv1": (23, 31), "conv2": (11, 15), "conv3": (5, 7), "conv4": (5, 7), "conv5": (5, 7)},
}


@pytest.mark.parametrize("hw", sorted(MAP_SIZES), ids=lambda hw: f"{hw[1]}x{hw[0]}")
def test_each_layer_s_map_size_at_the_paper_and_default_sizes(hw):
    model = DeepMEL()  # the paper's widths; shapes only, nothing runs
    h, w = hw
    params = jax.eval_shape(lambda k: init_params(model, k, h, w), jax.random.key(0))
    _, inter = jax.eval_shape(
        lambda p, x: model.apply(p, x, capture_intermediates=True, mutable=["intermediates"]),
        params,
        jax.ShapeDtypeStruct((2, h, w, 12), jnp.uint8),
    )
    widths = dict(zip(("conv1", "conv2", "conv3", "conv4", "conv5"), model.conv_features))
    for name, size in MAP_SIZES[hw].items():
        assert inter["intermediates"][name]["__call__"][0].shape == (2, *size, widths[name]), name
    # the pyramid (5, 3, 2, 1) on conv5's 256 channels feeds fc1, whatever the image size
    assert inter["intermediates"]["fc1"]["__call__"][0].shape == (2, 4096)
    assert params["params"]["fc1"]["kernel"].shape == (256 * (25 + 9 + 4 + 1), 4096)


@pytest.fixture(scope="module")
def tiny():
    """(model, params, images uint8 [3, 96, 128, 12], jitted float32 apply's outputs)."""
    model = DeepMEL(**TINY)
    params = init_params(model, jax.random.key(0), 96, 128)
    images = np.random.default_rng(1).integers(0, 256, (3, 96, 128, 12), dtype=np.uint8)
    return model, params, images, np.asarray(jax.jit(model.apply)(params, images))


def test_outputs_equal_the_pytorch_twin_s(tiny):
    torch = pytest.importorskip(
        "torch", reason="the [bench] extra is not installed (DEEPMEL_EXTRAS=test,bench bin/setup)"
    )
    from deepmel_jax.benchmarks.torch_deepmel import from_flax

    model, params, images, ref = tiny
    net = from_flax(model, params).eval()
    with torch.no_grad():
        got = net(torch.from_numpy(images)).numpy()
    assert np.abs(ref).max() > 1e-3  # a network that outputs zeros would match anything
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-5 * np.abs(ref).max())


def test_bfloat16_compute_is_within_its_rounding_and_is_not_float32(tiny):
    model, params, images, ref = tiny
    got = np.asarray(jax.jit(DeepMEL(**TINY, dtype="bfloat16").apply)(params, images))
    scale = np.abs(ref).max()
    err = np.abs(got - ref).max()
    # bf16 keeps 8 mantissa bits (~0.4 % per rounding) through 7 layers: a few % of the output's scale at most; and
    # at least some rounding, or the dtype was ignored.
    assert err <= 0.05 * scale, (err, scale)
    assert err >= 1e-4 * scale, (err, scale)
