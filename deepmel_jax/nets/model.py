"""The DeepMEL network: AlexNet's conv stack, spatial pyramid pooling and AlexNet's FC head, regressing (x, y, theta).

A pure Flax Linen module (params pytree only, no batch statistics); it knows nothing about data, losses or training.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from ..config import ModelConfig, check_section


def adaptive_bin_edges(size: int, n: int) -> list[tuple[int, int]]:
    """PyTorch AdaptiveMaxPool2d's bins along one axis: [floor(i*size/n), ceil((i+1)*size/n)) for i < n."""
    return [((i * size) // n, -((-(i + 1) * size) // n)) for i in range(n)]


def spatial_pyramid_pool(x: jax.Array, levels: Sequence[int] = (5, 3, 2, 1)) -> jax.Array:
    """Max-pool [B, H, W, C] into an n x n grid per level; concatenate to [B, C * sum(n*n)].

    Bin edges are PyTorch AdaptiveMaxPool2d's, so bins may overlap and any H, W >= max(levels) works; all edges are
    Python ints, so shapes are static at trace time. Features are ordered level by level, each [n, n, C] row-major.
    """
    b, h, w, c = x.shape
    if h < max(levels) or w < max(levels):
        raise ValueError(
            f"spatial_pyramid_pool: feature map {h}x{w} is smaller than the finest level {max(levels)}; "
            "use a larger input image"
        )
    out = []
    for n in levels:
        # Separable: max over each row band, then over each column band of the banded rows (2n slices, not n*n).
        rows = jnp.stack([x[:, r0:r1].max(axis=1) for r0, r1 in adaptive_bin_edges(h, n)], axis=1)  # [B, n, W, C]
        grid = jnp.stack([rows[:, :, c0:c1].max(axis=2) for c0, c1 in adaptive_bin_edges(w, n)], axis=2)  # [B,n,n,C]
        out.append(grid.reshape(b, n * n * c))
    return jnp.concatenate(out, axis=-1)


def local_response_norm(
    x: jax.Array, size: int = 5, alpha: float = 1e-4, beta: float = 0.75, k: float = 2.0
) -> jax.Array:
    """AlexNet's cross-channel LRN (as torch.nn.LocalResponseNorm): x / (k + alpha/size * sum_window x^2)^beta."""
    dtype, x = x.dtype, x.astype(jnp.float32)  # the window sum and the power in float32 whatever the compute dtype
    sq = jnp.square(x)
    pad = [(0, 0)] * (x.ndim - 1) + [(size // 2, (size - 1) // 2)]
    window = jax.lax.reduce_window(
        jnp.pad(sq, pad), 0.0, jax.lax.add, (1,) * (x.ndim - 1) + (size,), (1,) * x.ndim, "VALID"
    )
    return (x / jnp.power(k + (alpha / size) * window, beta)).astype(dtype)


def local_correlation(a: jax.Array, b: jax.Array, max_disp: int) -> jax.Array:
    """[B, H, W, (2d+1)^2]: the channel mean of a[y, x] * b[y + dy, x + dx] for every |dy|, |dx| <= d (b zero outside
    its map), displacements row-major from (-d, -d): FlowNetC's correlation layer with a 1x1 patch."""
    d = max_disp
    h, w = a.shape[1], a.shape[2]
    bp = jnp.pad(b, ((0, 0), (d, d), (d, d), (0, 0)))
    return jnp.stack(
        [jnp.mean(a * bp[:, dy : dy + h, dx : dx + w], axis=-1) for dy in range(2 * d + 1) for dx in range(2 * d + 1)],
        axis=-1,
    )


def _max_pool(x: jax.Array, window: int, stride: int) -> jax.Array:
    return nn.max_pool(x, window_shape=(window, window), strides=(stride, stride), padding="VALID")


@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 2))
def max_pool_fast_grad(x: jax.Array, window: int = 3, stride: int = 2) -> jax.Array:
    """nn.max_pool (square window, VALID, NHWC) with the same values and a gradient XLA's CPU backend runs fast.

    JAX differentiates max pooling through select-and-scatter, which XLA's CPU backend lowers to an argmax
    reduce-window plus a scatter (~10x the forward's time). Here an output's gradient goes to the first input
    (row-major in its window) that equals the max, as select-and-scatter does, so the result is the same up to the
    order in which overlapping windows are summed; it is built at the output's resolution, one stride-phase plane
    of the input at a time, and the planes interleave into the input's gradient.
    """
    return _max_pool(x, window, stride)


def _max_pool_fwd(x, window, stride):
    y = _max_pool(x, window, stride)
    return y, (x, y)


def _max_pool_bwd(window, stride, res, g):
    x, y = res
    b, h, w, c = x.shape
    oh, ow = y.shape[1], y.shape[2]
    hs, ws = -(-h // stride), -(-w // stride)  # rows and columns of each stride-phase plane of dx
    if hs - oh < (window - 1) // stride or ws - ow < (window - 1) // stride:
        raise ValueError(f"max_pool_fast_grad: window {window} > 2 x stride {stride} is not supported")
    zero = jnp.zeros((), g.dtype)
    # hit[di][dj]: where the window's max is its (di, dj) input, first in row-major order (as select-and-scatter)
    taken = jnp.zeros(y.shape, bool)
    part = {}
    for di in range(window):
        for dj in range(window):
            xs = jax.lax.slice(
                x,
                (0, di, dj, 0),
                (b, di + stride * (oh - 1) + 1, dj + stride * (ow - 1) + 1, c),
                (1, stride, stride, 1),
            )
            hit = (xs == y) & ~taken
            taken = taken | hit
            part[di, dj] = jnp.where(hit, g, zero)
    # dx[s*m + ph, s*n + pw] sums the parts with di = ph + s*qi, dj = pw + s*qj from output (m - qi, n - qj): each
    # phase plane is a sum of shifted output-sized arrays, and the planes interleave into dx (no scatter, and no
    # full-size array per window offset).
    planes = []
    for ph in range(stride):
        row = []
        for pw in range(stride):
            acc = jnp.zeros((b, hs, ws, c), g.dtype)
            for di in range(ph, window, stride):
                for dj in range(pw, window, stride):
                    qi, qj = (di - ph) // stride, (dj - pw) // stride
                    acc = acc + jnp.pad(part[di, dj], ((0, 0), (qi, hs - oh - qi), (qj, ws - ow - qj), (0, 0)))
            row.append(acc)
        planes.append(jnp.stack(row, axis=3))  # [B, hs, ws, s(pw), C]
    dx = jnp.stack(planes, axis=2).reshape(b, hs * stride, ws * stride, c)  # [B, hs, s(ph), ws, s(pw), C]
    return (dx[:, :h, :w],)


max_pool_fast_grad.defvjp(_max_pool_fwd, _max_pool_bwd)


def normalize_images(x: jax.Array) -> jax.Array:
    """uint8 [0, 255] -> float32 [-0.5, 0.5]; float input is taken as already normalised."""
    if jnp.issubdtype(x.dtype, jnp.integer):
        return x.astype(jnp.float32) * (1.0 / 255.0) - 0.5
    return x.astype(jnp.float32)


@jax.custom_vjp
def _matmul(x: jax.Array, w: jax.Array) -> jax.Array:
    return x @ w


def _matmul_fwd(x, w):
    return x @ w, (x, w)


def _matmul_bwd(res, g):
    x, w = res
    # dx = g @ w.T, written as (w @ g.T).T with barriers that keep XLA from folding the transposes back: with the
    # YNN fusions off (deepmel_jax.xla), XLA's CPU dot runs the [B, N] x [K, N]^T form much slower than this
    # [K, N] x [N, B] one (docs/experiments.md, 2026-12-14, the Dense input gradient). Same products, same sums.
    dx = jax.lax.optimization_barrier(w @ jax.lax.optimization_barrier(g.T)).T
    return dx, x.T @ g


_matmul.defvjp(_matmul_fwd, _matmul_bwd)


def dense_dot_general(x, w, dimension_numbers, precision=None, preferred_element_type=None):
    """lax.dot_general for nn.Dense's [..., K] x [K, N] with a CPU-fast gradient (_matmul_bwd); same values."""
    (lc, rc), (lb, rb) = dimension_numbers
    if tuple(lc) != (x.ndim - 1,) or tuple(rc) != (0,) or lb or rb or x.ndim != 2 or preferred_element_type:
        return jax.lax.dot_general(
            x, w, dimension_numbers, precision=precision, preferred_element_type=preferred_element_type
        )
    return _matmul(x, w)


class SpaceToDepthConv(nn.Module):
    """AlexNet's conv1 (k x k, stride s, zero padding p) computed as a ceil(k/s)-square stride-1 conv over s*s*C
    channels: the same result (float rounding aside) with the same `kernel` [k, k, C, F] and `bias` [F] params as
    nn.Conv, so checkpoints and the architecture are unchanged.

    A stride-4 11x11 conv over 12 channels keeps a CPU's vector units a quarter busy (12 input channels, strided
    reads); the rearranged 3x3 conv over 192 channels is a dense GEMM. The kernel is zero-padded to 12x12.
    """

    features: int
    kernel_size: int = 11
    stride: int = 4
    padding: int = 2
    dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        k, s, p, dt = self.kernel_size, self.stride, self.padding, jnp.dtype(self.dtype)
        b, h, w, c = x.shape
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (k, k, c, self.features), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
        kb = -(-k // s)  # kernel side in blocks
        oh, ow = (h + 2 * p - k) // s + 1, (w + 2 * p - k) // s + 1
        # Zero-pad the input so that (oh - 1 + kb) blocks of s rows cover it (the original padding p included).
        hb, wb = oh - 1 + kb, ow - 1 + kb
        x = jnp.pad(x.astype(dt), ((0, 0), (p, max(0, hb * s - h - p)), (p, max(0, wb * s - w - p)), (0, 0)))
        x = x[:, : hb * s, : wb * s]
        x = x.reshape(b, hb, s, wb, s, c).transpose(0, 1, 3, 2, 4, 5).reshape(b, hb, wb, s * s * c)
        kp = jnp.pad(kernel, ((0, kb * s - k), (0, kb * s - k), (0, 0), (0, 0)))
        kp = kp.reshape(kb, s, kb, s, c, self.features).transpose(0, 2, 1, 3, 4, 5).reshape(kb, kb, s * s * c, -1)
        y = jax.lax.conv_general_dilated(x, kp.astype(dt), (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))
        return y + bias.astype(dt)


_SCHEMA = ModelConfig()  # the [model] section's defaults: the paper's network


class DeepMEL(nn.Module):
    """AlexNet conv1-5 (+ optional LRN) -> SPP -> FC, FC (ReLU, dropout) -> Dense(3) = (x_m, y_m, theta_rad).

    Input [B, H, W, 12]: source left/right RGB then target left/right RGB, uint8 (normalised here) or float.
    Defaults are the paper's network: 61,543,907 parameters at 512x384.
    """

    # Every option of the [model] config section, under its name and with its default (the paper's network):
    # config.ModelConfig documents them, model_from_config maps one onto the other.
    conv_features: Sequence[int] = tuple(_SCHEMA.conv_features)
    fc_features: Sequence[int] = tuple(_SCHEMA.fc_features)
    spp_levels: Sequence[int] = tuple(_SCHEMA.spp_levels)
    dropout_rate: float = _SCHEMA.dropout_rate
    use_lrn: bool = _SCHEMA.use_lrn
    dtype: str = _SCHEMA.dtype  # "bfloat16": AMX/tensor-core matmuls; parameters stay float32
    # The Dense layers' input gradient as (W g^T)^T (dense_dot_general): faster on the CPU at 512x384, same values
    # on one device; off by default because it grows tests/test_train.py's 1-vs-2-device parameter difference.
    fast_dense_grad: bool = _SCHEMA.fast_dense_grad
    # "early" (the paper): conv1 sees all 12 channels at once. "correlation": conv1-conv2 run, with shared weights,
    # on each stereo pair (6 channels) apart; the local correlation of the two conv2 maps (displacements up to
    # corr_max_disp conv2 cells each way) and both conv2 maps feed conv3. "hybrid": both, the pairs' lower layers
    # (pair_conv1-2) beside the early-fusion ones (conv1-2), all four maps into conv3. Same widths, SPP and head.
    fusion: str = _SCHEMA.fusion
    corr_max_disp: int = _SCHEMA.corr_max_disp
    # "log_var": Dense(3) on the last hidden features with their gradient stopped, the log-variance of each DOF's
    # error (x m^2, y m^2, theta rad^2). The pose head, and every other parameter, trains as without it (its
    # gradient reaches only log_var's own kernel and bias), and __call__ still returns the pose alone unless
    # with_variance: (pose [B, 3], log_var [B, 3]).
    variance_head: bool = _SCHEMA.variance_head
    conv1_space_to_depth: bool = False  # not a config option: conv1 as SpaceToDepthConv (same params and result)

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False, with_variance: bool = False):
        if len(self.conv_features) != 5:
            raise ValueError(f"DeepMEL: conv_features needs 5 widths (AlexNet), got {list(self.conv_features)}")
        dt = jnp.dtype(self.dtype)
        x = normalize_images(x).astype(dt)
        c1, c2, c3, c4, c5 = self.conv_features
        Conv = functools.partial(nn.Conv, dtype=dt)

        # torchvision AlexNet's geometry: conv1 11x11/4 pad 2, conv2 5x5 pad 2, conv3-5 3x3 pad 1, pools 3x3/2.
        def lower_convs(prefix: str, space_to_depth: bool = False):  # conv1 and conv2 under one name prefix
            if space_to_depth:
                first = SpaceToDepthConv(c1, 11, 4, 2, dtype=self.dtype, name=f"{prefix}conv1")
            else:
                first = Conv(c1, (11, 11), strides=(4, 4), padding=((2, 2), (2, 2)), name=f"{prefix}conv1")
            return first, Conv(c2, (5, 5), padding=((2, 2), (2, 2)), name=f"{prefix}conv2")

        conv1, conv2 = lower_convs("", self.conv1_space_to_depth)
        # Training differentiates the pools; max_pool_fast_grad has the same values. Inference and export keep
        # nn.max_pool (deploy.export writes it as ONNX MaxPool).
        pool = max_pool_fast_grad if train else _max_pool

        def lower(x, first=conv1, second=conv2):  # conv1, pool, conv2 (LRN after each conv when use_lrn)
            x = nn.relu(first(x))
            if self.use_lrn:
                x = local_response_norm(x)
            x = pool(x, 3, 2)
            x = nn.relu(second(x))
            return local_response_norm(x) if self.use_lrn else x

        if self.fusion in ("correlation", "hybrid"):
            # hybrid: the pairs get lower layers of their own, beside the early-fusion ones
            pair = lower_convs("pair_") if self.fusion == "hybrid" else (conv1, conv2)
            src, tgt = lower(x[..., :6], *pair), lower(x[..., 6:], *pair)  # one set of weights, each pair apart
            parts = [local_correlation(src, tgt, self.corr_max_disp), src, tgt]
            x = jnp.concatenate(parts + ([lower(x)] if self.fusion == "hybrid" else []), axis=-1)
        else:
            x = lower(x)
        x = pool(x, 3, 2)
        x = nn.relu(Conv(c3, (3, 3), padding=((1, 1), (1, 1)), name="conv3")(x))
        x = nn.relu(Conv(c4, (3, 3), padding=((1, 1), (1, 1)), name="conv4")(x))
        x = nn.relu(Conv(c5, (3, 3), padding=((1, 1), (1, 1)), name="conv5")(x))
        # No pool after conv5: the pyramid replaces it and fixes the FC input size for any image size.
        x = spatial_pyramid_pool(x, tuple(self.spp_levels))
        for i, width in enumerate(self.fc_features):
            dot = dense_dot_general if self.fast_dense_grad else jax.lax.dot_general
            x = nn.relu(nn.Dense(width, dtype=dt, dot_general=dot, name=f"fc{i + 1}")(x))
            x = nn.Dropout(self.dropout_rate, deterministic=not train)(x)
        # The pose head runs in float32 whatever the compute dtype: 3 outputs, and the loss needs the precision.
        x = x.astype(jnp.float32)
        pose = nn.Dense(3, name="pose")(x)
        if not self.variance_head:
            if with_variance:
                raise ValueError("DeepMEL: with_variance needs variance_head=True (model.variance_head)")
            return pose
        log_var = nn.Dense(3, name="log_var")(jax.lax.stop_gradient(x))
        return (pose, log_var) if with_variance else pose


def model_from_config(model_cfg: ModelConfig) -> DeepMEL:
    """The module a config's [model] section describes: each option passed under its own name."""
    check_section("model", model_cfg)
    options = {f.name: getattr(model_cfg, f.name) for f in dataclasses.fields(model_cfg)}
    return DeepMEL(**{k: tuple(v) if isinstance(v, list) else v for k, v in options.items()})


def num_spp_features(model: DeepMEL) -> int:
    """Width of the SPP output, i.e. the first FC layer's input."""
    return int(model.conv_features[-1]) * sum(n * n for n in model.spp_levels)


def count_params(params) -> int:
    return int(sum(p.size for p in jax.tree_util.tree_leaves(params)))


def init_params(model: DeepMEL, key: jax.Array, image_height: int, image_width: int):
    """Parameters for [*, image_height, image_width, 12] inputs: the pytree `{"params": ...}`."""
    # Jitted: eager init would compile every layer's ops one by one (seconds at tiny widths).
    x = jnp.zeros((1, image_height, image_width, 12), jnp.uint8)
    return jax.jit(lambda k: model.init(k, x, train=False))(key)
