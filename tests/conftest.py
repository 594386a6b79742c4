"""Shared fixtures: small, fast versions of the default tasks (2-core CPU)."""

from __future__ import annotations

import os

import pytest
from hypothesis import settings

# CI runs the property tests on a fixed, derandomised example sequence, so a green run is
# reproducible; HYPOTHESIS_PROFILE=explore draws fresh random examples on every run.
settings.register_profile("ci", derandomize=True, print_blob=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

# The opt-in compilation cache stays off in tests unless a test turns it on for its subprocess.
os.environ.pop("HJB_JAX_CACHE", None)

# The suite compiles some 180 distinct small programs, and XLA's compile is most of its time. A
# lighter LLVM optimisation changes how those programs are compiled, not what they compute (no
# fast-math either way). Measured 2026-12-24 (-n 2): the full suite took 12 min 15 s with it
# against 14 min 4 s without (the same tree less 4 tests); the run-time-heavy tests (the tiny
# robot runs) lose a little, the compile-bound ones gain. Level 0 is no faster (2026-12-25: 899 s
# against 887 s for the whole suite) and five tests of test_reference fail under it: two get NaN
# gradients of the jitted semi-analytic reference (eager and level 1 give finite ones), three a
# lower agreement with the closed form. Subprocesses inherit it; a user's own
# XLA_FLAGS win. Read when the backend starts, so it must be set before any test computes.
os.environ.setdefault("XLA_FLAGS", "--xla_backend_optimization_level=1 --xla_llvm_disable_expensive_passes=true")


@pytest.fixture(scope="session")
def small_cfg():
    """The default GP with half the default data (20,000 transitions): CI-sized, without the
    posterior (tests/test_posterior.py trains its own with one)."""
    from hjb_jax import config as C

    def make(**over):
        cfg = C.TrainConfig()
        cfg.trainer.n_envs = 400
        cfg.trainer.n_steps = 50
        cfg.progress = False
        cfg.figures = False
        cfg.trainer.posterior.enabled = False
        for k, v in over.items():
            C.set_path(cfg, k, v)
        return cfg

    return make
