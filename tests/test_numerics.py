"""float32 vs float64: the same tiny GP training run agrees to a stated tolerance (STYLE.md 8).

The run (default static 4x2 rectangle, GP on a 1 m grid, 137 base points, one epoch of
150 x 30 transitions) is done once as is (float32; the critic QP is float64 inside a
scoped x64 in both runs, see ``hjb_jax.learn.rules``) and once with every array of the
environment, model and task cast to float64 under ``jax.enable_x64(True)``. The
exploration randoms are drawn in float32 in both (``hjb_jax.element.env``), so the two runs see
the same transitions and the gap is rounding only.

Measured on the evaluation grid (the 5 m disc outside the element, 0.25 m spacing),
relative to max |V| and max |u*| there: V gap 4.4e-6, u* gap 2.0e-5 (jax 0.9.2, CPU).
Tolerances below: 1e-4 and 5e-4 relative, about 25x headroom over the measured gap.
(Before the float32 draws, the float64 run sampled other transitions and the V gap was
5.6 absolute: sampling noise, not rounding.)
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_jax import config as C
from hjb_jax.learn.rules import Task
from hjb_jax.learn.train import train
from hjb_jax.reference import exact as ref

V_RTOL, U_RTOL = 1e-4, 5e-4


def _setup():
    cfg = C.TrainConfig()
    cfg.model.spacing = 1.0
    cfg.trainer.n_envs, cfg.trainer.n_steps = 150, 30
    cfg.trainer.subsolution.n_positivity, cfg.trainer.subsolution.max_contacts = 300, 500
    C.validate(cfg)
    shape = C.build_shape(cfg.element)
    env = C.build_env(cfg, shape)
    return cfg, shape, env, C.build_model(cfg), C.build_rule(cfg), Task(env.cost, jnp.float32(cfg.discount))


def _run(cfg, env, model, rule, task, grid):
    t = cfg.trainer
    m, hist = train(env, model, rule, task, epochs=1, n_envs=t.n_envs, n_steps=t.n_steps, seed=0, progress=False)
    g = jnp.asarray(grid, m.mu_v.dtype)
    return np.asarray(m.value(g), np.float64), np.asarray(m.policy(g), np.float64), m.mu_v.dtype, hist


@pytest.mark.slow  # 20-35 s on the shared 2-core CPU (two trainer compiles): run with -m slow
def test_float32_and_float64_training_agree():
    cfg, shape, env, model, rule, task = _setup()
    grid = np.asarray(ref.evaluation_grid(shape, cfg.env.eval_radius, spacing=0.25))
    V32, u32, dt32, h32 = _run(cfg, env, model, rule, task, grid)
    f64 = lambda a: a.astype(jnp.float64) if eqx.is_inexact_array(a) else a  # noqa: E731
    with jax.enable_x64(True):
        env64, model64, task64 = jax.tree.map(f64, (env, model, task))
        V64, u64, dt64, h64 = _run(cfg, env64, model64, rule, task64, grid)
    assert dt32 == jnp.float32 and dt64 == jnp.float64  # the second run really is float64
    assert h32["qp_converged"][-1] == 1.0 and h64["qp_converged"][-1] == 1.0
    dV = np.max(np.abs(V32 - V64)) / np.max(np.abs(V64))
    du = np.max(np.abs(u32 - u64)) / np.max(np.abs(u64))
    print(f"\nf32 vs f64 over {grid.shape[0]} points: V gap {dV:.2e}, u* gap {du:.2e} (relative to the max)")
    assert dV <= V_RTOL, dV
    assert du <= U_RTOL, du


def test_policy_cosine_is_a_cosine_for_tiny_huge_and_zero_inputs():
    """``metrics``' policy cosine for rows of 1e-20 (their squares fall below float32's normal
    range, which XLA flushes to zero: the plain quotient gave 1e4 for a degenerate actor), of
    1e30, and of 0: each row's cosine is that of the same direction at unit size, 0 for a zero
    row, and the mean is in [-1, 1]."""
    import jax.numpy as jnp

    from hjb_jax.reference.exact import metrics

    u_ref = jnp.array([[1.0, 0.0], [0.0, 2.0], [3.0, 4.0], [1.0, 1.0], [1.0, 0.0]])
    u = jnp.array([[1e-20, 0.0], [0.0, -5e-21], [3e30, 4e30], [0.0, 0.0], [1e-20, 1e-20]])
    m = metrics(jnp.ones(5), u, jnp.ones(5), u_ref)
    expected = (1.0 - 1.0 + 1.0 + 0.0 + 2**-0.5) / 5
    assert abs(float(m["policy_cosine"]) - expected) <= 1e-6, m
