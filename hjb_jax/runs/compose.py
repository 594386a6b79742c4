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
from hjb_jax.config.compose import ComposeConfig, build_robot, scenario_kind, validate_compose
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
    if isinstance(scene, S.Field):
        return _field_controller(cfg, scene)
    if cfg.controller == "oracle":
        from hjb_jax.compose.oracle import make_oracle

        return make_oracle(scene, c=cfg.c, margin=cfg.oracle_margin)
    from hjb_jax.scenarios.street import element_specs

    if cfg.controller == "exact":
        goal, car = _exact_primitives(cfg)
    else:
        goal, car = _learned_primitives(cfg)
        _check_robot(scene.robot, {"goal": goal, "obstacle": car})
        _check_shape("goal", goal, scene.goal_shape, "goal square", "scenario.goal_size")
        _check_shape("obstacle", car, scene.car_shape, "car", "scenario.car_size")
    try:
        return _composer(cfg, scene, element_specs(scene, goal, car))
    except ValueError as e:
        raise ConfigError(f"obstacle={cfg.obstacle}: {e}") from None


def _composer(cfg: ComposeConfig, scene, specs):
    """The composer of ``cfg``'s settings on ``specs`` (raises ValueError on a bad scene)."""
    from hjb_jax.compose.composer import make_composer

    return make_composer(specs, p=cfg.p, c=cfg.c, V_min=cfg.V_min, u_max=float(scene.u_max),
                         domain_margin=cfg.domain_margin, pullback=cfg.pullback, clearance=cfg.clearance,
                         deadlock=cfg.deadlock, risk_kappa=float(cfg.risk.kappa), risk_mode=cfg.risk.mode,
                         row_residual=cfg.row_residual)


def _resolve(cfg: ComposeConfig, name: str) -> str:
    """A primitive directory: ``name`` itself, or its entry in ``cfg.library`` (ConfigError if none)."""
    if not cfg.library:
        return name
    from hjb_jax.primitive.library import LibraryError, resolve

    try:
        return str(resolve(cfg.library, name))
    except LibraryError as e:
        raise ConfigError(str(e)) from None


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

    return load_primitive(_resolve(cfg, cfg.goal)), load_primitive(_resolve(cfg, cfg.obstacle))


def _exact_primitives(cfg: ComposeConfig):
    from hjb_jax.element.geometry import Rectangle
    from hjb_jax.primitive.exact import exact_primitive

    sc = cfg.scenario
    u_max = float(sc.u_max)
    goal = exact_primitive(Rectangle(*map(float, sc.goal_size)), q=cfg.exact_q, kind="goal", u_max=u_max)
    car = exact_primitive(Rectangle(*map(float, sc.car_size)), velocity=(float(sc.car_speed), 0.0),
                          q=cfg.exact_q, kind="obstacle", u_max=u_max)
    return goal, car


def _reads_velocities(controller) -> bool:
    """Whether the composer reads element velocities (a speed family, or a velocity relative state)."""
    return any(g.velocity is not None or g.speed is not None for g in getattr(controller, "groups", ()))


def build_scene(cfg: ComposeConfig):
    """The world pytree of ``cfg.scenario`` (a street :class:`Scene` or a :class:`Field`)."""
    robot = build_robot(cfg)
    if scenario_kind(cfg) == "street":
        return S.street_scene(cfg.scenario, robot)
    return S.field_scene(cfg.scenario, robot)


def _same_shape(a, b) -> bool:
    from hjb_jax.element.geometry import shape_to_dict

    da, db = shape_to_dict(a), shape_to_dict(b)
    if da.get("kind") != db.get("kind") or set(da) != set(db):
        return False
    return all(np.allclose(np.asarray(da[k], float), np.asarray(db[k], float), atol=1e-4)
               for k in da if k != "kind")


def _check_shape(key: str, prim, shape, what: str, setting: str) -> None:
    """ConfigError naming ``key`` and both shapes unless the primitive's element is ``shape``
    (a goal of another size would stop the agent at the wrong boundary; an obstacle of another
    size would keep the wrong margin)."""
    if not _same_shape(prim.shape, shape):
        raise ConfigError(f"{key}: the primitive's element is ({_describe(prim.shape)}), but the scene's {what} "
                          f"is ({_describe(shape)}): train a primitive of that shape, or set {setting} to match")


def _describe(shape) -> str:
    from hjb_jax.element.geometry import shape_to_dict

    d = shape_to_dict(shape)
    return ", ".join(f"{k}={np.round(np.asarray(v, float), 4).tolist()}" if k != "kind" else v for k, v in d.items())


