"""A small closed-loop fuzz (experiments/fuzz.py): random scenes, no NaN, |u| <= u_max."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np


def _fuzz_module():
    path = Path(__file__).resolve().parents[1] / "experiments" / "fuzz.py"
    spec = importlib.util.spec_from_file_location("hjb_fuzz", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # equinox (dataclasses) looks the module up
    spec.loader.exec_module(mod)
    return mod


def test_small_fuzz_has_no_nan_and_respects_the_bound():
    """50 random scenes (0..5 obstacles of random size, pose and speed up to 1.2 > u_max, exact
    primitives), 100 steps: no step with a NaN/inf in u or ComposeInfo, never |u| > u_max, and
    the counts add up. (1,000 scenes, 12 obstacles, 300 steps: see the README.)"""
    fz = _fuzz_module()
    m = fz.fuzz(n=50, max_obstacles=5, horizon=100, seed=1, chunk=50)
    assert m["nan_steps"] == 0
    assert m["u_bound_violations"] == 0
    assert m["collisions"] + m["successes"] + m["timeouts"] == 50
    assert m["steps"] > 0 and 0 <= m["infeasible_steps"] <= m["steps"]
    assert m["obstacles_max"] >= 3  # the draw really puts obstacles in the scenes
    assert np.isfinite(m["cbf_violation_rate"])
