"""The optimizer every trainer uses (the networks', train.py, and the refinement's, refine.py): Adam on a learning
rate schedule from train.learning_rate, lr_schedule, warmup_steps and max_steps, with optional clipping.
"""

from __future__ import annotations

import optax

from ..config import Config


def make_schedule(cfg: Config) -> optax.Schedule:
    """Learning rate per step: constant (the paper) or warm-up + cosine decay to 0 at train.max_steps."""
    t = cfg.train
    if t.lr_schedule == "cosine":
        return optax.warmup_cosine_decay_schedule(
            0.0, t.learning_rate, t.warmup_steps, max(t.max_steps, t.warmup_steps + 1)
        )
    if t.warmup_steps == 0:
        return optax.constant_schedule(t.learning_rate)
    return optax.join_schedules(
        [optax.linear_schedule(0.0, t.learning_rate, t.warmup_steps), optax.constant_schedule(t.learning_rate)],
        [t.warmup_steps],
    )


def make_optimizer(cfg: Config) -> optax.GradientTransformation:
    """Adam (the paper's optimizer) on make_schedule's learning rate, with optional global-norm clipping."""
    adam = optax.adam(make_schedule(cfg))
    clip = cfg.train.grad_clip_norm
    return optax.chain(optax.clip_by_global_norm(clip), adam) if clip > 0 else adam
