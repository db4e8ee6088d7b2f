"""deploy.export's ONNX graph, layer by layer: every conv and dense output of the graph (ONNX Runtime, float32)
equals the Flax module's own (`capture_intermediates`) for the paper's early fusion and for the hybrid fusion with
LRN (which holds the siamese pairs, their correlation and the early-fusion convs); the pose equals model.apply."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from deepmel_jax.deploy.export import onnx_graph
from deepmel_jax.nets.model import DeepMEL, init_params

ort = pytest.importorskip(
    "onnxruntime", reason="the [deploy] extra is not installed (DEEPMEL_EXTRAS=test,deploy bin/setup)"
)

H, W, B = 96, 128, 2


@pytest.mark.parametrize(
    "kw", [dict(), dict(fusion="hybrid", use_lrn=True, corr_max_disp=2)], ids=["early", "hybrid-lrn"]
)
def test_every_layer_of_the_onnx_graph_equals_the_flax_layer(kw):
    model = DeepMEL(conv_features=(4, 6, 8, 8, 5), fc_features=(16, 12), **kw)
    params = init_params(model, jax.random.key(0), H, W)
    if model.use_lrn:  # conv1 outputs of ~50, so that LRN (alpha 1e-4) changes them by far more than float rounding
        params = jax.tree_util.tree_map_with_path(
            lambda path, v: v * 50.0 if "conv1" in jax.tree_util.keystr(path) else v, params
        )
    images = np.random.default_rng(0).integers(0, 256, (B, H, W, 12), dtype=np.uint8)
    pose, inter = jax.jit(lambda p, x: model.apply(p, x, capture_intermediates=True, mutable=["intermediates"]))(
        params, images
    )
    proto, taps = onnx_graph(model, params, B, H, W, taps=True)
    outs = ort.InferenceSession(proto.SerializeToString(), providers=["CPUExecutionProvider"]).run(
        None, {"images": images}
    )
    np.testing.assert_allclose(outs[0], np.asarray(pose), rtol=1e-4, atol=1e-6)
    calls: dict[str, int] = {}
    for (name, _), got in zip(taps, outs[1:]):
        k = calls[name] = calls.get(name, -1) + 1  # a shared layer (correlation's pairs) is called twice
        want = np.asarray(inter["intermediates"][name]["__call__"][k])
        got = got.transpose(0, 2, 3, 1) if got.ndim == 4 else got  # NCHW -> NHWC
        assert got.shape == want.shape, name
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5 * np.abs(want).max(), err_msg=f"{name} call {k}")
    # every layer with parameters is in the graph, once per call
    assert sorted(calls) == sorted(params["params"])
    assert all(len(inter["intermediates"][n]["__call__"]) == c + 1 for n, c in calls.items())
