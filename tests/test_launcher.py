"""``hjb-train --multirun`` through a cluster launcher: hydra-submitit-launcher's
``submitit_local``, which runs each job as its own submitit process, as ``submitit_slurm``
does on a cluster (the ``cluster`` extra; ``make test-launcher`` installs it and runs this).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("hydra_plugins.hydra_submitit_launcher", reason="needs pip install '.[cluster]'")

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_submitit_local_sweep_writes_one_primitive_per_job(tmp_path):
    from hjb_jax import load_primitive

    sweep = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "hjb_jax.cli.train", "--multirun", "hydra/launcher=submitit_local",
           "seed=0,1", "model=gp", "trainer.n_envs=40", "trainer.n_steps=50", "model.spacing=1.0", "figures=false",
           "progress=false", f"hydra.sweep.dir={sweep}", "hydra.launcher.timeout_min=10"]
    r = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    # train.py's _sweep_out_dir: each job writes into its own sweep sub-directory
    jobs = sorted(p for p in sweep.iterdir() if (p / "primitive.json").exists())
    assert [p.name for p in jobs] == ["0-rectangle-gp", "1-rectangle-gp"], sorted(sweep.iterdir())
    for seed, job in enumerate(jobs):
        metrics = json.loads((job / "metrics.json").read_text())
        assert metrics["env_steps"] == 40 * 50
        assert json.loads((job / "primitive.json").read_text())["config"]["seed"] == seed
        assert load_primitive(job) is not None
    # submitit's own logs go under the sweep directory, not the working directory
    assert (sweep / ".submitit").is_dir()
    assert not (tmp_path / "multirun").exists() and not (tmp_path / "outputs").exists()
