"""The wheel works outside the checkout (issue #13): ``python -m build`` it, install it into a
fresh venv, and run ``hjb-train``, ``hjb-compose`` and ``hjb-library`` from an empty directory.

The fresh venv gets the wheel with ``pip install --no-deps`` and a ``.pth`` file listing this
interpreter's site-packages, so that jax and the other dependencies resolve without a download.
A plain path in a ``.pth`` is appended to ``sys.path`` without running the ``.pth`` files there,
so the editable install of the checkout (a finder installed by such a file) stays out, and
``hjb_jax`` comes from the wheel: ``test_hjb_jax_comes_from_the_wheel`` checks it.
Also run by ``make wheel-test``.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT = 120  # seconds per command; the whole module takes about 35 s on 2 cores

# the default model (the sparse B-spline critic) on a coarse grid and a few thousand transitions
# (40 envs x 50 steps): seconds, not minutes
TINY_TRAIN = ["trainer.n_envs=40", "trainer.n_steps=50", "model.knot_spacing=1.0", "model.refine=1",
              "trainer.posterior.error_field=false",  # the field is tested in test_posterior; ~9 s here
              "figures=false", "progress=false"]


def _run(cmd, cwd, env, timeout=TIMEOUT):
    r = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{' '.join(map(str, cmd))}: exit {r.returncode}\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
    return r


class Installed:
    """A fresh venv at ``root/venv`` holding the wheel: ``bin`` (its scripts), ``site`` (its
    site-packages), ``empty`` (an empty working directory) and ``env`` (os.environ without
    PYTHONPATH, so that nothing but the .pth file points back at the checkout's venv)."""

    def __init__(self, root: Path):
        self.root, self.bin, self.empty = root, root / "venv" / "bin", root / "empty"
        self.env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
        venv.EnvBuilder(with_pip=False).create(root / "venv")
        self.empty.mkdir()
        self.site = Path(self.run("python", "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])")
                         .stdout.strip())

    def run(self, script: str, *args, **kw):
        return _run([self.bin / script, *args], cwd=self.empty, env=self.env, **kw)


def build_wheel(out: Path) -> Path:
    """``python -m build --wheel`` from a copy of the sources (setuptools writes build/ and
    hjb_jax.egg-info/ next to pyproject.toml, and the checkout is shared), without isolation:
    the build backend is the one installed here by the dev extra, so no download."""
    if importlib.util.find_spec("build") is None:
        pytest.fail("needs the build package (the dev extra): pip install -e '.[dev]'")
    src = out / "src"
    src.mkdir()
    for f in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / f, src / f)
    shutil.copytree(ROOT / "hjb_jax", src / "hjb_jax", ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    _run([sys.executable, "-m", "build", "--wheel", "--no-isolation", "--outdir", out / "dist", src],
         cwd=out, env=os.environ)
    (wheel,) = (out / "dist").glob("hjb_jax-*.whl")
    return wheel


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Installed:
    tmp = tmp_path_factory.mktemp("wheel")
    wheel = build_wheel(tmp)
    inst = Installed(tmp)
    _run([sys.executable, "-m", "pip", "--python", inst.bin / "python", "install", "--quiet", "--no-deps",
          "--no-index", wheel], cwd=tmp, env=inst.env)
    deps = dict.fromkeys(sysconfig.get_paths()[k] for k in ("purelib", "platlib"))  # in order, once each
    (inst.site / "_hjb_jax_test_deps.pth").write_text("".join(f"{d}\n" for d in deps))
    return inst


def test_hjb_jax_comes_from_the_wheel(installed):
    r = installed.run("python", "-c", "import json, hjb_jax, hjb_jax.cli as c; "
                      "print(json.dumps([hjb_jax.__file__, c.TRAIN_CONF_DIR, c.COMPOSE_CONF_DIR]))")
    module, train_conf, compose_conf = map(Path, json.loads(r.stdout))
    assert module.is_relative_to(installed.site), module
    assert not module.is_relative_to(ROOT), module
    # the configs ship inside the package, nested groups included
    for f in ("config.yaml", "trainer/ppo.yaml", "model/mlp.yaml", "element/car.yaml", "cost/default.yaml",
              "hydra/trainer_model/ppo.yaml"):
        assert (train_conf / f).is_file(), f
    assert train_conf.is_relative_to(installed.site)
    assert (compose_conf / "compose.yaml").is_file() and (compose_conf / "scenario/street_crossing.yaml").is_file()


def test_help_from_an_empty_directory(installed):
    """Each CLI answers --help, and each lists its own config groups only: hjb-train's
    element/model/trainer/cost, not hjb-compose's scenario nor an internal group;
    hjb-compose's scenario and none of hjb-train's."""
    train = installed.run("hjb-train", "--help").stdout
    groups = train.split("== Configuration groups ==")[1].split("== Config ==")[0]
    for g in ("element: ", "model: ", "trainer: ", "cost: "):
        assert g in groups, groups
    assert "scenario" not in train and "trainer_model" not in train
    compose = installed.run("hjb-compose", "--help").stdout
    assert "scenario: clutter, crowd, dense_traffic, doorway, street_crossing" in compose
    for word in ("trainer", "element", "model"):
        assert word not in compose
    assert "usage: hjb-library" in installed.run("hjb-library", "--help").stdout


def test_train_and_list_a_primitive_from_an_empty_directory(installed, tmp_path):
    lib = tmp_path / "lib"
    r = installed.run("hjb-train", *TINY_TRAIN, f"out_dir={lib / 'rect'}")
    (metrics,) = [json.loads(ln) for ln in r.stdout.splitlines() if ln.startswith("{")]
    assert metrics["env_steps"] == 40 * 50
    assert (lib / "rect" / "primitive.json").is_file() and (lib / "rect" / "metrics.json").is_file()
    r = installed.run("hjb-library", "list", lib, "--json")
    assert [e["name"] for e in json.loads(r.stdout)["primitives"]] == ["rect"]
    # everything went to out_dir: Hydra's run directory is out_dir, and nothing lands in the cwd
    assert not any(installed.empty.iterdir()), sorted(p.name for p in installed.empty.iterdir())
