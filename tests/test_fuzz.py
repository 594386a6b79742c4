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
    primitives), 100 steps: no step with a NaN/inf in u or ComposeInfo, never |u| > u_max, the
    CBF condition holds at every feasible step (a theorem for exact V), no collision without an
    infeasible step first, and the agent reaches the goals that are reachable in 100 steps at
    u_max. (1,000 scenes, 12 obstacles, 300 steps: see the README.)"""
    fz = _fuzz_module()
    n, horizon = 50, 100
    m = fz.fuzz(n=n, max_obstacles=5, horizon=horizon, seed=1, chunk=50)
    assert m["nan_steps"] == 0
    assert m["u_bound_violations"] == 0
    assert m["obstacles_max"] >= 3  # the draw really puts obstacles in the scenes
    # Measured (seed 1): 4,658 CBF pairs, 0 violations, 0 infeasible steps, 0 collisions. Exact V
    # makes the first a theorem (Eq. (11) holds at each feasible step, up to cbf_tol); the
    # others are bounds a controller that ignored an obstacle or flipped the sign of Eq. (11)
    # breaks (at 1,000 scenes with 12 obstacles the rates were 1.8% and 1.2%).
    assert m["cbf_pairs"] > 0.9 * n * horizon, m["cbf_pairs"]
    assert m["cbf_violations_feasible"] == 0, m["cbf_violations_feasible"]
    assert m["collisions_all_feasible"] == 0, m["collisions_all_feasible"]
    assert m["collisions"] <= 1 and m["infeasible_rate"] <= 0.02, (m["collisions"], m["infeasible_rate"])
    # Reachable: the goal's 2x2 box lies within horizon * dt * u_max of the start (30 scenes).
    # No scene outside that can succeed at |u| <= u_max; measured 25 of the 30 succeed (the rest
    # detour around obstacles and time out). A goal policy that points the wrong way gets none.
    sc = fz.draw_scenes(n, 5, 1)
    gap = np.linalg.norm(np.maximum(np.abs(sc["goal"] - sc["start"]) - 1.0, 0.0), axis=1)
    reachable = int(np.sum(gap <= horizon * fz.DT * fz.U_MAX))
    assert 0.8 * reachable <= m["successes"] <= reachable, (m["successes"], reachable)
