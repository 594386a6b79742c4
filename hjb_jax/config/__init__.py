"""Run configuration: schema dataclasses, validation, and ``build(cfg)`` (the one place objects are made).

Layer 8: imports every library layer below it (to build objects); Hydra lives in ``hjb_jax.cli``.
The shared number checks and ``ConfigError`` are in ``hjb_jax.checks`` (layer 0).
"""

from hjb_jax.checks import ConfigError
from hjb_jax.config.build import Built, build, build_env, build_model, build_rule, build_shape
from hjb_jax.config.schema import (
                                   CostConfig,
                                   ElementConfig,
                                   EnvConfig,
                                   ModelConfig,
                                   PPOConfig,
                                   TrainConfig,
                                   TrainerConfig,
                                   diff,
                                   from_dict,
                                   set_path,
                                   to_dict,
)
from hjb_jax.config.validate import validate, validate_ppo

__all__ = ["Built", "ConfigError", "CostConfig", "ElementConfig", "EnvConfig", "ModelConfig", "PPOConfig",
           "TrainConfig", "TrainerConfig", "build", "build_env", "build_model", "build_rule", "build_shape",
           "diff", "from_dict", "set_path", "to_dict", "validate", "validate_ppo"]
