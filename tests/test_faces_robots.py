"""The RL faces for every robot (issue 15, item 6): gymnasium ``hjb_jax/Element-v0`` and the brax env
take ``robot=...``; the observation is the robot's relative state (the unicycle's heading as
``(cos, sin)``), the action its input in the R-ball, the reward minus ``dt`` times the R-weighted
running cost; ``trainer=ppo`` trains any robot into a ``PPOModel`` that takes (N, d) states."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_jax import config as C
from hjb_jax.element import env as envlib

ROBOTS = {"single_integrator": (2, 2), "unicycle": (3, 4), "double_integrator": (4, 4)}  # (d, observation size)


def _gym(robot, **kw):
    import gymnasium

    import hjb_jax  # noqa: F401  (registers the id)

    return gymnasium.make("hjb_jax/Element-v0", robot=robot, **kw).unwrapped


@pytest.mark.parametrize("robot", ROBOTS)
def test_check_env_passes_and_steps_follow_the_element_env(robot):
    """check_env passes; each gym step is one element-env step of the mapped input: the state, the
    observation of it, the R-weighted cost as reward, contact / leaving the domain as termination."""
    from gymnasium.utils.env_checker import check_env

    d, k = ROBOTS[robot]
    e = _gym(robot, near_fraction=0.5, max_steps=20)
    check_env(e, skip_render_check=True)
    assert e.observation_space.shape == (k,) and e.action_space.shape == (2,)
    p = e.params
    assert p.robot.name == robot and p.state_dim == d
    step = jax.jit(envlib.step)
    rng = np.random.default_rng(0)
    # crafted starts: one that touches the rectangle's right side, one that leaves the disc
    rest = {"single_integrator": ([], []), "unicycle": ([np.pi - 0.01], [0.0]),
            "double_integrator": ([-1.0, 0.0], [1.0, 0.0])}[robot]
    toward = {"single_integrator": [-1.0, 0.0], "unicycle": [1.0, 0.0], "double_integrator": [-1.0, 0.0]}[robot]
    crafted = [(np.r_[2.03, 0.2, rest[0]], toward), (np.r_[5.45, 0.0, rest[1]], [-t for t in toward])]
    seen = {"contact": 0, "left": 0}
    for i in range(40 + len(crafted)):
        o, info = e.reset(seed=i)
        x = info["state"]
        assert o.shape == (k,) and x.shape == (d,) and e.observation_space.contains(o)
        np.testing.assert_allclose(o[:2], x[:2])
        if robot == "unicycle":
            np.testing.assert_allclose(o[2:], [np.cos(x[2]), np.sin(x[2])], atol=1e-6)
        a = rng.uniform(-1, 1, 2).astype(np.float32)
        if i >= 40:
            x, a = crafted[i - 40][0].astype(np.float32), np.asarray(crafted[i - 40][1], np.float32)
            if robot == "unicycle" and i == 41:
                a = -a  # heading 0: forward is +x
            e._x = jnp.asarray(x)
        o, r, terminated, truncated, info = e.step(a)
        w = np.asarray(a) * min(1.0, 1.0 / max(np.linalg.norm(a), 1e-12))  # u_max = 1
        u = w / np.sqrt(np.diag(np.asarray(p.robot.R)))  # R diagonal: u^T R u = |w|^2
        assert float(u @ np.asarray(p.robot.R) @ u) <= 1.0 + 1e-5
        nxt, tr = step(p, envlib.EnvState(x=jnp.asarray(x), t=jnp.int32(0), key=jax.random.PRNGKey(0)),
                       jnp.asarray(u, jnp.float32))
        np.testing.assert_allclose(info["state"], nxt.x, atol=2e-5)
        assert info["cost"] == pytest.approx(0.5 * float(u @ np.asarray(p.cost.R) @ u) + 0.5, rel=1e-4)
        pen = e.exit_penalty if info["left"] else 0.0
        assert r == pytest.approx(-0.1 * info["cost"] - pen, rel=1e-4, abs=1e-6)
        assert terminated == (info["contact"] or info["left"]) and not truncated
        assert info["contact"] == bool(tr.terminated)
        assert info["left"] == (bool(tr.truncated) and not bool(tr.terminated))  # t = 1 < max_steps
        seen["contact"] += info["contact"]
        seen["left"] += info["left"]
    assert seen["contact"] >= 1 and seen["left"] >= 1, seen


def test_unicycle_turns_in_its_r_ball_and_the_step_limit_truncates():
    e = _gym("unicycle", r_omega=0.1, max_steps=15)
    e.reset(seed=0)
    e._x = jnp.array([0.0, 4.0, 0.3])
    _, r, terminated, truncated, info = e.step(np.array([0.0, 1.0], np.float32))  # full turn rate
    assert info["state"][2] == pytest.approx(0.3 + 0.1 / np.sqrt(0.1), abs=1e-5)  # omega = u_max / sqrt(r_omega)
    assert info["cost"] == pytest.approx(0.5 * 0.1 * 10.0 + 0.5, rel=1e-5)
    n = 1
    while not (terminated or truncated):
        _, r, terminated, truncated, info = e.step(np.zeros(2, np.float32))
        n += 1
    assert truncated and not terminated and n == 15


def test_double_integrator_leaving_the_speed_ball_ends_the_episode():
    e = _gym("double_integrator", speed_max=1.0)
    e.reset(seed=0)
    e._x = jnp.array([0.0, 3.0, 0.0, 0.98])  # moving away at 0.98 (static element)
    _, r, terminated, _, info = e.step(np.array([0.0, 1.0], np.float32))  # speeds up past 1.0
    assert info["left"] and terminated and not info["contact"]
    assert r == pytest.approx(-0.1 * info["cost"] - e.exit_penalty, rel=1e-5)


def test_an_unknown_robot_is_refused_naming_robot():
    import gymnasium

    import hjb_jax  # noqa: F401

    with pytest.raises(ValueError, match="robot must be one of"):
        gymnasium.make("hjb_jax/Element-v0", robot="tank")
    with pytest.raises(ValueError, match="robot.r_omega"):
        gymnasium.make("hjb_jax/Element-v0", robot="unicycle", r_omega=0.0)


@pytest.mark.parametrize("robot", ROBOTS)
def test_brax_env_steps_under_jit_and_agrees_with_the_gym_face(robot):
    pytest.importorskip("brax")
    from hjb_jax.baselines.brax_env import ElementBraxEnv
    from hjb_jax.baselines.gym_env import make_params
    from hjb_jax.baselines.task import env_step, observation

    d, k = ROBOTS[robot]
    p = make_params(robot=robot, near_fraction=0.3)
    env = ElementBraxEnv(p)
    assert env.observation_size == k and env.action_size == 2
    n = 64
    s0 = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n))
    a = jax.random.uniform(jax.random.PRNGKey(1), (n, 2), minval=-1.0, maxval=1.0)
    s1 = jax.jit(jax.vmap(env.step))(s0, a)
    assert s1.obs.shape == (n, k) and s1.reward.shape == (n,) and s1.done.dtype == jnp.float32
    x0 = s0.obs if s0.pipeline_state is None else s0.pipeline_state
    assert x0.shape == (n, d)
    x1, r, term, left, _ = jax.vmap(env_step, (None, 0, 0, None))(p, x0, a, env.exit_penalty)
    np.testing.assert_allclose(s1.obs, jax.vmap(observation, (None, 0))(p, x1), atol=1e-6)
    np.testing.assert_allclose(s1.reward, r, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(s1.done, (term | left).astype(np.float32))


def test_exported_model_observes_and_acts_like_the_env():
    """A PPOModel exported for the unicycle takes (N, 3) states, observes (cos, sin) of the heading
    (periodic in it), and maps the mean action into the R-ball exactly as the env does."""
    from hjb_jax.baselines.gym_env import make_params
    from hjb_jax.baselines.ppo import robot_layout
    from hjb_jax.baselines.task import action_to_input, observation
    from hjb_jax.models.ppo import PPOModel

    p = make_params(robot="unicycle")
    rng = np.random.default_rng(0)
    sizes = [4, 8, 4]
    w = [rng.normal(size=(a, b)).astype(np.float32) for a, b in zip(sizes[:-1], sizes[1:])]
    b = [rng.normal(size=(s,)).astype(np.float32) for s in sizes[1:]]
    mean, std = rng.normal(size=4), 1 + rng.uniform(size=4)
    model = PPOModel(mean, std, [x[:, :1] if i == 1 else x for i, x in enumerate(w)], [b[0], b[1][:1]], w, b,
                     1.0, 1.0, "tanh", "tanh", **robot_layout(p.robot))
    x = jnp.asarray(rng.uniform(-4, 4, (32, 3)), jnp.float32)
    V, u = model.value_policy(x)
    assert V.shape == (32,) and u.shape == (32, 2)
    o = (jax.vmap(observation, (None, 0))(p, x) - mean) / std
    loc = jnp.tanh(jnp.tanh(o @ w[0] + b[0]) @ w[1] + b[1])[:, :2]
    np.testing.assert_allclose(u, action_to_input(loc, 1.0, p.robot), rtol=1e-5, atol=1e-5)
    x2 = x.at[:, 2].add(2 * np.pi)
    np.testing.assert_allclose(model.value(x2), V, atol=1e-4)
    assert np.all(np.einsum("ni,ij,nj->n", u, np.asarray(p.robot.R), u) <= 1.0 + 1e-5)


@pytest.mark.slow  # 44 s of brax compilation and training: the suite's budget is about 10 minutes
def test_tiny_brax_ppo_run_for_the_unicycle(tmp_path):
    """hjb-train's pipeline with robot=unicycle trainer=ppo (a few thousand steps): the primitive
    round-trips through disk and its value / policy take 3-D states."""
    pytest.importorskip("brax")
    from hjb_jax import load_primitive
    from hjb_jax.models.ppo import PPOModel
    from hjb_jax.runs.pipeline import run

    cfg = C.TrainConfig()
    cfg.robot.name = "unicycle"
    cfg.model.type, cfg.trainer.rule, cfg.trainer.name = "ppo", "ppo", "ppo"
    cfg.progress = cfg.figures = False
    cfg.reference = "none"  # the 3-D grid reference is test_grid_nd's; this checks the plumbing
    pp = cfg.trainer.ppo
    pp.num_timesteps, pp.num_envs, pp.batch_size, pp.num_minibatches, pp.num_evals = 3000, 16, 16, 4, 2
    pp.policy_hidden, pp.value_hidden = [16, 16], [16, 16]
    m = run(cfg, tmp_path)
    assert m["trainer"] == "ppo" and m["env_steps"] >= 3000 and np.isfinite(m["hjb_residual"])
    prim = load_primitive(tmp_path)
    assert isinstance(prim.model, PPOModel) and prim.robot.name == "unicycle"
    assert prim.model.obs_mean.shape == (4,)
    x = jax.random.uniform(jax.random.PRNGKey(0), (64, 3), minval=-4.0, maxval=4.0)
    V, u = prim.model.value_policy(x)
    assert V.shape == (64,) and u.shape == (64, 2) and bool(jnp.all(jnp.isfinite(V)))
    assert prim.grad_value(x).shape == (64, 3)
    assert float(jnp.max(jnp.einsum("ni,ij,nj->n", u, prim.robot.R, u))) <= 1.0 + 1e-5
