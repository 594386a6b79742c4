"""``hjb-train`` / ``python -m hjb_jax.train``: train one element primitive (Hydra)."""

from __future__ import annotations

import json
import os
import sys

from hjb_jax.cli import CONF_DIR, run_cli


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
        import logging

        logging.getLogger("absl").setLevel(logging.WARNING)  # orbax is chatty at INFO
        d = OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
        return run_cli(lambda: _task(d))

    # Hydra prints its own tracebacks for composition errors; keep them to one line.
    os.environ.setdefault("HYDRA_FULL_ERROR", "0")
    try:
        _main()
    except SystemExit:
        raise
    except Exception as e:  # pragma: no cover
        print(f"error: {str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__}",
              file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
