"""Input validation (issue 8): each bad input gives one clear error naming the field and
the allowed range (configs, library constructors, primitive files), or a documented flag
(non-finite states in the jitted step). Most checks run in-process; two go through the
CLI (exit code 2, one ``error:`` line, no traceback)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import warnings
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_jax import config as C
from hjb_jax.compose import composer as Cm
from hjb_jax.element.cost import Cost
from hjb_jax.element.geometry import make_shape
from hjb_jax.models.base import ValueModel
from hjb_jax.models.gp import GPModel, disc_base_points
from hjb_jax.primitive.core import Primitive, PrimitiveLoadError, load_primitive, save_primitive
from hjb_jax.qcqp import exact as qcqp

NAN, INF = float("nan"), float("inf")


def cfg_with(**over) -> C.TrainConfig:
    cfg = C.TrainConfig()
    for k, v in over.items():
        C.set_path(cfg, k, v, sep="__")
    return cfg


# ----------------------------------------------------------------------------- configs
BOWTIE = [[0, 0], [1, 1], [1, 0], [0, 1]]
CASES = [  # (overrides, text the one-line message must contain)
    (dict(element__width=-1), "element.width must be > 0"),
    (dict(element__height=0), "element.height must be > 0"),
    (dict(element__kind="circle", element__radius=0), "element.radius must be > 0"),
    (dict(element__kind="random_polygon", element__radius=-1.0), "element.radius must be > 0"),
    (dict(element__kind="random_polygon", element__n_vertices=2), "element.n_vertices must be an integer >= 3"),
    (dict(element__kind="polygon", element__vertices=[[0, 0], [1, 0]]), "element.vertices must have shape (K, 2)"),
    (dict(element__kind="polygon", element__vertices=[[0, 0], [1, 0], [2, 0]]), "element.vertices has zero area"),
    (dict(element__kind="polygon", element__vertices=BOWTIE), "element.vertices self-intersect"),
    (dict(element__kind="polygon", element__vertices=[[0, 0, 0], [1, 0, 0], [0, 1, 0]]),
     "element.vertices must have shape (K, 2)"),
    (dict(element__kind="polygon", element__vertices=None), "element.vertices is required"),
    (dict(element__kind="polygon", element__vertices=[[0, 0], [1, 0], [0, NAN]]), "element.vertices must be finite"),
    (dict(element__kind="hexagon"), "element.kind must be"),
    (dict(element__role="wall"), "element.role must be goal, obstacle or element"),
    (dict(u_max=0.0), "u_max must be > 0"),
    (dict(u_max=-1.0), "u_max must be > 0"),
    (dict(cost__q=-0.1), "cost.q must be >= 0"),
    (dict(discount=-0.1), "discount must be >= 0"),
    (dict(env__dt=0.0), "env.dt must be > 0"),
    (dict(env__explore="wide"), "env.explore must be disc or u_star"),
    (dict(env__explore="u_star", env__explore_margin=0.5), "env.explore_margin must be >= 1"),
    (dict(env__explore_margin=NAN), "env.explore_margin must be finite"),
    (dict(trainer__subsolution__working_set=-1), "trainer.subsolution.working_set must be an integer >= 0"),
    (dict(cost__q=NAN), "cost.q must be finite"),
    (dict(u_max=INF), "u_max must be finite"),
    (dict(env__dt=INF), "env.dt must be finite"),
    (dict(element__velocity=[NAN, 0.0]), "element.velocity must be finite"),
    (dict(element__velocity=[1.0, 2.0, 3.0]), "element.velocity must be [vx, vy]"),
    (dict(element__velocity="fast"), "element.velocity must be [vx, vy]"),
    (dict(trainer__first_order__lr=NAN), "trainer.first_order.lr must be finite"),
    (dict(trainer__subsolution__qp_iters=0), "trainer.subsolution.qp_iters must be an integer >= 1"),
    (dict(trainer__subsolution__qp_dual_start=0.0), "trainer.subsolution.qp_dual_start must be > 0"),
    (dict(trainer__distill__fit_batch=0), "trainer.distill.fit_batch must be an integer >= 1"),
    (dict(trainer__distill__teacher="svm"), "trainer.distill.teacher must be gp or bspline"),
    (dict(trainer__epochs=0), "trainer.epochs must be an integer >= 1"),
    (dict(model__spacing=0.0), "model.spacing must be > 0"),
    # NaN in a field the kind does not read is still an error ("anywhere in a config")
    (dict(element__kind="circle", element__width=NAN), "element.width must be finite"),
    (dict(env__eval_radius=9.0), "env.eval_radius must be <= env.domain_radius"),
]


@pytest.mark.parametrize("over,needle", CASES, ids=[",".join(c[0]) + f"#{i}" for i, c in enumerate(CASES)])
def test_config_error_names_field_and_range(over, needle):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(C.ConfigError) as e:
            C.validate(cfg_with(**over))
    msg = str(e.value)
    assert needle in msg and "\n" not in msg, msg


def test_unknown_key_and_speed_warning():
    with pytest.raises(C.ConfigError, match=r"unknown config key 'element.widht' \(allowed: kind, width"):
        C.from_dict(C.TrainConfig, {"element": {"widht": 3}})
    with pytest.raises(C.ConfigError, match="unknown config key 'bogus'"):
        C.from_dict(C.TrainConfig, {"bogus": 1})
    for v in ([1.0, 0.0], [0.0, -1.5]):  # speed >= u_max: legal, but a warning
        with pytest.warns(UserWarning, match=r"element speed .* >= u_max .* cannot outrun"):
            C.validate(cfg_with(element__velocity=v, env__explore_u_max=5.0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the defaults warn about nothing
        C.validate(C.TrainConfig())


# ----------------------------------------------------------------------------- library
def gp_primitive(scale=1.0, velocity=(0.0, 0.0), kind="obstacle", n_radius=2.0):
    base = disc_base_points(n_radius, 1.0)
    rng = np.random.default_rng(0)
    m = GPModel(base, 0.8, mu_v=scale * (1 + rng.random(base.shape[0])), mu_u=rng.normal(size=(base.shape[0], 2)))
    return Primitive(model=m, shape=make_shape("rectangle", width=1.0, height=1.0),
                     velocity=jnp.asarray(velocity, jnp.float32), cost=Cost(0.5), discount=jnp.float32(0.0),
                     domain_radius=jnp.float32(4.0), u_max=jnp.float32(1.0), kind=kind)


@pytest.fixture(scope="module")
def scene():
    goal, car = gp_primitive(kind="goal"), gp_primitive()
    return goal, car, [Cm.ElementSpec(goal, position=(0.0, 5.0), role="goal"), Cm.ElementSpec(car, name="car")]


@pytest.mark.parametrize("kw,needle", [
    (dict(p=0.0), "p must be in (0, 1]"), (dict(p=NAN), "p must be in (0, 1]"),
    (dict(V_min=-1.0), "V_min must be >= 0"), (dict(u_max=0.0), "u_max must be > 0"),
    (dict(u_max=INF), "u_max must be > 0"), (dict(c=-1.0), "c must be > 0"),
    (dict(c=[1.0, 2.0]), "one value per obstacle"), (dict(pullback=0.0), "pullback must be in (0, 1]"),
    (dict(domain_margin=-1.0), "domain_margin must be >= 0"), (dict(v_floor=0.0), "v_floor must be > 0"),
    (dict(sign=0), "sign must be +1 or -1"),
])
def test_make_composer_rejects(scene, kw, needle):
    with pytest.raises(ValueError) as e:
        Cm.make_composer(scene[2], **kw)
    assert needle in str(e.value)


def test_make_composer_and_element_spec_reject_bad_elements(scene):
    goal, car, specs = scene
    bad = eqx.tree_at(lambda t: t.model.mu_v, car, car.model.mu_v.at[3].set(jnp.nan))
    with pytest.raises(ValueError, match="element 'car': primitive has NaN or inf weights"):
        Cm.make_composer([specs[0], Cm.ElementSpec(bad, name="car")])
    for kw, needle in ((dict(position=(NAN, 0.0)), "position must be a finite pair"),
                       (dict(position=(1.0, 2.0, 3.0)), "position must be a finite pair"),
                       (dict(heading=INF), "heading must be finite"), (dict(c=0.0), "c must be > 0"),
                       (dict(role="wall"), "role must be")):
        with pytest.raises(ValueError, match=needle):
            Cm.ElementSpec(car, name="car", **kw)


class NanInside(ValueModel):
    """A model whose output is NaN within 1 m of the element (inside its trusted disc)."""

    def value(self, x):
        return jnp.where(jnp.linalg.norm(x, axis=-1) < 1.0, jnp.nan, 1.0)

    def policy(self, x):
        return jnp.zeros_like(x)


def test_compose_step_flags_non_finite_states(scene):
    """NaN/inf positions never give a NaN input; the step is flagged (feasible False). A NaN
    agent position gives u = 0. Before the fix a NaN agent gave u = 0 with feasible True."""
    goal, car, specs = scene
    comp = Cm.make_composer(specs)
    step = jax.jit(Cm.compose_step)
    g0 = [0.0, 5.0]
    ok_u, ok_info = step(comp, jnp.asarray([0.0, -2.0]), jnp.zeros((1, 2)), jnp.asarray(g0))
    assert bool(ok_info.feasible)
    cases = [([NAN, 0.0], [[0.0, 0.0]], g0), ([0.0, -2.0], [[NAN, 0.0]], g0),
             ([INF, 0.0], [[0.0, 0.0]], g0), ([0.0, -2.0], [[0.0, -INF]], g0),
             ([0.0, -2.0], [[0.0, 0.0]], [NAN, 5.0])]
    for agent, obs, g in cases:
        u, info = step(comp, jnp.asarray(agent), jnp.asarray(obs), jnp.asarray(g))
        assert np.all(np.isfinite(np.asarray(u))) and float(jnp.linalg.norm(u)) <= 1.0 + 1e-5, (agent, obs, g)
        for leaf in jax.tree.leaves(info):
            assert np.all(np.isfinite(np.asarray(leaf, float))), (agent, obs, g)
        assert not bool(info.feasible), (agent, obs, g)
    u, _ = step(comp, jnp.asarray([NAN, 0.0]), jnp.zeros((1, 2)), jnp.asarray(g0))
    np.testing.assert_array_equal(np.asarray(u), 0.0)
    # a model that does not implement the ValueModel interface is refused by name
    with pytest.raises(ValueError, match="ValueModel"):
        Cm.ElementSpec(eqx.tree_at(lambda t: t.model, car, object()))
    # a model output that is NaN inside the trusted disc: the row is out, and flagged
    nan_car = eqx.tree_at(lambda t: t.model, car, NanInside())
    comp = Cm.make_composer([specs[0], Cm.ElementSpec(nan_car)])
    u, info = step(comp, jnp.asarray([0.5, 0.0]), jnp.zeros((1, 2)), jnp.asarray(g0))
    assert np.all(np.isfinite(np.asarray(u))) and not bool(info.feasible) and not bool(info.active[0])


def test_oracle_flags_non_finite_states():
    """The oracle baseline: a NaN agent made every row inactive and the step was reported
    feasible (u = 0); now it is flagged."""
    from hjb_jax.compose.oracle import make_oracle, oracle_step
    from hjb_jax.scenarios.street import StreetCrossing, street_scene

    scene = street_scene(StreetCrossing(cars_per_lane=1, car_gap=20.0))
    orc = make_oracle(scene)
    cars, step = scene.base_positions, jax.jit(oracle_step)
    u, info = step(orc, jnp.asarray([NAN, 0.0]), cars)
    assert np.all(np.isfinite(np.asarray(u))) and not bool(info.feasible)
    u, info = step(orc, jnp.asarray([0.0, 0.0]), cars)
    assert bool(info.feasible)


def test_qcqp_flags_non_finite_rows():
    """qcqp.solve: a NaN/inf normal or a NaN offset is left out and flagged; a NaN target
    gives converged False; u_max = inf gives u = 0, feasible False. Before the fix these
    returned NaN."""
    s = jax.jit(qcqp.solve)
    G, h = jnp.asarray([[1.0, 0.0], [NAN, 1.0]]), jnp.asarray([0.5, 0.0])
    out = s(jnp.asarray([2.0, 0.0]), G, h, 1.0)
    np.testing.assert_allclose(out.u, [0.5, 0.0], atol=1e-6)  # the valid row still holds
    assert not bool(out.feasible) and np.isfinite(float(out.violation))
    out = s(jnp.asarray([2.0, 0.0]), jnp.asarray([[1.0, 0.0], [0.0, 1.0]]), jnp.asarray([0.5, NAN]), 1.0)
    assert not bool(out.feasible) and np.all(np.isfinite(out.u))
    out = s(jnp.asarray([NAN, 0.0]), G[:1], h[:1], 1.0)
    assert not bool(out.converged) and np.all(np.isfinite(out.u))
    out = s(jnp.asarray([2.0, 0.0]), G[:1], h[:1], INF)
    assert not bool(out.feasible) and np.all(np.asarray(out.u) == 0.0)


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    d = tmp_path_factory.mktemp("prim")
    save_primitive(d, gp_primitive())
    return d


@pytest.mark.parametrize("edit,needle", [
    (lambda m: m.update(u_max=-1.0), "u_max must be > 0"),
    (lambda m: m.update(domain_radius=0.0), "domain_radius must be > 0"),
    (lambda m: m.update(discount=-0.5), "discount must be >= 0"),
    (lambda m: m["cost"].update(q=float("nan")), "cost.q must be >= 0"),
    (lambda m: m.update(velocity=[float("inf"), 0.0]), "velocity must be finite"),
    (lambda m: m.update(u_max="fast"), "u_max must be a number"),
])
def test_load_primitive_checks_ranges(saved, tmp_path, edit, needle):
    import shutil

    d = tmp_path / "p"
    shutil.copytree(saved, d)
    meta = json.loads((d / "primitive.json").read_text())
    edit(meta)
    (d / "primitive.json").write_text(json.dumps(meta))
    with pytest.raises(PrimitiveLoadError, match=needle):
        load_primitive(d)


def test_load_primitive_refuses_nan_weights(tmp_path):
    p = gp_primitive()
    p = eqx.tree_at(lambda t: t.model.mu_u, p, p.model.mu_u.at[0, 0].set(jnp.inf))
    save_primitive(tmp_path, p)
    with pytest.raises(PrimitiveLoadError, match="NaN or inf weights"):
        load_primitive(tmp_path)
    assert math.isfinite(float(load_primitive_ok(tmp_path.parent, gp_primitive()).u_max))


def load_primitive_ok(root, prim):
    d = root / "ok"
    save_primitive(d, prim)
    return load_primitive(d)


# ----------------------------------------------------------------------------- CLI
@pytest.mark.parametrize("args,needle,warns", [
    (["element.width=-1"], "element.width must be > 0 (got -1", 0),
    # speed >= u_max warns (one "warning:" line each), then the error stops the run
    (["element.velocity=[1.5,0]", "env.explore_u_max=5", "model.spacing=-1"], "model.spacing must be > 0", 1),
])
def test_cli_exit_2_with_one_error_line(tmp_path, args, needle, warns):
    r = subprocess.run([sys.executable, "-m", "hjb_jax.cli.train", f"out_dir={tmp_path}/x", *args],
                       capture_output=True, text=True, timeout=120, check=False)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1 + warns, r.stderr
    assert all(ln.startswith("warning: ") and "cannot outrun" in ln for ln in lines[:warns]), r.stderr
    assert lines[-1].startswith("error: ") and needle in lines[-1], r.stderr
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "x").exists()  # what Hydra wrote for the refused config is removed


@pytest.mark.parametrize("finished", [True, False])
def test_cli_refused_config_keeps_an_existing_run(tmp_path, finished):
    """A refused config run into the directory of a finished run, or of an interrupted one (a
    checkpoint and a job log, no primitive yet), removes nothing of it."""
    d = tmp_path / "run"
    if finished:
        save_primitive(d, gp_primitive())
    (d / "train_state").mkdir(parents=True)
    (d / "train_state" / "latest.json").write_text("{}")
    (d / "train.log").write_text("earlier run\n")
    r = subprocess.run([sys.executable, "-m", "hjb_jax.cli.train", f"out_dir={d}", "element.width=-1"],
                       capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 2, r.stderr
    assert (d / "train_state" / "latest.json").is_file()
    assert (d / "train.log").read_text().startswith("earlier run")
    if finished:
        load_primitive(d)


def test_set_path_sets_nested_keys_and_names_unknown_ones():
    cfg = C.TrainConfig()
    C.set_path(cfg, "trainer.subsolution.ridge", 0.5)
    assert cfg.trainer.subsolution.ridge == 0.5
    with pytest.raises(C.ConfigError, match="unknown config key 'trainer.subsolution.rige'"):
        C.set_path(cfg, "trainer.subsolution.rige", 1.0)
    with pytest.raises(C.ConfigError, match="unknown config key 'trainr'"):
        C.set_path(cfg, "trainr.ridge", 1.0)


def test_config_diff_names_keys_and_values():
    a = C.to_dict(C.TrainConfig())
    b = C.to_dict(C.TrainConfig())
    b["trainer"]["first_order"]["lr"] = 0.5
    b["element"]["width"] = 3.0
    b["out_dir"] = "elsewhere"
    assert C.diff(a, a) == []
    lr = a["trainer"]["first_order"]["lr"]
    assert C.diff(a, b, ignore={"out_dir"}) == [("element.width", 4.0, 3.0), ("trainer.first_order.lr", lr, 0.5)]
    assert ("out_dir", a["out_dir"], "elsewhere") in C.diff(a, b)


@pytest.mark.parametrize("setting", ["DIR", "off", None])
def test_cli_compile_cache_is_opt_in_and_keyed_by_cpu(tmp_path, setting):
    import os

    d = tmp_path / "xla"
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", "HJB_JAX_CACHE")}
    if setting is not None:
        env["HJB_JAX_CACHE"] = str(d) if setting == "DIR" else setting
    code = ("import hjb_jax, jax, jax.numpy as jnp, os\nfrom hjb_jax.cli import compile_cache\n"
            "print(compile_cache())\nprint(os.environ.get('TF_CPP_MIN_LOG_LEVEL'))\n"
            "jax.jit(lambda x: jnp.sin(x) * 2)(jnp.ones(3)).block_until_ready()\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env,
                       check=False)
    assert r.returncode == 0, r.stderr
    used, level = r.stdout.strip().splitlines()[-2:]
    if setting == "DIR":
        key = Path(used)
        assert key.parent == d and key.name.startswith(__import__("platform").machine() + "-")
        assert any(key.iterdir()) and level == env.get("TF_CPP_MIN_LOG_LEVEL", "3")
    else:
        assert used == "None" and not d.exists()
