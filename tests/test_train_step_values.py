"""The train step's numbers recomputed outside it: its logged loss is 0.5 (xi - xi_hat)^T W (xi - xi_hat) in numpy
over the unmasked rows for the W it is given (not the default), and its update is Adam on the gradient of that
loss written out independently, and its logged grad_norm that gradient's global norm; dropout off, so the forward
pass is model.apply's."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from deepmel_jax.config import load_config
from deepmel_jax.training.train import create_model, create_train_state, make_train_step

W = (2.0, 5.0, 0.5)  # neither the paper's (1, 1, 10) nor the default recipe's


def test_the_step_s_logged_loss_grad_norm_and_update_use_the_given_weights():
    cfg = load_config("tiny", ["model.dropout_rate=0.0", f"train.loss_weights={list(W)}"])
    model = create_model(cfg)
    state = create_train_state(cfg, model)
    rng = np.random.default_rng(0)
    b = 4
    batch = {
        "images": rng.integers(0, 256, (b, cfg.data.image_height, cfg.data.image_width, 12), dtype=np.uint8),
        "labels": rng.normal(0, [0.1, 0.2, 0.05], (b, 3)).astype(np.float32),
        "mask": np.array([True, True, False, True]),
    }  # the padded row must not count
    pred = np.asarray(jax.jit(model.apply)(state.params, batch["images"]), np.float64)
    d = pred - batch["labels"]
    want = np.mean((0.5 * (d * d) @ np.array(W))[batch["mask"]])
    params0 = state.params
    new_state, logged = jax.jit(make_train_step(W))(state, batch)
    np.testing.assert_allclose(float(logged["loss"]), want, rtol=1e-5)

    def loss(params):  # the same loss, written without deepmel_jax.nets.loss
        e = model.apply(params, batch["images"]) - batch["labels"]
        per_row = 0.5 * (e * e) @ jnp.asarray(W)
        return jnp.sum(jnp.where(batch["mask"], per_row, 0.0)) / batch["mask"].sum()

    tx = state.tx  # Adam's first step from a fresh state, as the step's

    @jax.jit
    def grads_and_updates(p):
        g = jax.grad(loss)(p)
        return g, tx.update(g, tx.init(p), p)[0]

    grads, updates = grads_and_updates(params0)
    norm = np.sqrt(sum(np.sum(np.square(np.asarray(g, np.float64))) for g in jax.tree_util.tree_leaves(grads)))
    np.testing.assert_allclose(float(logged["grad_norm"]), norm, rtol=1e-4)  # of the gradient, not the update
    for got, ref, p0 in zip(
        jax.tree_util.tree_leaves(new_state.params),
        jax.tree_util.tree_leaves(updates),
        jax.tree_util.tree_leaves(params0),
    ):
        np.testing.assert_allclose(np.asarray(got) - np.asarray(p0), np.asarray(ref), rtol=1e-3, atol=1e-7)
