"""Critic + actor models (layer 2). ``base`` defines the two interfaces the rest of hjb_jax uses."""

from hjb_jax.models.base import LinearHeads, ValueModel
from hjb_jax.models.gp import GPModel, GPWeights, disc_base_points
from hjb_jax.models.mlp import MLPModel

__all__ = ["GPModel", "GPWeights", "LinearHeads", "MLPModel", "ValueModel", "disc_base_points"]
