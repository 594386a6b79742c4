"""``hjb-compose``: run a composed controller on a scenario (Hydra); metrics, figures, GIF.

    hjb-compose goal=DIR obstacle=DIR [library=LIB] [controller=learned|oracle] [episodes=100] [seed=0]
                [p=..] [c=..] [V_min=..] [scenario=street_crossing] [scenario.car_speed=..]
                [out_dir=DIR]

Writes to ``out_dir``: ``metrics.json`` (success/collision/timeout rates, clearances,
CBF and feasibility statistics, the jitted step's median time), ``config.json``,
``snapshot_XXX.png`` at steps 0, 50, 100, 150, 200 and the last step of episode 0
(with the contours of the composed safety value ``min_j h_j``), and ``episode.gif``.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from hjb_jax.cli import COMPOSE_CONF_DIR, run_cli, run_hydra
from hjb_jax.scenarios.street import StreetCrossing

SNAPSHOT_STEPS = (0, 50, 100, 150, 200)


@dataclass
class ComposeConfig:
    """Every key of ``hjb-compose`` (Hydra structured config: unknown keys fail).

    ``p``, ``c``, ``V_min``, ``domain_margin`` and ``pullback`` configure the learned
    composer (:func:`hjb_jax.compose.composer.make_composer`); ``c`` is also the oracle's CBF
    rate and ``oracle_margin`` its distance margin beyond the agent radius.
    """

    scenario: StreetCrossing = field(default_factory=StreetCrossing)
    goal: str | None = None
    obstacle: str | None = None
    library: str | None = None  # with it, goal and obstacle are primitive names in this library
    controller: str = "learned"
    episodes: int = 100
    seed: int = 0
    out_dir: str = "outputs/compose"
    p: float = 1.0
    c: float = 1.0
    V_min: float = 0.6
    domain_margin: float = 1.0
    pullback: float = 0.6
    oracle_margin: float = 0.05
    cbf_tol: float = 0.01
    figures: bool = True
    gif: bool = True
    gif_stride: int = 3
    timing_calls: int = 300


def validate(cfg: ComposeConfig) -> ComposeConfig:
    from hjb_jax.config.schema import ConfigError, check_finite, check_int_at_least, check_nonneg, check_positive
    from hjb_jax.scenarios.street import validate_street_crossing

    if cfg.controller not in ("learned", "oracle"):
        raise ConfigError(f"controller must be learned or oracle (got {cfg.controller!r})")
    if cfg.controller == "learned":
        for k in ("goal", "obstacle"):
            if not getattr(cfg, k):
                raise ConfigError(f"controller=learned needs {k}=DIR (a primitive directory "
                                  "written by hjb-train)")
    for k in ("episodes", "gif_stride", "timing_calls"):
        check_int_at_least(k, getattr(cfg, k), 1)
    if not 0.0 < check_finite("p", cfg.p) <= 1.0:
        raise ConfigError(f"p must be in (0, 1] (got {cfg.p})")
    check_positive("c", cfg.c)
    if float(cfg.c) * float(cfg.scenario.dt) >= 1.0:
        raise ConfigError(f"c * scenario.dt must be < 1 (got c={cfg.c}, dt={cfg.scenario.dt})")
    for k in ("V_min", "domain_margin", "oracle_margin", "cbf_tol"):
        check_nonneg(k, getattr(cfg, k))
    if not 0.0 < check_finite("pullback", cfg.pullback) <= 1.0:
        raise ConfigError(f"pullback must be in (0, 1] (got {cfg.pullback})")
    validate_street_crossing(cfg.scenario)
    return cfg


def build_controller(cfg: ComposeConfig, scene):
    """The learned composer or the oracle for ``scene`` (raises ConfigError /
    PrimitiveLoadError on bad input)."""
    from hjb_jax.config.schema import ConfigError

    if cfg.controller == "oracle":
        from hjb_jax.compose.oracle import make_oracle

        return make_oracle(scene, c=cfg.c, margin=cfg.oracle_margin)
    from hjb_jax.compose.composer import make_composer
    from hjb_jax.primitive.core import load_primitive
    from hjb_jax.scenarios.street import element_specs

    goal_dir, car_dir = cfg.goal, cfg.obstacle
    if cfg.library:
        from hjb_jax.primitive.library import LibraryError, resolve

        try:
            goal_dir, car_dir = resolve(cfg.library, cfg.goal), resolve(cfg.library, cfg.obstacle)
        except LibraryError as e:
            raise ConfigError(str(e)) from None
    goal, car = load_primitive(goal_dir), load_primitive(car_dir)
    try:
        specs = element_specs(scene, goal, car)
        return make_composer(specs, p=cfg.p, c=cfg.c, V_min=cfg.V_min, u_max=float(scene.u_max),
                             domain_margin=cfg.domain_margin, pullback=cfg.pullback)
    except ValueError as e:
        raise ConfigError(f"obstacle={cfg.obstacle}: {e}") from None


# ----------------------------------------------------------------------------- figures
def _safety_field(controller, cars, xs, ys):
    """min over active obstacles of h_j on a grid (NaN where none is active)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    X, Y = np.meshgrid(xs, ys)
    pts = jnp.asarray(np.stack([X.ravel(), Y.ravel()], -1), jnp.float32)
    h, act = jax.jit(jax.vmap(lambda a, e: controller.step(a, e)[1][1:3], in_axes=(0, None)))(
        pts, jnp.asarray(cars))
    h = np.where(np.asarray(act), np.asarray(h), np.inf).min(-1)
    return X, Y, np.where(np.isfinite(h), h, np.nan).reshape(X.shape)