def _field_primitives(cfg: ComposeConfig, scene) -> tuple:
    """The goal primitive and one obstacle primitive (or speed family) per element class."""
    from hjb_jax.compose.family import exact_family, speed_family
    from hjb_jax.primitive.core import load_primitive
    from hjb_jax.primitive.exact import exact_primitive

    sc = cfg.scenario
    u_max = float(sc.u_max)
    if cfg.controller == "exact":
        goal = exact_primitive(scene.goal_shape, q=cfg.exact_q, kind="goal", u_max=u_max)
        per = [exact_family(shape, sc.speed_range, cfg.exact_q, u_max=u_max) if mov else
               exact_primitive(shape, q=cfg.exact_q, kind="obstacle", u_max=u_max)
               for shape, mov in zip(scene.shapes, scene.moving)]
        return goal, per

    def resolve(name):
        return _resolve(cfg, str(name))

    goal = load_primitive(resolve(cfg.goal))
    _check_shape("goal", goal, scene.goal_shape, "goal square", "scenario.goal_size")
    per = []
    for shape, name in zip(scene.shapes, scene.class_names):
        if name == "person":
            members = [load_primitive(resolve(d)) for d in cfg.people]
            try:
                prim = speed_family(members, name="people")
                lo, hi = (float(v) for v in sc.speed_range)
                prim.check_speed(lo, name="scenario.speed_range[0]")
                prim.check_speed(hi, name="scenario.speed_range[1]")
            except ValueError as e:
                raise ConfigError(str(e)) from None
            key = "people"
        elif name == "wall":
            prim, key = load_primitive(resolve(cfg.wall)), "wall"
        else:
            i = int(name.split()[1])
            prim, key = load_primitive(resolve(cfg.obstacles[i])), f"obstacles[{i}]"
        _check_shape(key, prim, shape, name, "the scenario's size")
        per.append(prim)
    return goal, per


def _field_controller(cfg: ComposeConfig, scene):
    """The composer on a field scene's primitives. Element poses come from seed 0's world (the
    checks need one); each episode turns it to its own (:func:`hjb_jax.scenarios.oriented`)."""
    from hjb_jax.scenarios.field import element_specs

    goal, per = _field_primitives(cfg, scene)
    if cfg.controller == "learned":
        _check_robot(scene.robot, {"goal": goal, **{n: p for n, p in zip(scene.class_names, per)}})
    try:
        return _composer(cfg, scene, element_specs(scene, goal, per, S.initial_world(scene, jax.random.PRNGKey(0))))
    except ValueError as e:
        raise ConfigError(str(e)) from None


def run_compose(cfg: ComposeConfig, resolved: dict | None = None) -> dict:
    """Roll out ``cfg.episodes`` seeds, write metrics.json, figures and a GIF; return metrics."""
    t_start = time.perf_counter()
    validate_compose(cfg)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scene = build_scene(cfg)
    controller = build_controller(cfg, scene)
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), cfg.episodes)
    noise = S.Noise(position=float(cfg.noise.position), velocity=float(cfg.noise.velocity),
                    actuation=float(cfg.noise.actuation))
    if noise.velocity and not _reads_velocities(controller):
        raise ConfigError(f"noise.velocity={noise.velocity:g}: this controller reads no element velocity "
                          "(only a speed family's speeds and the double integrator's relative state do), "
                          "so the noise would change nothing; leave it 0")
    t0 = time.perf_counter()
    ep = jax.block_until_ready(S.rollout_batch(scene, controller, keys, noise))
    rollout_s = time.perf_counter() - t0
    metrics = S.episode_metrics(ep, np.asarray(controller.c), float(scene.dt), cfg.cbf_tol)
    heads0, ctrl0 = None, controller  # episode 0's element headings and the controller turned to them
    if isinstance(scene, S.Field):
        world0 = S.initial_world(scene, keys[0])
        heads0, ctrl0 = np.asarray(world0.headings), S.oriented(controller, world0)
    timing = S.time_step_us(ctrl0, scene.start, ep.cars[0, 0], n=cfg.timing_calls)
    metrics.update({
        "solve_us_median": timing["p50"], "solve_us_p99": timing["p99"], "scenario": scenario_kind(cfg),
        "noise": {"position": noise.position, "velocity": noise.velocity, "actuation": noise.actuation},
        "n_obstacles": int(scene.n_cars), "controller": cfg.controller, "robot": scene.robot.name,
        "seed": int(cfg.seed),
        "rollout_seconds": rollout_s, "device": str(jax.devices()[0]),
    })
    if cfg.controller in ("learned", "exact"):
        metrics.update({"p": float(cfg.p), "c": float(cfg.c), "V_min": float(cfg.V_min),
                        "clearance": None if cfg.clearance is None else float(cfg.clearance),
                        "deadlock": cfg.deadlock, "risk": {"kappa": float(cfg.risk.kappa), "mode": cfg.risk.mode},
                        "row_residual": cfg.row_residual,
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
                scene_snapshot(f, scene, cfg.scenario, e0, k, ctrl0,
                               title=f"{name}: step {k} (t = {k * float(scene.dt):.1f} s)", headings=heads0)
                files.append(f.name)
        if cfg.gif:
            scene_animation(out / "episode.gif", scene, cfg.scenario, e0, last, cfg.gif_stride, title=name,
                            headings=heads0)
            files.append("episode.gif")
    metrics["wall_seconds"] = time.perf_counter() - t_start
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    metrics["files"] = files
    return metrics
