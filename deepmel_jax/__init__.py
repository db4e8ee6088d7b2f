"""deepmel-jax: DeepMEL (multi-experience localization for visual teach & repeat) in JAX/Flax.

`deepmel_jax.load(workdir) -> (model, params, cfg)` and `deepmel_jax.predict(model, params, images) -> [B, 3]`
are the reuse API; they import JAX lazily so that `import deepmel_jax` stays cheap.
"""

__all__ = ["load", "predict"]


def __getattr__(name):
    if name in ("load", "predict"):
        from . import train

        return getattr(train, name)
    raise AttributeError(f"module 'deepmel_jax' has no attribute {name!r}")
