"""Run configuration: schema dataclasses, shared checks, validation, and ``build(cfg)``.

Layer 8: imports every library layer below it (to build objects); Hydra lives in ``hjb_jax.cli``.
"""

from hjb_jax.config.schema import ConfigError, TrainConfig

__all__ = ["ConfigError", "TrainConfig"]
