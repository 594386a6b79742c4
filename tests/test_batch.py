"""Batched training: one vmapped program for B elements equals B separate runs."""

from __future__ import annotations

import copy

import jax
import numpy as np
import pytest

from hjb_jax.config import schema as C
from hjb_jax.runs.pipeline import run, run_batch
from hjb_jax.primitive.core import load_primitive


def _mlp_cfg(width, velocity=(0.0, 0.0)):
    cfg = C.TrainConfig()
    cfg.model.type = "mlp"
    cfg.model.width = 16
    cfg.trainer = C.TrainerConfig(name="mlp_adam", rule="adam", epochs=20, n_envs=32, n_steps=8, chunk=10, lr=3e-3,
                                  w_residual=0.0, w_actor_residual=1.0, w_subsolution=10.0, w_positivity=10.0,
                                  push_start=1.0, push_end=0.01)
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
