"""Shared fixtures: small, fast versions of the default tasks (2-core CPU)."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

import pytest
from hypothesis import settings

# CI runs the property tests on a fixed, derandomised example sequence, so a green run is
# reproducible; HYPOTHESIS_PROFILE=explore draws fresh random examples on every run.
settings.register_profile("ci", derandomize=True, print_blob=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

# hjb_jax's opt-in cache (HJB_JAX_CACHE) stays off: tests that exercise it set it for their own
# subprocess.
os.environ.pop("HJB_JAX_CACHE", None)

# One XLA compilation cache for the whole suite, in a fresh temporary directory: the controller
# makes it before the xdist workers start, and they and every CLI subprocess inherit it, so a
# program that several tests compile (a CI-sized fit, the composer step, the evaluation) compiles
# once. Measured on a tiny `hjb-train` on one core: 88 s cold, 23 s with its programs cached; but
# most of the suite's ~180 programs are distinct, so the suite as a whole gains little. It starts
# empty on every run and is removed at exit. A test that counts compilations turns it off for
# itself (the `no_compilation_cache` fixture).
_OWNER = "_HJB_JAX_TEST_XLA_CACHE_OWNER"
if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="hjb_jax-tests-xla-")
    os.environ[_OWNER] = str(os.getpid())
if os.environ.get(_OWNER) == str(os.getpid()):
    atexit.register(shutil.rmtree, os.environ["JAX_COMPILATION_CACHE_DIR"], True)
# Loading a cached CPU program logs an XLA line about tuning flags on stderr (not an error), which
# the one-line error tests would read.
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")


@pytest.fixture
def no_compilation_cache():
    """The persistent compilation cache off for one test (it counts what compiles)."""
    import jax

    jax.config.update("jax_enable_compilation_cache", False)
    try:
        yield
    finally:
        jax.config.update("jax_enable_compilation_cache", True)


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
