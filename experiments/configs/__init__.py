"""Training configs as code: `<kind>.py` defines `get_config(variant)` (variant: tiny, small, paper)
returning an `anybimanual_jax.training.train.ExperimentConfig`; `common.py` holds the shared variants,
`load_config('path.py:variant')` and the typed `--config.key=value` overrides."""
