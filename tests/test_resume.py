"""Train-state checkpoints: SIGKILL + resume reproduces an uninterrupted run; NaN stops keep
the last good checkpoint; corrupted, wrong-version and mismatched checkpoints are refused."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_jax import config as C
from hjb_jax.learn.train import TrainingDiverged, TrainState
from hjb_jax.primitive.core import load_primitive
from hjb_jax.runs.checkpoint import CheckpointError, latest_meta, load_train_state, save_train_state

ROOT = Path(__file__).resolve().parents[1]
# A small multi-epoch MLP run (Adam): 200 epochs, a checkpoint every 10.
ARGS = ["model=mlp", "trainer=mlp_adam", "trainer.epochs=200", "trainer.n_envs=32", "trainer.n_steps=8",
        "trainer.chunk=10",
        "checkpoint_every=10", "progress=false", "figures=false", "reference=none"]


def _train(out: Path, *extra: str, wait: bool = True, cache: Path | None = None):
    """``hjb-train ARGS`` into ``out``; with ``cache``, the CLI's opt-in compilation cache there
    (``HJB_JAX_CACHE``), so that runs of the same programs after the first skip XLA's compiles."""
    cmd = [sys.executable, "-m", "hjb_jax.cli.train", *ARGS, f"out_dir={out}", *extra]
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", "HJB_JAX_CACHE")}
    if cache is not None:
        env["HJB_JAX_CACHE"] = str(cache)
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    if wait:
        o, e = p.communicate(timeout=300)
        assert p.returncode == 0, e[-2000:]
    return p


def _leaves(d: Path):
    return [np.asarray(v) for v in jax.tree.leaves(load_primitive(d).model) if hasattr(v, "shape")]


def _history(d: Path):
    return [json.loads(line) for line in (d / "history.jsonl").read_text().splitlines()]


def test_sigkill_then_resume_matches_uninterrupted(tmp_path):
    """The three runs share one compilation cache (the resumed and the uninterrupted run load the
    killed run's programs instead of compiling them again: measured on one core, 101 s -> 67 s);
    a cached program is the compiled program itself, so the comparison is unchanged."""
    full, killed, cache = tmp_path / "full", tmp_path / "killed", tmp_path / "xla"
    p = _train(killed, wait=False, cache=cache)
    marker = killed / "train_state" / "latest.json"
    deadline = time.time() + 240
    while not marker.exists() and time.time() < deadline and p.poll() is None:
        time.sleep(0.02)
    os.kill(p.pid, signal.SIGKILL)
    p.communicate()
    meta = latest_meta(killed)
    assert meta is not None, "no checkpoint appeared before the kill"
    assert meta["epoch"] < 200, "the run finished before it could be killed: the test would be vacuous"
    assert not (killed / "primitive.json").exists()
    _train(killed, "resume=true", cache=cache)
    _train(full, cache=cache)
    a, b = _leaves(full), _leaves(killed)
    assert len(a) == len(b) > 0
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    ha, hb = _history(full), _history(killed)
    assert [r["epoch"] for r in hb] == list(range(200))
    assert [r["loss"] for r in ha] == [r["loss"] for r in hb]


def test_nan_stops_with_epoch_and_term_and_keeps_checkpoint(tmp_path):
    out = tmp_path / "nan"
    cmd = [sys.executable, "-m", "hjb_jax.cli.train", "model=mlp", "trainer.rule=sgd", "trainer.first_order.lr=1e12",
           "trainer.first_order.lr_end=1e12", "trainer.epochs=40", "trainer.n_envs=16", "trainer.n_steps=8",
           "trainer.chunk=1", "checkpoint_every=1", "progress=false", "figures=false", f"out_dir={out}"]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 3, r.stderr[-2000:]
    err = [line for line in r.stderr.splitlines() if line.startswith("error:")]
    assert len(err) == 1 and "Traceback" not in r.stderr
    assert "at epoch 1 " in err[0] and "loss" in err[0] and "1 epochs done" in err[0]
    meta = latest_meta(out)
    assert meta["epoch"] == 1
    cfg = C.TrainConfig()
    cfg.model.type, cfg.trainer.rule = "mlp", "sgd"
    like = TrainState(C.build_model(cfg), C.build_rule(cfg).init(C.build_model(cfg)),
                      jnp.asarray(0, jnp.int32))
    state, _ = load_train_state(out, like)
    assert int(state.epoch) == 1
    assert all(bool(jnp.all(jnp.isfinite(v))) for v in jax.tree.leaves(state.model) if hasattr(v, "dtype")
               and jnp.issubdtype(v.dtype, jnp.floating))


def _state(seed=0):
    cfg = C.TrainConfig()
    cfg.model.type = "mlp"
    m = C.build_model(cfg, key=jax.random.PRNGKey(seed))
    return TrainState(m, C.build_rule(cfg).init(m), jnp.asarray(7, jnp.int32)), C.to_dict(cfg)


def test_roundtrip_and_refusals(tmp_path):
    st, cfg = _state()
    save_train_state(tmp_path, st, config=cfg)
    back, meta = load_train_state(tmp_path, _state(1)[0], config=cfg)
    assert int(back.epoch) == 7 and meta["epoch"] == 7
    for x, y in zip(jax.tree.leaves(st), jax.tree.leaves(back)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # A run config that changes the parameters is refused, naming the key; out_dir/progress are not.
    other = json.loads(json.dumps(cfg))
    other["trainer"]["first_order"]["lr"] = 0.5
    other["out_dir"] = "elsewhere"
    with pytest.raises(CheckpointError, match="trainer.first_order.lr"):
        load_train_state(tmp_path, st, config=other)
    ok = json.loads(json.dumps(cfg))
    ok["out_dir"], ok["progress"] = "elsewhere", False
    load_train_state(tmp_path, st, config=ok)
    # Wrong structure (a GP state into an MLP checkpoint).
    gp_cfg = C.TrainConfig()
    gp = C.build_model(gp_cfg)
    with pytest.raises(CheckpointError, match="arrays"):
        load_train_state(tmp_path, TrainState(gp, (), jnp.asarray(0, jnp.int32)))


def test_corrupted_truncated_and_wrong_version(tmp_path):
    st, cfg = _state()
    d = save_train_state(tmp_path, st, config=cfg)
    latest = tmp_path / "train_state" / "latest.json"
    meta = json.loads(latest.read_text())
    latest.write_text(json.dumps({**meta, "format_version": 99}))
    with pytest.raises(CheckpointError, match="format_version 99"):
        load_train_state(tmp_path, st)
    latest.write_text('{"format_version": 1, "epo')
    with pytest.raises(CheckpointError, match="corrupted JSON"):
        load_train_state(tmp_path, st)
    latest.write_text(json.dumps(meta))
    for f in d.rglob("*"):
        if f.is_file() and f.stat().st_size > 64:
            f.write_bytes(f.read_bytes()[: f.stat().st_size // 3])
    with pytest.raises(CheckpointError):
        load_train_state(tmp_path, st)
    (tmp_path / "train_state" / "latest.json").unlink()
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_train_state(tmp_path, st)


def test_diverged_names_first_bad_epoch():
    from hjb_jax.learn.train import _check_finite

    st, _ = _state()
    infos = {"loss": np.array([1.0, 2.0, np.nan, np.inf]), "contact": np.array([0.0, np.inf, 0.0, 0.0])}
    with pytest.raises(TrainingDiverged, match=r"at epoch 11 \(terms: contact\)"):
        _check_finite(st, infos, 10)
    _check_finite(st, {"loss": np.ones(3)}, 0)
