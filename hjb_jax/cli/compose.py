"""``hjb-compose``: run a composed controller on a scenario (Hydra); metrics, figures, GIF.

    hjb-compose goal=DIR obstacle=DIR [library=LIB] [controller=learned|exact|oracle] [episodes=100] [seed=0]
                [p=..] [c=..] [V_min=..] [scenario=street_crossing] [scenario.car_speed=..]
                [robot=single_integrator|unicycle|double_integrator] [robot.r_omega=0.1]
                [scenario.start_heading=RAD] [risk.kappa=K] [risk.mode=margin|chance] [row_residual=true]
                [out_dir=DIR]

    hjb-compose scenario=crowd|clutter|doorway goal=DIR ['people=[DIR,...]'] ['obstacles=[DIR,...]'] [wall=DIR]
                [noise.position=0.05] [noise.velocity=..] [noise.actuation=..]

``scenario`` picks the scene by its ``kind``: the street crossings (``street_crossing``,
``dense_traffic``: ``obstacle=`` is the car) or the scenes of ``hjb_jax.scenarios.field``: the crowd
reads ``people`` (one primitive per trained speed, a speed family), the clutter ``obstacles`` (one
per ``scenario.obstacle_shapes``), the doorway ``wall`` and ``people``; their yamls also set the
composer's ``clearance``, ``c`` and ``deadlock`` for the scene. ``noise.*`` perturbs the observed
element positions and velocities and the applied input (standard deviations, every step).
``risk.kappa > 0`` tightens every obstacle row by the primitive's posterior (``margin``: ``V_min``
raised by ``kappa sigma_V``; ``chance``: the row's linearised std, read at the goal's input;
docs/uncertainty.md); 0, the default, is the rows of Eq. (11) exactly. ``row_residual=true`` adds
to each obstacle row the negative part of its primitive's own HJB residual, fitted on held-out
transitions at training (``hjb_jax.learn.row_residual``): model-free, and never looser than
Eq. (11) (docs/composition.md).

``robot`` is the agent's robot (the single integrator by default); learned primitives must
have been trained for it. The unicycle starts facing ``scenario.start_heading`` (default:
facing the goal), the double integrator at rest; ``controller=oracle`` works for all three.

Writes to ``out_dir``: ``metrics.json`` (success/collision/timeout rates, clearances,
CBF and feasibility statistics, the jitted step's median time), ``config.json``,
``snapshot_XXX.png`` at steps 0, 50, 100, 150, 200 and the last step of episode 0
(with the contours of the composed safety value ``min_j h_j``, and an arrow along the
unicycle's heading or the double integrator's velocity), and ``episode.gif``.
"""

from __future__ import annotations

import json
import os

from hjb_jax.cli import COMPOSE_CONF_DIR, run_cli, run_hydra


def _from_dict(cfg_dict):
    """The ``ComposeConfig`` of a composed config dict (the scenario's ``kind`` picks its dataclass)."""
    from hjb_jax.config.compose import ComposeConfig, scenario_from_dict
    from hjb_jax.config.schema import from_dict

    cfg = from_dict(ComposeConfig, {k: v for k, v in cfg_dict.items() if k != "scenario"})
    cfg.scenario = scenario_from_dict(cfg_dict.get("scenario"))
    return cfg


def compose_config(overrides: list[str]):
    """``(ComposeConfig, resolved dict)`` composed from the shipped configs as ``hjb-compose OVERRIDES``
    would (a scenario's own composer settings included), like ``hjb_jax.cli.train.train_config``."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    _register()
    with initialize_config_dir(COMPOSE_CONF_DIR, version_base=None):
        d = OmegaConf.to_container(compose("compose", overrides=list(overrides)), resolve=True)
    return _from_dict(d), d


def _task(cfg_dict):
    from hjb_jax.runs.compose import run_compose

    cfg = _from_dict(cfg_dict)
    m = run_compose(cfg, resolved=cfg_dict)
    keys = ("robot", "episodes", "success_rate", "collision_rate", "timeout_rate", "min_clearance",
            "mean_steps_to_goal", "cbf_violation_rate", "infeasible_rate", "solve_us_median",
            "wall_seconds")
    if cfg.risk.kappa > 0:  # how often the risk rows had to be relaxed
        keys += ("risk_relaxed_rate", "risk_scale_mean")
    print(json.dumps({k: m[k] for k in keys}))
    print(f"wrote {os.path.abspath(cfg.out_dir)} ({', '.join(m['files'])})")
    return m


def _register():
    from hydra.core.config_store import ConfigStore
    from omegaconf import OmegaConf

    from hjb_jax.config.compose import ComposeConfig

    # The scenario is one of several dataclasses (its ``kind`` picks which, in _task): an untyped
    # node here, filled by the scenario group's yaml; struct mode still refuses unknown keys.
    node = OmegaConf.structured(ComposeConfig)
    node.scenario = None
    ConfigStore.instance().store(name="compose_schema", node=node)


def main():
    import hydra
    from omegaconf import OmegaConf

    _register()

    @hydra.main(config_path=COMPOSE_CONF_DIR, config_name="compose", version_base=None)
    def _main(cfg):
        import logging

        logging.getLogger("absl").setLevel(logging.WARNING)
        d = OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
        return run_cli(lambda: _task(d))

    run_hydra(_main)


if __name__ == "__main__":
    main()
