"""deepmel-jax: DeepMEL (multi-experience localization for visual teach & repeat) in JAX/Flax.

`deepmel_jax.load(workdir) -> (model, params, cfg)` and `deepmel_jax.predict(model, params, images) -> [B, 3]`
are the reuse API (deepmel_jax.nets.inference: no optimizer, no trainer). They are resolved on first use (PEP 562) so
that `import deepmel_jax` does not start JAX: the command-line modules set XLA's CPU flags before it loads.
"""

__all__ = ["load", "predict"]


def __getattr__(name):
    if name in __all__:
        from .nets import inference

        return getattr(inference, name)
    raise AttributeError(f"module 'deepmel_jax' has no attribute {name!r}")