def _car_outline(scene, pos, heading):
    import numpy as np

    o = np.asarray(scene.car_shape.outline())
    c, s = math.cos(heading), math.sin(heading)
    return o @ np.array([[c, s], [-s, c]]) + pos


def _setup_axes(ax, scene, cfg: StreetCrossing):
    import numpy as np
    from matplotlib.patches import Polygon as MPoly

    hgt = cfg.car_size[1]
    for y in cfg.lane_y:
        ax.axhspan(y - 0.5 * hgt, y + 0.5 * hgt, color="0.85", zorder=0)
    g = np.asarray(scene.goal_shape.outline()) + np.asarray(scene.goal_position)
    ax.add_patch(MPoly(g, closed=True, fc="tab:green", alpha=0.35, ec="tab:green", zorder=1))
    xs = [cfg.start[0], cfg.goal[0]]
    ax.set_xlim(min(xs) - 12.0, max(xs) + 12.0)
    ys = [cfg.start[1], cfg.goal[1]] + list(cfg.lane_y)
    ax.set_ylim(min(ys) - 2.0, max(ys) + 2.0)
    ax.set_aspect("equal")


def snapshot(out_file, scene, cfg: StreetCrossing, ep, k: int, controller=None, title: str = ""):
    """Episode ``ep`` (one seed, numpy) at step ``k``: cars, path, agent, goal, and the
    contours of ``min_j h_j`` (the controller's composed safety value) if given."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.patches import Circle as MCircle
    from matplotlib.patches import Polygon as MPoly

    fig, ax = plt.subplots(figsize=(9, 5))
    _setup_axes(ax, scene, cfg)
    cars = np.asarray(ep.cars[k])
    if controller is not None:
        x0, x1 = ax.get_xlim()
        y0, y1 = ax.get_ylim()
        X, Y, H = _safety_field(controller, cars, np.linspace(x0, x1, 121), np.linspace(y0, y1, 71))
        if np.isfinite(H).any():
            cs = ax.contourf(X, Y, H, levels=16, cmap="magma", alpha=0.45, zorder=1)
            if np.nanmin(H) < 0.0 < np.nanmax(H):
                ax.contour(X, Y, H, levels=[0.0], colors="red", linewidths=1.2, zorder=2)
            fig.colorbar(cs, ax=ax, shrink=0.8, label="min_j h_j over active obstacles")
    for j in range(cars.shape[0]):
        ax.add_patch(MPoly(_car_outline(scene, cars[j], float(scene.headings[j])), closed=True,
                           fc="tab:blue", ec="k", alpha=0.8, zorder=3))
    trail = np.asarray(ep.agent[: k + 1])
    ax.plot(trail[:, 0], trail[:, 1], "-", color="tab:orange", lw=1.5, zorder=4)
    ax.add_patch(MCircle(trail[-1], max(float(scene.agent_radius), 0.1), fc="tab:orange", ec="k",
                         zorder=5))
    ax.set_title(title or f"step {k} (t = {k * float(scene.dt):.1f} s)")
    fig.tight_layout()
    fig.savefig(str(out_file), dpi=110)
    plt.close(fig)


def animation(out_file, scene, cfg: StreetCrossing, ep, last: int, stride: int = 3, title: str = ""):
    """GIF of one episode up to step ``last`` (every ``stride``-th step), via pillow."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.animation import FuncAnimation, PillowWriter
    from matplotlib.patches import Circle as MCircle
    from matplotlib.patches import Polygon as MPoly

    fig, ax = plt.subplots(figsize=(7, 4))
    _setup_axes(ax, scene, cfg)
    J = scene.n_cars
    heads = np.asarray(scene.headings)
    cars = np.asarray(ep.cars)
    agent = np.asarray(ep.agent)
    patches = [ax.add_patch(MPoly(_car_outline(scene, cars[0, j], heads[j]), closed=True,
                                  fc="tab:blue", ec="k", alpha=0.8, zorder=3)) for j in range(J)]
    (line,) = ax.plot([], [], "-", color="tab:orange", lw=1.5, zorder=4)
    dot = ax.add_patch(MCircle(agent[0], max(float(scene.agent_radius), 0.1), fc="tab:orange",
                               ec="k", zorder=5))
    ttl = ax.set_title("")
    frames = list(range(0, last + 1, stride))
    if frames[-1] != last:
        frames.append(last)

    def draw(k):
        for j in range(J):
            patches[j].set_xy(_car_outline(scene, cars[k, j], heads[j]))
        line.set_data(agent[: k + 1, 0], agent[: k + 1, 1])
        dot.set_center(agent[k])
        ttl.set_text(f"{title}  t = {k * float(scene.dt):.1f} s")
        return [*patches, line, dot, ttl]

    anim = FuncAnimation(fig, draw, frames=frames, blit=False)
    fps = max(1, round(1.0 / (float(scene.dt) * stride)))
    anim.save(str(out_file), writer=PillowWriter(fps=fps), dpi=70)
    plt.close(fig)


