"""The shipped TOML configs: installed as the package deepmel_jax.configs, read by name by deepmel_jax.config."""
