"""Scenes for the composed navigator (layer 6): the street crossing (``street``), the crowd,
clutter and doorway scenes (``field``), closed-loop
rollouts (``rollout``), their scores (``metrics``) and the step timer (``timing``).

Layer 6: imports ``element`` and ``compose``.
"""

from hjb_jax.scenarios.field import Clutter, Crowd, Doorway, Field, World, field_scene, initial_world
from hjb_jax.scenarios.metrics import cbf_violations, episode_metrics
from hjb_jax.scenarios.rollout import Episode, Noise, advance, oriented, rollout, rollout_batch
from hjb_jax.scenarios.street import (
                                      COLLISION,
                                      RUNNING,
                                      SUCCESS,
                                      Scene,
                                      StreetCrossing,
                                      car_positions,
                                      clearance,
                                      element_specs,
                                      initial_cars,
                                      start_state,
                                      street_scene,
                                      validate_street_crossing,
)
from hjb_jax.scenarios.timing import time_step_us

__all__ = ["COLLISION", "RUNNING", "SUCCESS", "Clutter", "Crowd", "Doorway", "Episode", "Field", "Noise", "Scene",
           "StreetCrossing", "World", "advance", "car_positions", "field_scene", "initial_world", "oriented",
           "cbf_violations", "clearance", "element_specs", "episode_metrics", "initial_cars", "rollout",
           "rollout_batch", "start_state", "street_scene", "time_step_us", "validate_street_crossing"]
