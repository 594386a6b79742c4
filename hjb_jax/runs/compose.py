"""One ``hjb-compose`` run: the composed controller (or the oracle) rolled out over seeds in a
scene, scored, drawn and written to ``out_dir``."""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax
import numpy as np

from hjb_jax import scenarios as S
from hjb_jax.checks import ConfigError
from hjb_jax.config.compose import ComposeConfig, build_robot, validate_compose
from hjb_jax.config.schema import to_dict
from hjb_jax.plotting.scene import scene_animation, scene_snapshot

SNAPSHOT_STEPS = (0, 50, 100, 150, 200)


def build_controller(cfg: ComposeConfig, scene):
    """The composer on learned or exact primitives, or the oracle, for ``scene`` (raises
    ConfigError / PrimitiveLoadError on bad input).

    ``controller=exact`` runs the same composer as ``learned`` on the exact primitives of
    MATH.md section 4 (Eq. (9) for the cars at the scene's speed, Eq. (8) for the goal square,
    both with ``q = exact_q`` and no discount): it separates what learning loses from what the
    composition itself can do.

    The agent is ``scene.robot``; learned primitives must have been trained for it (a
    ConfigError naming ``robot`` otherwise).
    """
    if cfg.controller == "oracle":
        from hjb_jax.compose.oracle import make_oracle

        return make_oracle(scene, c=cfg.c, margin=cfg.oracle_margin)
    from hjb_jax.compose.composer import make_composer
    from hjb_jax.scenarios.street import element_specs

    if cfg.controller == "exact":
        goal, car = _exact_primitives(cfg)
    else:
        goal, car = _learned_primitives(cfg)
        _check_robot(scene.robot, {"goal": goal, "obstacle": car})
    try:
        specs = element_specs(scene, goal, car)
        return make_composer(specs, p=cfg.p, c=cfg.c, V_min=cfg.V_min, u_max=float(scene.u_max),
                             domain_margin=cfg.domain_margin, pullback=cfg.pullback, clearance=cfg.clearance,
                             deadlock=cfg.deadlock)
    except ValueError as e:
        raise ConfigError(f"obstacle={cfg.obstacle}: {e}") from None


def _check_robot(robot, prims: dict) -> None:
    from hjb_jax.element.robots import robot_to_dict

    want = robot_to_dict(robot)
    for key, prim in prims.items():
        got = robot_to_dict(prim.robot)
        if got != want:
            opts = "".join(f" robot.{k}={v:g}" for k, v in got["options"].items())
            raise ConfigError(f"robot={want['name']}: the {key} primitive was trained for "
                              f"robot={got['name']}{opts} (state_dim {got['state_dim']}); set robot= to match, "
                              "or train primitives for this robot")


def _learned_primitives(cfg: ComposeConfig):
    from hjb_jax.primitive.core import load_primitive

    goal_dir, car_dir = cfg.goal, cfg.obstacle
    if cfg.library:
        from hjb_jax.primitive.library import LibraryError, resolve

        try:
            goal_dir, car_dir = resolve(cfg.library, cfg.goal), resolve(cfg.library, cfg.obstacle)
        except LibraryError as e:
            raise ConfigError(str(e)) from None
    return load_primitive(goal_dir), load_primitive(car_dir)


def _exact_primitives(cfg: ComposeConfig):
    from hjb_jax.element.geometry import Rectangle
    from hjb_jax.primitive.exact import exact_primitive

    sc = cfg.scenario
    u_max = float(sc.u_max)
    goal = exact_primitive(Rectangle(*map(float, sc.goal_size)), q=cfg.exact_q, kind="goal", u_max=u_max)
    car = exact_primitive(Rectangle(*map(float, sc.car_size)), velocity=(float(sc.car_speed), 0.0),
                          q=cfg.exact_q, kind="obstacle", u_max=u_max)
    return goal, car


def run_compose(cfg: ComposeConfig, resolved: dict | None = None) -> dict:
    """Roll out ``cfg.episodes`` seeds, write metrics.json, figures and a GIF; return metrics."""
    t_start = time.perf_counter()
    validate_compose(cfg)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scene = S.street_scene(cfg.scenario, build_robot(cfg))
    controller = build_controller(cfg, scene)
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), cfg.episodes)
    t0 = time.perf_counter()
    ep = jax.block_until_ready(S.rollout_batch(scene, controller, keys))
    rollout_s = time.perf_counter() - t0
    metrics = S.episode_metrics(ep, np.asarray(controller.c), float(scene.dt), cfg.cbf_tol)
    timing = S.time_step_us(controller, scene.start, ep.cars[0, 0], n=cfg.timing_calls)
    metrics.update({
        "solve_us_median": timing["p50"], "solve_us_p99": timing["p99"],
        "n_obstacles": int(scene.n_cars), "controller": cfg.controller, "robot": scene.robot.name,
        "seed": int(cfg.seed),
        "rollout_seconds": rollout_s, "device": str(jax.devices()[0]),
    })
    if cfg.controller in ("learned", "exact"):
        metrics.update({"p": float(cfg.p), "c": float(cfg.c), "V_min": float(cfg.V_min),
                        "clearance": None if cfg.clearance is None else float(cfg.clearance),
                        "deadlock": cfg.deadlock,
                        "V_min_per_primitive": [float(g.V_min) for g in controller.groups],
                        "domain_margin": float(cfg.domain_margin), "pullback": float(cfg.pullback)})
    else:
        metrics.update({"c": float(cfg.c), "oracle_margin": float(cfg.oracle_margin)})
    (out / "config.json").write_text(json.dumps(resolved if resolved is not None else to_dict(cfg),
                                                indent=2))
    files = ["metrics.json", "config.json"]
    if cfg.figures or cfg.gif:
        e0 = jax.tree.map(lambda a: np.asarray(a[0]), ep)
        last = int(e0.steps)
        status = {0: "timeout", 1: "success", 2: "collision"}[int(e0.status)]
        name = f"{cfg.controller} ({scene.robot.name}), seed {cfg.seed} episode 0 ({status})"
        if cfg.figures:
            for k in sorted({*(s for s in SNAPSHOT_STEPS if s <= last), last}):
                f = out / f"snapshot_{k:03d}.png"
                scene_snapshot(f, scene, cfg.scenario, e0, k, controller,
                         title=f"{name}: step {k} (t = {k * float(scene.dt):.1f} s)")
                files.append(f.name)
        if cfg.gif:
            scene_animation(out / "episode.gif", scene, cfg.scenario, e0, last, cfg.gif_stride, title=name)
            files.append("episode.gif")
    metrics["wall_seconds"] = time.perf_counter() - t_start
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    metrics["files"] = files
    return metrics
