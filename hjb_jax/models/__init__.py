"""Critic + actor models. Each gives ``value``, ``grad_value`` (by ``jax.grad``) and ``policy``."""

from hjb_jax.models.gp import GPModel, disc_base_points
from hjb_jax.models.mlp import MLPModel

__all__ = ["GPModel", "MLPModel", "disc_base_points"]
