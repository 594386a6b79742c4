"""Batched training: one vmapped program for B elements equals B separate runs."""

from __future__ import annotations

import copy

import jax
import numpy as np
import pytest

from hjb_jax import config as C
from hjb_jax.learn.rules import FirstOrderSettings
from hjb_jax.primitive.core import load_primitive
from hjb_jax.reference import exact as ref
from hjb_jax.runs.pipeline import run, run_batch


def _mlp_cfg(width, velocity=(0.0, 0.0)):
    cfg = C.TrainConfig()
    cfg.model.type = "mlp"
    cfg.model.width = 16
    fo = FirstOrderSettings(lr=3e-3, w_residual=0.0, w_actor_residual=1.0, w_subsolution=10.0, w_positivity=10.0,
                            push_start=1.0, push_end=0.01)
    cfg.trainer = C.TrainerConfig(name="mlp_adam", rule="adam", epochs=20, n_envs=32, n_steps=8, chunk=10,
                                  first_order=fo)
    cfg.element.width = width
    cfg.element.velocity = list(velocity)
    cfg.progress = cfg.figures = False
    cfg.reference = "none"
    return cfg


@pytest.mark.parametrize("method", ["vmap", "map"])
def test_batch_equals_separate_runs(tmp_path, method):
    cfgs = [_mlp_cfg(4.0), _mlp_cfg(2.5, (0.4, 0.0)), _mlp_cfg(3.0, (0.0, -0.8))]
    outs = [tmp_path / f"b{i}" for i in range(3)]
    ms = run_batch(cfgs, outs, batch_method=method)
    assert ms[0]["batch_method"] == method
    assert [m["batch_size"] for m in ms] == [3, 3, 3]
    for i in (0, 2):
        run(copy.deepcopy(cfgs[i]), tmp_path / f"s{i}")
        a = jax.tree.leaves(load_primitive(outs[i]).model)
        b = jax.tree.leaves(load_primitive(tmp_path / f"s{i}").model)
        for x, y in zip(a, b):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=2e-4, atol=2e-5)
    p1 = load_primitive(outs[1])
    assert float(p1.shape.width) == 2.5 and np.allclose(p1.velocity, [0.4, 0.0])
    assert (outs[1] / "history.jsonl").read_text().count("\n") == 20


def _gp_cfg(small_cfg, width, velocity=(0.0, 0.0)):
    """The default rule (maximal_subsolution) and GP model at a CI budget: 3,000 transitions,
    base points 1 m apart (137 of them), smaller QP row blocks, a 4 m evaluation disc."""
    return small_cfg(**{"trainer.n_envs": 100, "trainer.n_steps": 30, "trainer.subsolution.n_positivity": 300,
                        "trainer.subsolution.max_contacts": 500, "model.spacing": 1.0, "env.eval_radius": 4.0,
                        "discount": 0.0, "element.width": width, "element.velocity": list(velocity)})


@pytest.fixture(scope="module")
def gp_separate(small_cfg, tmp_path_factory):
    """Two elements (a static 4 x 2 rectangle, a 2.5 x 2 one moving at 0.6), each run alone."""
    cfgs = [_gp_cfg(small_cfg, 4.0), _gp_cfg(small_cfg, 2.5, (0.6, 0.0))]
    root = tmp_path_factory.mktemp("gp_separate")
    outs = [root / f"s{i}" for i in range(len(cfgs))]
    return cfgs, outs, [run(copy.deepcopy(c), o) for c, o in zip(cfgs, outs)]


# Metrics that depend on the critic only, and those that also depend on the actor.
CRITIC_METRICS = ("value_rel_rmse", "value_min", "qp_converged", "qp_gap", "qp_dual")
ACTOR_METRICS = ("policy_cosine", "policy_rel_error", "hjb_residual", "final_loss")


@pytest.mark.parametrize("method", ["map", "vmap"])
def test_gp_batch_equals_separate_runs(gp_separate, tmp_path, method):
    """run_batch with the default QP rule gives each element the V, u* and metrics of its own run.

    Tolerances (float32). ``map`` runs the per-element program in a loop: measured bit-equal, so
    1e-6. ``vmap`` batches the linear algebra: the critic QP still agrees bit for bit (V measured
    equal; bar 1e-5), but the actor's 8 Levenberg-Marquardt steps (a 274 x 274 solve with damping
    1e-3 of the mean curvature) amplify the batched solver's different rounding: measured
    |du| median 1.3e-5, max 1.7e-2 (where the data are sparse, at 4-5 m), actor-dependent
    metrics within 2e-3 relative. Bars: median 1e-4, max 5e-2, 1e-2 relative. A mix-up of
    elements (another element's data, task or shape) changes V by O(1)."""
    cfgs, souts, separate = gp_separate
    outs = [tmp_path / f"b{i}" for i in range(len(cfgs))]
    batch = run_batch(copy.deepcopy(cfgs), outs, batch_method=method)
    assert [m["batch_method"] for m in batch] == [method] * 2 and [m["batch_size"] for m in batch] == [2, 2]
    exact = method == "map"
    for b, s, bo, so in zip(batch, separate, outs, souts):
        pb, ps = load_primitive(bo), load_primitive(so)
        assert float(pb.shape.width) == float(ps.shape.width)
        np.testing.assert_array_equal(np.asarray(pb.velocity), np.asarray(ps.velocity))
        x = ref.evaluation_grid(ps.shape, 5.0, spacing=0.1)
        Vs, Vb = np.asarray(ps.value(x)), np.asarray(pb.value(x))
        assert np.ptp(Vs) > 5.0  # a real value function, not a constant
        np.testing.assert_allclose(Vb, Vs, rtol=0, atol=1e-6 if exact else 1e-5)
        du = np.linalg.norm(np.asarray(pb.policy(x)) - np.asarray(ps.policy(x)), axis=-1)
        assert du.max() <= (1e-6 if exact else 5e-2) and np.median(du) <= (1e-6 if exact else 1e-4), \
            (du.max(), np.median(du))
        assert b["reference"] == s["reference"] and b["eval_points"] == s["eval_points"]
        assert b["env_steps"] == s["env_steps"] == 3000
        for k in CRITIC_METRICS + ACTOR_METRICS:
            tol = 1e-6 if exact or k in CRITIC_METRICS else 1e-2
            assert b[k] == pytest.approx(s[k], rel=tol, abs=1e-7), (k, b[k], s[k])


def test_batch_refuses_mixed_configs(tmp_path):
    a, b = _mlp_cfg(4.0), _mlp_cfg(3.0)
    b.discount = 0.0
    with pytest.raises(C.ConfigError, match="discount"):
        run_batch([a, b], [tmp_path / "a", tmp_path / "b"])
    c = _mlp_cfg(3.0)
    c.element.kind = "circle"
    with pytest.raises(C.ConfigError, match="element.kind"):
        run_batch([a, c], [tmp_path / "a", tmp_path / "c"])
    with pytest.raises(C.ConfigError, match="distinct output"):
        run_batch([a, _mlp_cfg(3.0)], [tmp_path / "a", tmp_path / "a"])
