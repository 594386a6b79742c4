"""Uncertainty-guided exploration (``env.start=uncertainty``; hjb_jax.learn.guided, issue 16 item 3).

- the start draw prefers large ``sigma_V`` and never prefers a zero or non-finite one;
- the rounds split the episodes exactly, and ``rollout_explore(starts=...)`` starts there;
- the settings are checked, naming the key;
- a small guided ``hjb-train`` run spends exactly the uniform budget, starts its guided episodes
  where its own posterior's ``sigma_V`` is above its pool's mean.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_jax.checks import ConfigError
from hjb_jax.element import env as envlib
from hjb_jax.element.geometry import Rectangle
from hjb_jax.learn.guided import pick_starts, round_sizes


def test_pick_starts_prefers_large_sigma_and_skips_zero_and_nan():
    rng = np.random.default_rng(0)
    cand = jnp.asarray(rng.normal(size=(4000, 2)), jnp.float32)
    score = jnp.asarray(rng.uniform(0.1, 1.0, 4000), jnp.float32)
    score = score.at[:100].set(0.0).at[100:200].set(jnp.nan)
    picked = pick_starts(jax.random.PRNGKey(1), cand, score, 500, 2.0)
    assert picked.shape == (500, 2)
    idx = np.asarray([int(np.flatnonzero(np.all(np.asarray(cand) == p, 1))[0]) for p in np.asarray(picked)])
    assert len(set(idx.tolist())) == 500  # without replacement
    assert np.all(idx >= 200)  # zero and NaN scores lose to every positive one
    s = np.asarray(score)
    valid = s[200:]
    # proportional to s^2: the picked mean of s is that of the s^2-weighted pool, not the pool's own
    assert s[idx].mean() > valid.mean() + 0.1
    uniform = pick_starts(jax.random.PRNGKey(1), cand[200:], score[200:], 500, 0.0)
    assert abs(float(jnp.mean(jnp.abs(uniform))) - float(jnp.mean(jnp.abs(cand[200:])))) < 0.1


def test_round_sizes_split_the_episodes_exactly():
    assert round_sizes(800, 4) == [200, 200, 200, 200]
    assert round_sizes(10, 3) == [4, 3, 3]
    assert sum(round_sizes(8001, 4)) == 8001
    with pytest.raises(ValueError, match="start_rounds"):
        round_sizes(100, 1)
    with pytest.raises(ValueError, match="n_envs"):
        round_sizes(3, 4)


def test_rollout_starts_where_it_is_told():
    env = envlib.EnvParams(Rectangle(2.0, 1.0))
    starts = jnp.asarray([[3.0, 0.0], [-2.5, 1.0], [0.0, -4.0]], jnp.float32)
    tr = envlib.rollout_explore(env, jax.random.PRNGKey(0), 3, 5, starts=starts)
    np.testing.assert_array_equal(np.asarray(tr.x[0]), np.asarray(starts))
    with pytest.raises(ValueError, match="starts must have shape"):
        envlib.rollout_explore(env, jax.random.PRNGKey(0), 3, 5, starts=starts[:2])


@pytest.mark.parametrize("override,match", [
    (["env.start=everywhere"], "env.start must be uniform or uncertainty"),
    (["env.start=uncertainty", "env.start_rounds=1"], "env.start_rounds"),
    (["env.start=uncertainty", "env.start_uniform=1.5"], "env.start_uniform"),
    (["env.start=uncertainty", "env.start_power=-1"], "env.start_power"),
    (["env.start=uncertainty", "trainer.epochs=2"], "one epoch"),
    (["env.start=uncertainty", "model=mlp"], "maximal-subsolution"),
    (["env.start=uncertainty", "robot=unicycle"], "2-D states"),
    (["env.start=uncertainty", "resume=true"], "resume=true"),
])
def test_guided_settings_are_checked(override, match):
    from hjb_jax import config as C
    from hjb_jax.cli.train import train_config

    cfg, _ = train_config(override)
    with pytest.raises(ConfigError, match=match):
        C.validate(cfg)


def test_a_guided_run_spends_the_budget_and_starts_where_sigma_is_large(tmp_path):
    from hjb_jax.cli.train import train_config
    from hjb_jax.runs.pipeline import run

    # the dense GP on a coarse grid: the cheapest posterior to compile (the B-spline's is tested in
    # test_posterior); the rounds do not depend on the basis
    n_envs, n_steps = 200, 50
    cfg, d = train_config(["env.start=uncertainty", "env.start_rounds=2", "env.start_power=8",
                           f"trainer.n_envs={n_envs}", "model=gp", "trainer=default", "model.spacing=1.0",
                           "trainer.posterior.enabled=false", "reference=none", "progress=false", "figures=false"])
    m = run(cfg, tmp_path, resolved=d)
    assert m["env_steps"] == n_envs * n_steps
    rows = [json.loads(line) for line in (tmp_path / "history.jsonl").read_text().splitlines()]
    assert [r["round_env_steps"] for r in rows] == [100 * n_steps, n_envs * n_steps]
    assert rows[0]["round_guided"] == 0 and rows[1]["round_guided"] == 75  # 1 - start_uniform of 100
    # the guided starts sit where the guiding posterior is wider than over their pool
    assert rows[1]["start_sigma"] > 1.2 * rows[1]["pool_sigma"] > 0
    assert m["reference"] == "none" and np.isfinite(m["hjb_residual"])