# ----------------------------------------------------------------------------- task
def run(cfg: ComposeConfig, resolved: dict | None = None) -> dict:
    """Roll out ``cfg.episodes`` seeds, write metrics.json, figures and a GIF; return metrics."""
    import jax
    import numpy as np

    from hjb_jax.scenarios import street as S
    from hjb_jax.config.schema import to_dict

    t_start = time.perf_counter()
    validate(cfg)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scene = S.street_scene(cfg.scenario)
    controller = build_controller(cfg, scene)
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), cfg.episodes)
    t0 = time.perf_counter()
    ep = jax.block_until_ready(S.rollout_batch(scene, controller, keys))
    rollout_s = time.perf_counter() - t0
    metrics = S.episode_metrics(ep, np.asarray(controller.c), float(scene.dt), cfg.cbf_tol)
    timing = S.time_step_us(controller, scene.start, ep.cars[0, 0], n=cfg.timing_calls)
    metrics.update({
        "solve_us_median": timing["p50"], "solve_us_p99": timing["p99"],
        "n_obstacles": int(scene.n_cars), "controller": cfg.controller, "seed": int(cfg.seed),
        "rollout_seconds": rollout_s, "device": str(jax.devices()[0]),
    })
    if cfg.controller == "learned":
        metrics.update({"p": float(cfg.p), "c": float(cfg.c), "V_min": float(cfg.V_min),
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
        name = f"{cfg.controller}, seed {cfg.seed} episode 0 ({status})"
        if cfg.figures:
            for k in sorted({*(s for s in SNAPSHOT_STEPS if s <= last), last}):
                f = out / f"snapshot_{k:03d}.png"
                snapshot(f, scene, cfg.scenario, e0, k, controller,
                         title=f"{name}: step {k} (t = {k * float(scene.dt):.1f} s)")
                files.append(f.name)
        if cfg.gif:
            animation(out / "episode.gif", scene, cfg.scenario, e0, last, cfg.gif_stride, title=name)
            files.append("episode.gif")
    metrics["wall_seconds"] = time.perf_counter() - t_start
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    metrics["files"] = files
    return metrics


def _task(cfg_dict):
    from hjb_jax.config import schema as C

    cfg = C.from_dict(ComposeConfig, cfg_dict)
    m = run(cfg, resolved=cfg_dict)
    keys = ("episodes", "success_rate", "collision_rate", "timeout_rate", "min_clearance",
            "mean_steps_to_goal", "cbf_violation_rate", "infeasible_rate", "solve_us_median",
            "wall_seconds")
    print(json.dumps({k: m[k] for k in keys}))
    print(f"wrote {os.path.abspath(cfg.out_dir)} ({', '.join(m['files'])})")
    return m


def _register():
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="compose_schema", node=ComposeConfig)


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
