"""deepmel-jax: DeepMEL (multi-experience localization for visual teach & repeat) in JAX/Flax.

`deepmel_jax.load(workdir) -> (model, params, cfg)` and `deepmel_jax.predict(model, params, images) -> [B, 3]`
are the reuse API (deepmel_jax.nets.inference: no optimizer, no trainer); `deepmel_jax.Follower(map, vo, loc)`
follows a `deepmel_jax.TeachMap` live, one stereo frame per `step` (deepmel_jax.evaluation.follow). They are
resolved on first use (PEP 562) so that `import deepmel_jax` does not start JAX: the command-line modules set XLA's
CPU flags before it loads.
"""

__all__ = ["Follower", "TeachMap", "load", "predict"]


def __getattr__(name):
    if name in ("load", "predict"):
        from .nets import inference

        return getattr(inference, name)
    if name in ("Follower", "TeachMap"):
        from .evaluation import follow

        return getattr(follow, name)
    raise AttributeError(f"module 'deepmel_jax' has no attribute {name!r}")
