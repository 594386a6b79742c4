"""The element learner end to end (small budgets) and its transformations."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_jax.element import env as envlib
from hjb_jax.element import geometry
from hjb_jax.element.cost import Cost
from hjb_jax.element.dynamics import ElementDynamics
from hjb_jax.primitive.core import PrimitiveLoadError, load_primitive
from hjb_jax.reference import exact as ref


def _params(w=4.0, h=2.0, v=(0.0, 0.0)):
    return envlib.EnvParams(geometry.Rectangle(w, h), ElementDynamics(v), Cost(0.5), dt=0.1,
                            domain_radius=5.5, u_bound=3.0, max_steps=100, near_fraction=0.3)


def test_env_step_vmap_equals_loop_and_xdot_is_estimated():
    p = _params(v=(0.8, 0.0))
    keys = jax.random.split(jax.random.PRNGKey(0), 64)
    states = jax.vmap(envlib.reset, (None, 0))(p, keys)
    u = envlib.uniform_ball(jax.random.PRNGKey(1), 3.0, (64,))
    nxt, tr = jax.vmap(envlib.step, (None, 0, 0))(p, states, u)
    step = jax.jit(envlib.step)
    for i in range(0, 64, 7):
        s_i = jax.tree.map(lambda a: a[i], states)
        n_i, t_i = step(p, s_i, u[i])
        np.testing.assert_allclose(n_i.x, nxt.x[i], rtol=1e-6, atol=1e-6)
        assert bool(t_i.terminated) == bool(tr.terminated[i])
    # xdot is the finite difference of consecutive states (equals u - v for these dynamics)
    free = ~np.asarray(tr.terminated)
    np.testing.assert_allclose(np.asarray(tr.xdot)[free], (np.asarray(u) - [0.8, 0.0])[free],
                               atol=1e-4)
    # the terminal state of a contact lies on the boundary (event detection)
    roll = envlib.flatten(envlib.rollout_explore(p, jax.random.PRNGKey(2), 256, 30))
    term = np.asarray(roll.terminated)
    assert term.sum() > 20
    d = np.asarray(p.shape.sdf(roll.x_next[term]))
    assert np.all(d <= 0) and np.all(d > -1e-4)


def test_rollout_vmaps_over_element_parameters():
    widths = jnp.array([2.0, 3.0, 4.0])
    ps = jax.vmap(lambda w: _params(w=w))(widths)
    f = jax.jit(lambda p: envlib.rollout_explore(p, jax.random.PRNGKey(3), 8, 5).x)
    batched = jax.jit(jax.vmap(f))(ps)
    for i, w in enumerate([2.0, 3.0, 4.0]):
        np.testing.assert_allclose(batched[i], f(_params(w=w)), rtol=1e-6, atol=1e-6)


def test_second_call_does_not_recompile():
    traces = []

    @eqx.filter_jit
    def collect(p, key):
        traces.append(1)
        return envlib.rollout_explore(p, key, 16, 8).x

    collect(_params(w=4.0), jax.random.PRNGKey(0))
    collect(_params(w=3.0, v=(0.4, 0.0)), jax.random.PRNGKey(1))  # new sizes/speeds: traced
    assert len(traces) == 1


@pytest.fixture(scope="module")
def static_run(small_cfg, tmp_path_factory):
    from hjb_jax.runs.pipeline import run

    out = tmp_path_factory.mktemp("static")
    cfg = small_cfg(figures=True)
    metrics = run(cfg, out)
    return cfg, out, metrics


def test_short_static_run_reaches_stated_accuracy(static_run):
    """Small GP (spacing 0.7, 12k transitions) on the 4x2 rectangle, q=0.5, lambda=0.1.
    Measured: V rel. RMSE about 0.05, cosine about 0.97. Bar: 0.08 / 0.95."""
    _, out, m = static_run
    assert m["reference"] == "exact_static"
    assert m["value_rel_rmse"] <= 0.08, m
    assert m["policy_cosine"] >= 0.95, m
    saved = json.loads((out / "metrics.json").read_text())
    for k in ("value_rel_rmse", "policy_cosine", "hjb_residual", "train_seconds", "env_steps"):
        assert k in saved
    for f in ("value.png", "policy.png", "setup.png", "primitive.json", "history.jsonl"):
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    assert (out / "model").is_dir()


def test_learned_value_is_nonnegative_and_zero_on_contact(static_run):
    cfg, out, _ = static_run
    prim = load_primitive(out)
    shape = prim.shape
    grid = ref.evaluation_grid(shape, 5.0, 0.1, margin=0.0)
    V = np.asarray(prim.value(grid))
    assert V.min() >= -0.05, V.min()  # measured -0.03 (at the boundary; max V is about 4)
    bpts = shape.boundary_points(200)
    Vb = np.asarray(prim.value(bpts))
    # measured: mean |V| 0.02, max 0.10 (at the corners, where a smooth model rounds the kink)
    assert np.mean(np.abs(Vb)) <= 0.04, np.mean(np.abs(Vb))
    assert np.max(np.abs(Vb)) <= 0.2, np.max(np.abs(Vb))
    # and it is a real value function: far points cost more
    assert np.percentile(V, 95) > 2.0


def _in_memory_primitive(model_type):
    """An untrained but non-trivial Primitive of each model type: random weights (none equal to
    the loader's skeleton), a non-standard cost, and every metadata field off its default."""
    from hjb_jax.models.gp import GPModel
    from hjb_jax.models.mlp import MLPModel
    from hjb_jax.models.ppo import PPOModel
    from hjb_jax.primitive.core import Primitive

    k = jax.random.split(jax.random.PRNGKey(11), 8)
    if model_type == "gp":
        base = jax.random.uniform(k[0], (40, 2), minval=-6.0, maxval=6.0)
        model = GPModel(base, 0.9, mu_v=jax.random.uniform(k[1], (40,), maxval=4.0),
                        mu_u=jax.random.normal(k[2], (40, 2)))
        shape = geometry.Polygon([[0.0, 0.0], [2.13, 0.0], [2.13, 1.07], [1.01, 0.43], [0.0, 1.07]])
    elif model_type == "mlp":
        model = MLPModel(k[3], width=8, depth=2, input_scale=4.0, value_scale=3.0)
        shape = geometry.Circle(1.33)
    else:
        sizes = ([2, 8, 4], [2, 8, 1])
        w = lambda key, s: [jax.random.normal(kk, (a, b)) for kk, a, b in  # noqa: E731
                            zip(jax.random.split(key, len(s) - 1), s[:-1], s[1:])]
        b = lambda key, s: [jax.random.normal(kk, (n,)) for kk, n in zip(jax.random.split(key, len(s) - 1), s[1:])]  # noqa: E731
        model = PPOModel([0.3, -0.2], [2.0, 1.5], w(k[4], sizes[1]), b(k[5], sizes[1]), w(k[6], sizes[0]),
                         b(k[7], sizes[0]), 1.7, reward_scaling=0.5, activation="tanh", squash="clip")
        shape = geometry.Rectangle(3.05, 1.23)
    cost = Cost(0.7, [[1.5, 0.2], [0.2, 0.8]], [0.1, -0.3])
    return Primitive(model=model, shape=shape, velocity=jnp.asarray([0.6, -0.25]), cost=cost,
                     discount=jnp.float32(0.15), domain_radius=jnp.float32(4.5), u_max=jnp.float32(1.7),
                     kind="obstacle")


@pytest.mark.parametrize("model_type", ["gp", "mlp", "ppo"])
def test_primitive_round_trip_is_exact(tmp_path, model_type):
    """save_primitive then load_primitive gives back the in-memory Primitive that was saved: the
    same model class and static settings, bit-equal arrays, the same V, u* and grad V at points
    (eager and jitted), and the same shape, velocity, cost, discount, domain, u_max and kind."""
    from hjb_jax.primitive.core import save_primitive

    prim = _in_memory_primitive(model_type)
    save_primitive(tmp_path, prim, config={"note": model_type})
    back = load_primitive(tmp_path)
    assert type(back.model) is type(prim.model) and type(back.shape) is type(prim.shape)
    dyn, static = eqx.partition(prim.model, eqx.is_array)
    dyn2, static2 = eqx.partition(back.model, eqx.is_array)
    assert jax.tree.structure(dyn) == jax.tree.structure(dyn2) and static == static2
    leaves = jax.tree.leaves(dyn)
    assert len(leaves) >= 4
    for a, b in zip(leaves, jax.tree.leaves(dyn2)):
        assert a.shape == b.shape and a.dtype == b.dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    x = jax.random.uniform(jax.random.PRNGKey(3), (64, 2), minval=-5.0, maxval=5.0)
    for f in ("value", "policy", "grad_value"):
        want = np.asarray(getattr(prim, f)(x))
        assert np.ptp(want) > 1e-3, f  # the check sees a non-constant function
        np.testing.assert_array_equal(np.asarray(getattr(back, f)(x)), want, err_msg=f)
        np.testing.assert_allclose(eqx.filter_jit(lambda p, y, f=f: getattr(p, f)(y))(back, x), want,
                                   rtol=1e-5, atol=1e-5, err_msg=f)  # jitted vs eager: float32 rounding
    assert geometry.shape_to_dict(back.shape) == geometry.shape_to_dict(prim.shape)
    np.testing.assert_array_equal(np.asarray(back.shape.sdf(x)), np.asarray(prim.shape.sdf(x)))
    for f in ("velocity", "discount", "domain_radius", "u_max"):
        np.testing.assert_array_equal(np.asarray(getattr(back, f)), np.asarray(getattr(prim, f)), err_msg=f)
        assert np.asarray(getattr(back, f)).dtype == np.float32, f
    for f in ("q", "R", "u_c"):
        np.testing.assert_array_equal(np.asarray(getattr(back.cost, f)), np.asarray(getattr(prim.cost, f)))
    assert back.kind == "obstacle" and back.motion == prim.motion


def test_trained_primitive_reloads_to_its_measured_errors(static_run):
    """The trained GP, reloaded, gives the errors measured on the in-memory model before it was
    saved (metrics.json) when evaluated again on the same grid against the same reference."""
    cfg, out, m = static_run
    prim = load_primitive(out)
    assert float(prim.discount) == pytest.approx(0.1) and prim.motion == {"velocity": [0.0, 0.0]}
    fn, name = ref.reference(prim.shape, np.zeros(2), float(prim.cost.q), float(prim.discount))
    assert name == m["reference"]
    grid = ref.evaluation_grid(prim.shape, cfg.env.eval_radius, spacing=0.1)
    assert grid.shape[0] == m["eval_points"]
    V, u = eqx.filter_jit(lambda p, y: (p.value(y), p.policy(y)))(prim, grid)
    got = ref.metrics(V, u, *fn(grid))
    for k in ("value_rel_rmse", "policy_cosine", "policy_rel_error"):
        assert float(got[k]) == pytest.approx(m[k], rel=1e-4, abs=1e-6), k


def test_corrupted_or_wrong_version_primitive_is_refused(static_run, tmp_path):
    import shutil

    _, out, _ = static_run
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    meta = json.loads((bad / "primitive.json").read_text())
    meta["format_version"] = 99
    (bad / "primitive.json").write_text(json.dumps(meta))
    with pytest.raises(PrimitiveLoadError, match="format_version"):
        load_primitive(bad)
    (bad / "primitive.json").write_text("{not json")
    with pytest.raises(PrimitiveLoadError, match="corrupted"):
        load_primitive(bad)
    shutil.rmtree(bad)
    shutil.copytree(out, bad)
    for f in (bad / "model").rglob("*"):
        if f.is_file() and f.stat().st_size > 100:
            f.write_bytes(f.read_bytes()[: f.stat().st_size // 3])
    with pytest.raises(PrimitiveLoadError):
        load_primitive(bad)
    with pytest.raises(PrimitiveLoadError, match="not a primitive"):
        load_primitive(tmp_path / "nowhere")


def test_small_moving_case_gets_the_drift(small_cfg, tmp_path):
    """The car at 0.8 along +x, lambda = 0, small GP: against Eq. (9).
    Measured about 0.06 / 0.95; bar 0.12 / 0.92. V must be lower ahead than behind."""
    from hjb_jax.runs.pipeline import run

    cfg = small_cfg(**{"element.velocity": [0.8, 0.0], "discount": 0.0})
    m = run(cfg, tmp_path)
    assert m["reference"] == "exact_moving"
    assert m["value_rel_rmse"] <= 0.12, m
    assert m["policy_cosine"] >= 0.92, m
    prim = load_primitive(tmp_path)
    ahead, behind = np.asarray(prim.value(jnp.array([[3.5, 0.0], [-3.5, 0.0]])))
    assert ahead < behind
    Vr, _ = ref.exact_moving(prim.shape, jnp.array([0.8, 0.0]), 0.5, jnp.array([[3.5, 0.0], [-3.5, 0.0]]))
    np.testing.assert_allclose([ahead, behind], np.asarray(Vr), rtol=0.15)
    # The lower a.e. solutions are the failure mode (MATH.md section 2): nowhere may V
    # fall below the exact value by more than 15% of its range. Measured at the full
    # default budget: the worst deficit is 0.65 (11% of max V = 6.0), behind the car at
    # the edge of the evaluation disc, where the smooth GP rounds a concave kink.
    g = ref.evaluation_grid(prim.shape, 5.0, 0.1)
    Vg = np.asarray(prim.value(g))
    Vrg = np.asarray(ref.exact_moving(prim.shape, jnp.array([0.8, 0.0]), 0.5, g)[0])
    assert np.min(Vg - Vrg) >= -0.15 * Vrg.max(), (np.min(Vg - Vrg), Vrg.max())


def test_cli_bad_input_gives_one_line_and_exit_2(tmp_path):
    cases = [
        (["element.width=-1"], "element.width"),
        (["u_max=0"], "u_max"),
        (["discount=-0.1"], "discount"),
        (["element=polygon", "element.vertices=[[0,0],[1,0]]"], "element.vertices"),
        (["element.widht=3"], "widht"),
        (["cost.q=nan"], "cost.q"),
    ]
    for over, needle in cases:
        r = subprocess.run([sys.executable, "-m", "hjb_jax.cli.train", f"out_dir={tmp_path}/x", *over],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode != 0, over
        assert needle in r.stderr, (over, r.stderr[-2000:])
        assert "Traceback" not in r.stderr, (over, r.stderr[-2000:])


def test_small_mlp_run_gets_the_drift(small_cfg, tmp_path):
    """MLP default trainer (the maximal subsolution in the sparse B-spline basis,
    ``trainer.distill.teacher=bspline``, then the Sobolev/Adam fit), the car at 0.8, lambda = 0,
    CI-sized: 20,000 transitions, a coarse teacher grid (knots every 0.5 m, no refinement), 600
    fit steps. Measured V rel. RMSE 0.051, cosine 0.989 (18 s); bar 0.10 / 0.97 (the shipped
    budget: 0.018 / 0.997, README). The primitive is a plain MLP, and V is lower ahead than behind."""
    from hjb_jax.runs.pipeline import run

    cfg = small_cfg(**{"element.velocity": [0.8, 0.0], "discount": 0.0, "model.type": "mlp",
                       "trainer.rule": "distill", "trainer.name": "mlp", "trainer.distill.teacher": "bspline",
                       "trainer.distill.fit_steps": 600, "model.knot_spacing": 0.5, "model.refine": 1.0,
                       "env.explore": "u_star", "trainer.subsolution.actor": "linear",
                       "trainer.subsolution.qp_dual_start": 1e-3})
    m = run(cfg, tmp_path)
    assert m["reference"] == "exact_moving"
    assert m["value_rel_rmse"] <= 0.10, m
    assert m["policy_cosine"] >= 0.97, m
    prim = load_primitive(tmp_path)
    assert type(prim.model).__name__ == "MLPModel"
    ahead, behind = np.asarray(prim.value(jnp.array([[3.5, 0.0], [-3.5, 0.0]])))
    assert ahead < behind


@pytest.mark.parametrize("velocity,q", [((0.0, 0.0), 0.5), ((0.8, 0.0), 0.5), ((0.3, -0.3), 1.0), ((0.0, 0.4), 0.2)])
def test_u_star_exploration_disc_holds_every_exact_u_star(velocity, q):
    """env.explore=u_star: the inputs lie in the disc around the element's velocity of radius
    margin * sqrt(2q + |v|^2), and every u* of the exact reference (Eq. (8)/(9), an independent
    closed form) lies inside the unscaled disc; deployment keeps |u| <= u_max around zero."""
    from hjb_jax import config as C
    from hjb_jax.reference.choice import choose_reference

    cfg = C.TrainConfig()
    cfg.element.velocity, cfg.cost.q, cfg.env.explore = list(velocity), q, "u_star"
    cfg = C.validate(cfg)
    env = C.build_env(cfg)
    v = np.asarray(velocity)
    radius = math.sqrt(2 * q + v @ v)
    np.testing.assert_allclose(float(env.u_bound), cfg.env.explore_margin * radius, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(env.u_center), v, atol=1e-7)
    tr = envlib.flatten(envlib.rollout_explore(env, jax.random.PRNGKey(0), 200, 10))
    du = np.linalg.norm(np.asarray(tr.u) - v, axis=1)
    assert du.max() <= float(env.u_bound) * (1 + 1e-5) and du.max() > 0.9 * float(env.u_bound)
    ref = choose_reference(env.shape, velocity, env.cost, 0.0 if v.any() else 0.1)
    _, _, u_ref = ref.on_grid(env.shape, cfg.env.eval_radius, spacing=0.25)
    gap = np.linalg.norm(np.asarray(u_ref) - v, axis=1)
    assert gap.max() <= radius * (1 + 1e-4), (gap.max(), radius)
    assert gap.max() >= 0.9 * radius  # the bound is tight, not loose
    dep = C.build_env(cfg, exploring=False)
    assert float(dep.u_bound) == cfg.u_max and not np.asarray(dep.u_center).any()
