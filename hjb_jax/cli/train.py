"""``hjb-train`` / ``python -m hjb_jax.cli.train``: train one element primitive (Hydra)."""

from __future__ import annotations

import json
import os

from hjb_jax.cli import CONF_DIR, run_cli, run_hydra


def _register():
    from hydra.core.config_store import ConfigStore
    from omegaconf import OmegaConf

    from hjb_jax.config.schema import TrainConfig

    ConfigStore.instance().store(name="train_schema", node=TrainConfig)
    # ``${robot_tag:${robot.name}}`` in out_dir: empty for the single integrator (its run
    # directories keep their names), ``-<robot>`` for any other robot.
    if not OmegaConf.has_resolver("robot_tag"):
        OmegaConf.register_new_resolver("robot_tag", lambda name: "" if name == "single_integrator" else f"-{name}")


def train_config(overrides: list[str]):
    """``(TrainConfig, resolved dict)`` composed from the shipped configs as ``hjb-train OVERRIDES`` would.

    For scripts and benchmarks that want a CLI-equivalent config in-process (no run directory,
    no Hydra logging). Bad overrides raise Hydra's errors; ranges are checked by ``config.validate``.
    """
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from hjb_jax import config as C
    from hjb_jax.cli import TRAIN_CONF_DIR

    _register()
    with initialize_config_dir(TRAIN_CONF_DIR, version_base=None):
        d = OmegaConf.to_container(compose("config", overrides=list(overrides)), resolve=True)
    return C.from_dict(C.TrainConfig, d), d


def _sweep_out_dir(cfg_dict) -> None:
    """In ``--multirun``, each job writes into its own sweep sub-directory
    (``multirun/train/<time>/<num>-<element>-<model>``) unless ``out_dir`` was
    given explicitly (then it should interpolate the swept keys)."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    hc = HydraConfig.get()
    if hc.mode != RunMode.MULTIRUN:
        return
    given = any(o.split("=", 1)[0].lstrip("+~") == "out_dir" for o in hc.overrides.task)
    if not given:
        cfg_dict["out_dir"] = hc.runtime.output_dir


def _drop_hydra_files(out_dir) -> None:
    """After a config that fails validation, remove the run directory if it holds nothing but
    what Hydra wrote for this invocation (``.hydra/`` and the job log). A directory with anything
    else in it (a finished primitive, an interrupted run's checkpoint, figures) is left whole,
    log included: Hydra appends to the job log, so it may hold an earlier run's lines."""
    import shutil
    from pathlib import Path

    out = Path(out_dir) if out_dir else None
    if out is None or not out.is_dir():
        return
    if all(p.name == ".hydra" or (p.is_file() and p.suffix == ".log") for p in out.iterdir()):
        shutil.rmtree(out)


def _task(cfg_dict):
    from hjb_jax import config as C
    from hjb_jax.runs.pipeline import run

    _sweep_out_dir(cfg_dict)
    cfg = C.from_dict(C.TrainConfig, cfg_dict)
    try:
        metrics = run(cfg, cfg.out_dir, resolved=cfg_dict)
    except C.ConfigError:  # raised before training: nothing of this run is worth keeping
        _drop_hydra_files(cfg.out_dir)
        raise
    keys = ("value_rel_rmse", "policy_cosine", "policy_rel_error", "hjb_residual", "train_seconds",
            "wall_seconds", "env_steps", "reference")
    print(json.dumps({k: metrics[k] for k in keys if k in metrics}))
    out = os.path.abspath(cfg.out_dir)
    files = [f for f in ("metrics.json", "primitive.json", "model/", "history.jsonl", "value.png", "policy.png",
                         "setup.png") if os.path.exists(os.path.join(out, f))]
    print(f"wrote {out} ({', '.join(files)})")
    return metrics


def main():
    import hydra
    from omegaconf import OmegaConf

    _register()

    @hydra.main(config_path=CONF_DIR, config_name="config", version_base=None)
    def _main(cfg):
        d = OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
        return run_cli(lambda: _task(d))

    run_hydra(_main)


if __name__ == "__main__":
    main()
