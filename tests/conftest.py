"""Shared fixtures: small, fast versions of the default tasks (2-core CPU)."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def small_cfg():
    """The default GP with half the default data (20,000 transitions): CI-sized."""
    from hjb_jax import config as C

    def make(**over):
        cfg = C.TrainConfig()
        cfg.trainer.n_envs = 400
        cfg.trainer.n_steps = 50
        cfg.progress = False
        cfg.figures = False
        for k, v in over.items():
            obj = cfg
            *path, last = k.split(".")
            for p in path:
                obj = getattr(obj, p)
            setattr(obj, last, v)
        return cfg

    return make
