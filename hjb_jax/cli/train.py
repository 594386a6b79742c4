"""``hjb-train`` / ``python -m hjb_jax.train``: train one element primitive (Hydra)."""

from __future__ import annotations

import json
import os

from hjb_jax.cli import CONF_DIR, run_cli, run_hydra


def _register():
    from hydra.core.config_store import ConfigStore

    from hjb_jax.config import TrainConfig

    ConfigStore.instance().store(name="train_schema", node=TrainConfig)


def _task(cfg_dict):
    from hjb_jax import config as C
    from hjb_jax.pipeline import run

    cfg = C.from_dict(C.TrainConfig, cfg_dict)
    metrics = run(cfg, cfg.out_dir, resolved=cfg_dict)
    keys = ("value_rel_rmse", "policy_cosine", "policy_rel_error", "hjb_residual", "train_seconds",
            "wall_seconds", "env_steps", "reference")
    print(json.dumps({k: metrics[k] for k in keys if k in metrics}))
    print(f"wrote {os.path.abspath(cfg.out_dir)} (metrics.json, primitive.json, model/, value.png, "
          "policy.png, setup.png)")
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
