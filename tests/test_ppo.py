"""The PPO baseline: the two RL faces of the element task, brax PPO, SB3 PPO, export."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_jax import config as C
from hjb_jax.baselines.task import default_exit_penalty
from hjb_jax.element import env as envlib
from hjb_jax.element import geometry
from hjb_jax.element.cost import Cost
from hjb_jax.element.dynamics import ElementDynamics, clip_norm

pytest.importorskip("brax")


def _params(v=(0.8, 0.0), u_max=1.0):
    return envlib.EnvParams(geometry.Rectangle(4.0, 2.0), ElementDynamics(v), Cost(0.5), dt=0.1,
                            domain_radius=5.5, u_bound=u_max, max_steps=100, near_fraction=0.3)


def _ppo_cfg(**over):
    cfg = C.TrainConfig()
    cfg.model.type, cfg.trainer.rule, cfg.trainer.name = "ppo", "ppo", "ppo"
    cfg.progress = cfg.figures = False
    for k, v in over.items():
        setattr(cfg.trainer.ppo, k, v)
    return cfg


def _probe_states(params, n=256):
    """Starts in the disc plus actions that hit the element and leave the disc."""
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    x = jax.vmap(envlib.sample_state, (None, 0))(params, keys)
    x = x.at[:8].set(jnp.array([[2.05, 0.0], [0.0, 1.05], [-2.02, 0.3], [1.0, -1.04],
                                [5.45, 0.0], [0.0, -5.45], [3.9, 3.85], [-5.4, 0.5]]))
    a = jax.random.uniform(jax.random.PRNGKey(1), (n, 2), minval=-1.0, maxval=1.0)
    a = a.at[:8].set(jnp.array([[-1.0, 0.0], [0.0, -1.0], [1.0, 0.0], [0.0, 1.0],
                                [1.0, 0.0], [0.0, -1.0], [1.0, 1.0], [-1.0, 0.2]]))
    return x, a


def test_brax_face_agrees_with_the_learner_step():
    from hjb_jax.baselines.brax_env import ElementBraxEnv

    p = _params()
    env = ElementBraxEnv(p)
    pen = default_exit_penalty(p)
    x, a = _probe_states(p)
    s0 = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(2), x.shape[0]))
    s1 = jax.jit(jax.vmap(env.step))(s0.replace(obs=x), a)
    u = clip_norm(a, 1.0)  # the box [-1, 1]^2 scaled by u_max = 1, projected onto the disc
    st = envlib.EnvState(x=x, t=jnp.zeros(x.shape[0], jnp.int32), key=jax.random.split(jax.random.PRNGKey(3),
                                                                                       x.shape[0]))
    nxt, tr = jax.vmap(envlib.step, (None, 0, 0))(p, st, u)
    np.testing.assert_allclose(s1.obs, nxt.x, rtol=1e-6, atol=1e-6)
    left = np.asarray(tr.truncated)  # t = 1 < max_steps: truncated here means the disc was left
    term = np.asarray(tr.terminated)
    assert term.sum() >= 4 and left.sum() >= 4
    np.testing.assert_allclose(s1.reward, -0.1 * np.asarray(tr.cost) - pen * left, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(s1.done), (term | left).astype(np.float32))
    assert s1.done.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(s1.metrics["contact"]), term.astype(np.float32))
    # the default penalty bounds the exact cost to go from anywhere in the disc (Eq. 9)
    from hjb_jax.reference import exact as ref

    fn, _ = ref.reference(p.shape, np.array([0.8, 0.0]), 0.5, 0.0)
    assert float(jnp.max(fn(ref.evaluation_grid(p.shape, 5.5, 0.25))[0])) < pen


def test_gym_face_agrees_with_the_learner_step_and_passes_check_env():
    import gymnasium
    from gymnasium.utils.env_checker import check_env

    import hjb_jax  # noqa: F401  (registers the id)

    env = gymnasium.make("hjb_jax/Element-v0", velocity=[0.8, 0.0], near_fraction=0.3, max_steps=30)
    check_env(env.unwrapped, skip_render_check=True)
    e = env.unwrapped
    p = _params()
    pen = default_exit_penalty(p)
    x, a = _probe_states(p, 64)
    step = jax.jit(envlib.step)
    for i in range(64):
        e.reset(seed=i)
        e._x, e._t = x[i], 0
        o, r, terminated, truncated, info = e.step(np.asarray(a[i]))
        st = envlib.EnvState(x=x[i], t=jnp.int32(0), key=jax.random.PRNGKey(0))
        nxt, tr = step(p, st, clip_norm(a[i], 1.0))
        np.testing.assert_allclose(o, nxt.x, rtol=1e-6, atol=1e-6)
        left = bool(tr.truncated)
        assert info["contact"] == bool(tr.terminated) and info["left"] == left
        assert terminated == (bool(tr.terminated) or left) and not truncated
        np.testing.assert_allclose(r, -0.1 * float(tr.cost) - pen * left, rtol=1e-5, atol=1e-6)
    # the step limit truncates (u = 0 never arrives)
    e.reset(seed=0)
    e._x = jnp.array([0.0, 4.0])
    n, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        o, r, terminated, truncated, info = e.step(np.zeros(2, np.float32))
        n += 1
    assert truncated and not terminated and n == 30 and info["cost"] == pytest.approx(0.5)


def test_gym_face_is_configurable():
    import gymnasium

    import hjb_jax  # noqa: F401

    e = gymnasium.make("hjb_jax/Element-v0", kind="polygon", vertices=[[0, 0], [2, 0], [0, 2]]).unwrapped
    assert isinstance(e.params.shape, geometry.Polygon)
    e = gymnasium.make("hjb_jax/Element-v0", kind="circle", radius=1.5, u_max=2.0).unwrapped
    assert float(e.params.shape.radius) == 1.5 and float(e.params.u_bound) == 2.0
    with pytest.raises(C.ConfigError, match="element.radius"):
        gymnasium.make("hjb_jax/Element-v0", kind="circle", radius=-1.0)


def test_export_reproduces_brax_networks():
    """PPOModel's forward pass equals brax's own networks (random weights, a non-trivial normaliser)."""
    import functools

    from brax.training.acme import running_statistics
    from brax.training.agents.ppo import networks as ppo_networks
    from flax import linen

    from hjb_jax.baselines.ppo import export_brax

    nets = functools.partial(ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=(16, 16),
                             value_hidden_layer_sizes=(16, 8), activation=linen.swish)(
        2, 2, preprocess_observations_fn=running_statistics.normalize)
    kp, kv = jax.random.split(jax.random.PRNGKey(4))
    norm = running_statistics.init_state(jnp.zeros(2))
    norm = norm.replace(mean=jnp.array([0.3, -0.2]), std=jnp.array([2.0, 3.0]))
    params = (norm, nets.policy_network.init(kp), nets.value_network.init(kv))
    model = export_brax(params, 2.0, 0.5, "swish", True)
    x = jax.random.normal(jax.random.PRNGKey(5), (64, 2)) * 3
    make_policy = ppo_networks.make_inference_fn(nets)
    a_brax = make_policy(params, deterministic=True)(x, jax.random.PRNGKey(0))[0]
    np.testing.assert_allclose(model.policy(x), clip_norm(2.0 * a_brax, 2.0), rtol=1e-5, atol=1e-5)
    v_brax = nets.value_network.apply(norm, params[2], x)
    np.testing.assert_allclose(model.value(x), -v_brax / 0.5, rtol=1e-5, atol=1e-5)


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """A short brax PPO run through ``pipeline.run`` (about 25 s on 2 cores, compile included)."""
    from hjb_jax.runs.pipeline import run

    cfg = _ppo_cfg(num_timesteps=50_000, num_envs=128, batch_size=128, num_minibatches=4,
                   num_evals=2, policy_hidden=[32, 32], value_hidden=[32, 32])
    out = tmp_path_factory.mktemp("ppo")
    return cfg, out, run(cfg, out)


def test_short_brax_ppo_run_improves_its_return(short_run):
    cfg, out, metrics = short_run
    hist = [json.loads(line) for line in (out / "history.jsonl").read_text().splitlines()]
    assert len(hist) == 2 and hist[0]["step"] == 0 and hist[-1]["step"] >= 50_000
    assert hist[-1]["eval_return"] > hist[0]["eval_return"] + 0.5, hist
    assert hist[-1]["policy_cosine"] > hist[0]["policy_cosine"]
    assert metrics["env_steps"] == hist[-1]["step"] and metrics["trainer"] == "ppo"
    assert metrics["reference"] == "exact_static" and np.isfinite(metrics["value_rel_rmse"])


def test_ppo_primitive_round_trip(short_run):
    from hjb_jax import load_primitive
    from hjb_jax.models.ppo import PPOModel
    from hjb_jax.primitive.core import Primitive, save_primitive

    cfg, out, _ = short_run
    prim = load_primitive(out)
    assert isinstance(prim.model, PPOModel)
    x = jax.random.uniform(jax.random.PRNGKey(6), (128, 2), minval=-5.0, maxval=5.0)
    g = prim.grad_value(x)
    assert g.shape == (128, 2) and bool(jnp.all(jnp.isfinite(g)))
    assert float(jnp.max(jnp.linalg.norm(prim.policy(x), axis=-1))) <= 1.0 + 1e-6
    V, u = prim.model.value_policy(x)
    np.testing.assert_array_equal(V, prim.value(x))
    np.testing.assert_array_equal(u, prim.policy(x))
    again = load_primitive(save_primitive(out / "copy", Primitive(**{k: getattr(prim, k) for k in (
        "model", "shape", "velocity", "cost", "discount", "domain_radius", "u_max", "kind")})))
    np.testing.assert_array_equal(again.value(x), prim.value(x))
    np.testing.assert_array_equal(again.policy(x), prim.policy(x))


def test_ppo_config_errors_name_the_field():
    with pytest.raises(C.ConfigError, match=r"batch_size \* trainer.ppo.num_minibatches"):
        C.validate(_ppo_cfg(batch_size=100, num_minibatches=3, num_envs=64))
    with pytest.raises(C.ConfigError, match="trainer.ppo.gae_lambda"):
        C.validate(_ppo_cfg(gae_lambda=1.5))
    with pytest.raises(C.ConfigError, match="trainer.ppo.discounting"):
        C.validate(_ppo_cfg(discounting=0.0))
    with pytest.raises(C.ConfigError, match=r"trainer.ppo.policy_hidden\[1\]"):
        C.validate(_ppo_cfg(policy_hidden=[64, 0]))
    with pytest.raises(C.ConfigError, match="trainer.ppo.activation"):
        C.validate(_ppo_cfg(activation="gelu"))
    with pytest.raises(C.ConfigError, match="trainer.ppo.num_envs"):
        C.validate(_ppo_cfg(num_envs=0))
    cfg = _ppo_cfg()
    cfg.model.type = "gp"
    with pytest.raises(C.ConfigError, match="trainer=ppo"):
        C.validate(cfg)
    with pytest.raises(C.ConfigError, match="trainer.ppo.nope"):
        C.from_dict(C.TrainConfig, {"trainer": {"ppo": {"nope": 1}}})
    C.validate(_ppo_cfg())


def test_hydra_trainer_ppo_selects_the_ppo_model():
    from hydra import compose, initialize_config_dir

    from hjb_jax.cli import CONF_DIR
    from hjb_jax.cli.train import _register

    _register()
    with initialize_config_dir(CONF_DIR, version_base=None):
        for over, rule in ((["trainer=ppo"], "ppo"), (["model=ppo"], "ppo"), (["trainer=sb3_ppo"], "sb3_ppo"),
                           (["model=ppo", "trainer=sb3_ppo"], "sb3_ppo")):
            c = compose("config", overrides=over)
            assert c.model.type == "ppo" and c.trainer.rule == rule and "ppo" in c.out_dir
            from omegaconf import OmegaConf

            C.validate(C.from_dict(C.TrainConfig, OmegaConf.to_container(c, resolve=True)))
        c = compose("config", overrides=["model=mlp"])
        assert c.model.type == "mlp" and c.trainer.name == "mlp"


def test_sb3_check_env_and_export():
    pytest.importorskip("stable_baselines3")
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_checker import check_env

    from hjb_jax.baselines.gym_env import ElementGymEnv
    from hjb_jax.baselines.sb3 import export_sb3

    env = ElementGymEnv(velocity=[0.8, 0.0])
    check_env(env)
    agent = PPO("MlpPolicy", env, n_steps=64, batch_size=32, seed=0, device="cpu",
                policy_kwargs={"net_arch": {"pi": [16, 16], "vf": [16]}, "activation_fn": torch.nn.Tanh})
    with torch.no_grad():  # random weights are too tame: push the mean outside [-1, 1] somewhere
        agent.policy.action_net.weight.mul_(1000.0)
    model = export_sb3(agent, 1.5, "tanh")
    x = np.random.default_rng(0).uniform(-5, 5, (64, 2)).astype(np.float32)
    a, _ = agent.predict(x, deterministic=True)
    assert np.abs(a).max() == pytest.approx(1.0)
    np.testing.assert_allclose(model.policy(jnp.asarray(x)), clip_norm(1.5 * jnp.asarray(a), 1.5), atol=1e-5)
    with torch.no_grad():
        v = agent.policy.predict_values(torch.as_tensor(x)).numpy()[:, 0]
    np.testing.assert_allclose(model.value(jnp.asarray(x)), -v, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_brax_ppo_reaches_cosine_on_the_static_rectangle(tmp_path):
    """Acceptance: the default trainer/ppo.yaml budget reaches mean policy cosine >= 0.9 (Eq. 8)."""
    from hjb_jax.runs.pipeline import run

    m = run(_ppo_cfg(), tmp_path)
    assert m["policy_cosine"] >= 0.9, m
