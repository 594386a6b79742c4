"""``hjb-train resume_from=DIR`` (issue 16 item 5; hjb_jax.runs.continual): end to end through
``hjb_jax.runs.pipeline.run``. Run A keeps its memory (seed 0), run B merges its own batch (seed 1)
into it; B's critic is checked against the maximal subsolution fitted in-process on the union of
the two batches, drawn as the pipeline draws them. Then the refusals, each naming what is wrong."""

from __future__ import annotations

import json
import shutil

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_jax import config as C
from hjb_jax.cli.train import train_config
from hjb_jax.learn.subsolution import critic_qp
from hjb_jax.primitive.core import load_primitive
from hjb_jax.runs import continual
from hjb_jax.runs.batches import last_epoch_batch
from hjb_jax.runs.continual import load_memory
from hjb_jax.runs.pipeline import run

ARGS = ["model.knot_spacing=0.8", "model.refine=1", "trainer.n_envs=100", "figures=false", "progress=false",
        "reference=none"]
# Both solves at interior-point tolerance 1e-9 (the merge's MERGE_TOL, patched here). The QP is nearly
# an LP (ridge ~5e-3 of the objective's scale), so points within tol of the optimal objective lie
# within about sqrt(2 tol / ridge) of the optimum: at the fit's 1e-5 that left V ~3e-3 of max V
# from it on either side, at 1e-7 up to 1.5e-4 (measured on this union), over the 1e-4 bar below.
TOL = 1e-9


def _cfg(*extra):
    return train_config([*ARGS, *extra])[0]


def _f64(t):
    return jax.tree.map(lambda a: a.astype(jnp.float64) if eqx.is_inexact_array(a) else a, t)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("resume_from")
    a, b = root / "a", root / "b"
    ma = run(_cfg("trainer.keep_memory=true", "seed=0", "trainer.posterior.enabled=false"), a)
    with pytest.MonkeyPatch.context() as mp, pytest.warns(UserWarning, match="posterior"):
        mp.setattr(continual, "MERGE_TOL", TOL)
        mb = run(_cfg(f"resume_from={a}", "seed=1"), b)
    return dict(root=root, a=a, b=b, ma=ma, mb=mb)


def test_resumed_critic_is_the_batch_maximal_subsolution_on_the_union(runs):
    a, b, mb = runs["a"], runs["b"], runs["mb"]
    cfg = _cfg("seed=0")
    built = C.build(C.validate(cfg))
    ta, tb = last_epoch_batch(cfg, built), last_epoch_batch(_cfg("seed=1"), built)
    union = jax.tree.map(lambda u, v: jnp.concatenate([u, v]), ta, tb)
    s = cfg.trainer.subsolution

    @eqx.filter_jit
    def fit(m, tr, task):
        z, res, _ = critic_qp(m, tr, task, s.ridge, s.qp_iters, s.n_positivity, s.max_contacts, tol=TOL)
        return m.with_heads(critic_head=z), res.converged

    with jax.enable_x64(True):
        batch, ok = fit(_f64(built.model), _f64(union), _f64(built.task))
        vb = np.asarray(batch.value(_f64(union.x)))
    assert bool(ok)
    pa, pb = load_primitive(a), load_primitive(b)
    va, vm = np.asarray(pa.model.value(union.x)), np.asarray(pb.model.value(union.x))
    vmax = np.max(np.abs(vb))
    err = np.max(np.abs(vm - vb)) / vmax
    print(f"merged V against the batch on the union: {err:.3g} of max V {vmax:.3g}")
    assert vmax > 1.0 and err < 1e-4, err
    # the comparison has power: A's fit (one batch) is far from the union's
    assert np.max(np.abs(va - vb)) / vmax > 10 * err
    # what the resumed run reports and writes
    n = int(ta.x.shape[0])
    assert mb["merged_transitions"] == 2 * n and mb["env_steps"] == n and mb["qp_converged"] == 1.0
    assert mb["resumed_from"] == str(a.absolute()) and mb["posterior"].startswith("not built (resume_from")
    assert pb.posterior is None and runs["ma"]["memory_transitions"] == n
    mem, meta = load_memory(b)
    assert meta["seeds"] == [0, 1] and float(mem.count) == 2 * n and mem.feature_sum.dtype == jnp.float64
    assert json.loads((b / "metrics.json").read_text())["merged_transitions"] == 2 * n


def test_same_seed_warns(runs, tmp_path, monkeypatch):
    class Stop(Exception):
        pass

    def stop(*args, **kw):
        raise Stop

    monkeypatch.setattr(continual, "merge", stop)  # the warning comes before the merge: no need to run it
    with pytest.warns(UserWarning, match="seed=0 is a seed the memory already holds"), pytest.raises(Stop):
        run(_cfg(f"resume_from={runs['a']}", "seed=0"), tmp_path / "c")


def test_refusals_name_the_problem(runs, tmp_path):
    a = runs["a"]
    bare = tmp_path / "bare"  # a primitive without its memory
    shutil.copytree(a, bare)
    (bare / "memory.json").unlink()
    with pytest.raises(C.ConfigError, match="trainer.keep_memory=true"):
        run(_cfg(f"resume_from={bare}", "seed=1"), tmp_path / "o1")
    with pytest.raises(C.ConfigError, match="no such directory"):
        run(_cfg(f"resume_from={tmp_path / 'missing'}", "seed=1"), tmp_path / "o2")
    (tmp_path / "empty").mkdir()
    with pytest.raises(C.ConfigError, match="not a primitive"):
        run(_cfg(f"resume_from={tmp_path / 'empty'}", "seed=1"), tmp_path / "o3")
    with pytest.raises(C.ConfigError, match="differs from the stored run in shape"):
        run(_cfg(f"resume_from={a}", "seed=1", "element.width=3.0"), tmp_path / "o4")
    with pytest.raises(C.ConfigError, match="differs from the stored run in model.*set model.knot_spacing to pin it"):
        run(_cfg(f"resume_from={a}", "seed=1", "model.knot_spacing=0.6"), tmp_path / "o5")
    with pytest.raises(C.ConfigError, match="differs from the stored run in subsolution.ridge"):
        run(_cfg(f"resume_from={a}", "seed=1", "trainer.subsolution.ridge=0.01"), tmp_path / "o6")


@pytest.mark.parametrize("extra,match", [
    (["resume=true"], "resume_from needs resume=false"),
    (["env.start=uncertainty"], "env.start=uncertainty needs|resume_from needs env.start=uniform"),
])
def test_resume_from_refuses_resume_and_guided_starts(extra, match):
    with pytest.raises(C.ConfigError, match=match):
        C.validate(_cfg("resume_from=/tmp/x", *extra))


@pytest.mark.parametrize("extra,match", [
    (["trainer.subsolution.actor=lm"], "actor=linear"),
    (["trainer.epochs=2"], "trainer.epochs=1"),
    (["model=gp", "trainer=default"], "actor=linear"),
    (["env.start=uncertainty"], "env.start=uniform"),
    (["model=mlp", "trainer=default", "trainer.subsolution.actor=linear"], "fixed basis"),
])
def test_keep_memory_refuses_what_the_memory_cannot_summarise(extra, match):
    with pytest.raises(C.ConfigError, match=match):
        C.validate(_cfg("trainer.keep_memory=true", *extra))
