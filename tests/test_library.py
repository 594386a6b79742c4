"""The primitive library: index/list by name, resolve for hjb-compose, clear errors."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import pytest

from hjb_jax.cli.library import main as library_main
from hjb_jax.element.cost import Cost
from hjb_jax.element.geometry import make_shape
from hjb_jax.models.gp import GPModel, disc_base_points
from hjb_jax.primitive import library as L
from hjb_jax.primitive.core import Primitive, save_primitive


def _prim(width, height, velocity, kind, seed):
    base = disc_base_points(3.0, 1.0)
    m = GPModel(base, 0.75)
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    m = m.with_heads(critic_head=jax.random.uniform(k1, (m.n_base,)),
                     actor_head=0.1 * jax.random.normal(k2, (m.n_base, 2)))
    shape = make_shape("rectangle", width=width, height=height)
    return Primitive(model=m, shape=shape, velocity=jnp.asarray(velocity, jnp.float32), cost=Cost(0.5),
                     discount=jnp.float32(0.0), domain_radius=jnp.float32(5.5), u_max=jnp.float32(1.0),
                     kind=kind)


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    root = tmp_path_factory.mktemp("lib")
    save_primitive(root / "goal", _prim(2, 2, (0, 0), "goal", 0),
                   metrics={"value_rel_rmse": 0.05, "policy_cosine": 0.98, "train_seconds": 12.0})
    save_primitive(root / "sweep" / "0-car", _prim(4, 2, (0.8, 0), "obstacle", 1),
                   metrics={"value_rel_rmse": 0.06, "policy_cosine": 0.97})
    (root / "broken").mkdir()
    (root / "broken" / "primitive.json").write_text("{not json")
    (root / "notes").mkdir()  # a directory without a primitive is ignored
    return root


def test_index_lists_every_primitive_with_metrics(lib, capsys):
    entries = L.index(lib)
    assert [e["name"] for e in entries] == ["goal", "sweep/0-car"]
    car = entries[1]
    assert car["shape"] == "rectangle 4x2" and car["velocity"] == [pytest.approx(0.8), 0.0]
    assert car["model"] == "gp" and car["kind"] == "obstacle" and car["metrics"]["policy_cosine"] == 0.97
    on_disk = json.loads((lib / L.INDEX).read_text())
    assert [e["name"] for e in on_disk["primitives"]] == ["goal", "sweep/0-car"]
    assert len(on_disk["problems"]) == 1 and on_disk["problems"][0].startswith("broken:")
    assert library_main(["list", str(lib)]) == 0
    out, err = capsys.readouterr()
    lines = out.splitlines()
    assert lines[0].split()[:3] == ["name", "kind", "shape"]
    assert any(ln.startswith("sweep/0-car") and "0.970" in ln for ln in lines)
    assert "2 primitive(s)" in out and "warning: broken" in err


def test_resolve_and_errors(lib, capsys):
    assert L.resolve(lib, "sweep/0-car") == (lib / "sweep" / "0-car").resolve()
    with pytest.raises(L.LibraryError, match=r"no primitive named 'car'.*available: goal, sweep/0-car"):
        L.resolve(lib, "car")
    with pytest.raises(L.LibraryError, match="outside the library"):
        L.resolve(lib, "../..")
    with pytest.raises(L.LibraryError, match="not a directory"):
        L.scan(lib / "nope")
    assert library_main(["list", str(lib / "nope")]) == 2
    assert "error:" in capsys.readouterr().err


def test_compose_takes_primitives_by_name(lib):
    from hjb_jax.checks import ConfigError
    from hjb_jax.config.compose import ComposeConfig
    from hjb_jax.runs.compose import build_controller
    from hjb_jax.scenarios.street import street_scene

    cfg = ComposeConfig(library=str(lib), goal="goal", obstacle="sweep/0-car")
    scene = street_scene(cfg.scenario)
    composer = build_controller(cfg, scene)
    assert composer is not None
    cfg.obstacle = "car"
    with pytest.raises(ConfigError, match="no primitive named 'car'"):
        build_controller(cfg, scene)


@pytest.mark.slow
def test_multirun_writes_one_primitive_per_job(tmp_path):
    """``hjb-train --multirun`` (joblib launcher) writes each job into its own sweep sub-directory."""
    import subprocess
    import sys
    from pathlib import Path

    cmd = [sys.executable, "-m", "hjb_jax.cli.train", "--multirun", "element.velocity=[0,0],[0.4,0]",
           "model=mlp", "trainer=mlp_adam", "trainer.epochs=2", "trainer.n_envs=16", "trainer.n_steps=8",
           "trainer.chunk=1",
           "progress=false", "figures=false", f"hydra.sweep.dir={tmp_path}"]
    r = subprocess.run(cmd, cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    entries = L.index(tmp_path)
    assert [e["name"] for e in entries] == ["0-rectangle-mlp", "1-rectangle-mlp"]
    assert [e["velocity"] for e in entries] == [[0.0, 0.0], [pytest.approx(0.4), 0.0]]
