"""Figures of an episode (the street crossing, or a crowd, clutter or doorway scene of
``hjb_jax.scenarios.field``): snapshots with the composed safety value, and a GIF.

The agent is drawn as a disc with, for the unicycle, an arrow along its heading and, for the
double integrator, an arrow along its velocity (``scene.robot`` says which; the episode's
``agent`` holds world states)."""

from __future__ import annotations

import math


def _safety_field(controller, cars, xs, ys, rest=()):
    """min over active obstacles of h_j on a grid of positions (NaN where none is active); the
    other coordinates of the agent's state (heading, velocity) are held at ``rest``."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    X, Y = np.meshgrid(xs, ys)
    rest = np.asarray(rest, float).reshape(-1)
    cols = [X.ravel(), Y.ravel()] + [np.full(X.size, r) for r in rest]
    pts = jnp.asarray(np.stack(cols, -1), jnp.float32)
    h, act = jax.jit(jax.vmap(lambda a, e: controller.step(a, e)[1][1:3], in_axes=(0, None)))(
        pts, jnp.asarray(cars))
    h = np.where(np.asarray(act), np.asarray(h), np.inf).min(-1)
    return X, Y, np.where(np.isfinite(h), h, np.nan).reshape(X.shape)


def _element_shapes(scene) -> list:
    """The shape of each element (J entries): the street's car, or each field element's class shape."""
    if hasattr(scene, "classes"):
        return [scene.shapes[k] for k in scene.owner]
    return [scene.car_shape] * scene.n_cars


def _outline(shape, pos, heading):
    import numpy as np

    o = np.asarray(shape.outline())
    c, s = math.cos(heading), math.sin(heading)
    return o @ np.array([[c, s], [-s, c]]) + pos


def _colours(scene) -> list:
    """Moving elements blue, static ones grey."""
    if hasattr(scene, "classes"):
        return ["tab:blue" if scene.moving[k] else "0.45" for k in scene.owner]
    return ["tab:blue"] * scene.n_cars


def _agent_arrow(scene, state):
    """``(dx, dy)`` of the agent's arrow (length 0.8 along the unicycle's heading; the double
    integrator's velocity, 0.8 s of it), or None for a robot with neither."""
    import numpy as np

    state = np.asarray(state, float)
    name = getattr(scene.robot, "name", "single_integrator")
    if name == "unicycle":
        return 0.8 * np.array([math.cos(state[2]), math.sin(state[2])])
    if name == "double_integrator":
        return 0.8 * state[2:4]
    return None


def _draw_arrow(ax, scene, state):
    """An arrow patch for the agent (or None)."""
    import numpy as np
    from matplotlib.patches import FancyArrow

    d = _agent_arrow(scene, state)
    if d is None:
        return None
    p = np.asarray(state, float)[:2]
    return ax.add_patch(FancyArrow(p[0], p[1], d[0], d[1], width=0.06, head_width=0.3, head_length=0.25,
                                   length_includes_head=True, color="tab:red", zorder=6))


def _setup_axes(ax, scene, cfg):
    import numpy as np
    from matplotlib.patches import Circle as MCircle
    from matplotlib.patches import Polygon as MPoly

    g = np.asarray(scene.goal_shape.outline()) + np.asarray(scene.goal_position)
    ax.add_patch(MPoly(g, closed=True, fc="tab:green", alpha=0.35, ec="tab:green", zorder=1))
    kind = getattr(cfg, "kind", "street")
    start, goal = [float(v) for v in cfg.start], [float(v) for v in cfg.goal]
    if kind == "street":
        hgt = cfg.car_size[1]
        for y in cfg.lane_y:
            ax.axhspan(y - 0.5 * hgt, y + 0.5 * hgt, color="0.85", zorder=0)
        xs = [start[0], goal[0]]
        ax.set_xlim(min(xs) - 12.0, max(xs) + 12.0)
        ys = [start[1], goal[1]] + list(cfg.lane_y)
        ax.set_ylim(min(ys) - 2.0, max(ys) + 2.0)
    elif kind == "crowd":
        R = float(cfg.arena_radius)
        ax.add_patch(MCircle((0.0, 0.0), R, fill=False, ls="--", ec="0.6", zorder=0))
        ax.set_xlim(-R - 2.0, R + 2.0)
        ax.set_ylim(-R - 1.5, R + 1.5)
    elif kind == "clutter":
        x0, y0, x1, y1 = (float(v) for v in cfg.region)
        ax.add_patch(MPoly([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], closed=True, fill=False, ls="--",
                           ec="0.7", zorder=0))
        ax.set_xlim(min(x0, start[0], goal[0]) - 1.5, max(x1, start[0], goal[0]) + 1.5)
        ax.set_ylim(min(y0, start[1], goal[1]) - 1.5, max(y1, start[1], goal[1]) + 1.5)
    else:
        half = 0.5 * float(cfg.door_width) + float(cfg.wall_size[0])
        ax.set_xlim(-half - 1.0, half + 1.0)
        ax.set_ylim(min(start[1], goal[1]) - 1.5, max(start[1], goal[1]) + 1.5)
    ax.set_aspect("equal")


def scene_snapshot(out_file, scene, cfg, ep, k: int, controller=None, title: str = "", headings=None):
    """Episode ``ep`` (one seed, numpy) at step ``k``: elements, path, agent, goal, and the
    contours of ``min_j h_j`` (the controller's composed safety value) if given.

    ``cfg`` is the scene's settings (street, crowd, clutter or doorway); ``headings`` (J,) are the
    elements' headings in this episode (default ``scene.headings``, the street's; a field scene
    draws them per seed: pass that seed's, and a ``controller`` turned to them)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.patches import Circle as MCircle
    from matplotlib.patches import Polygon as MPoly

    heads = np.asarray(scene.headings if headings is None else headings, float)
    shapes, colours = _element_shapes(scene), _colours(scene)
    fig, ax = plt.subplots(figsize=(9, 5) if getattr(cfg, "kind", "street") == "street" else (7, 6))
    _setup_axes(ax, scene, cfg)
    cars = np.asarray(ep.cars[k])
    if controller is not None:
        x0, x1 = ax.get_xlim()
        y0, y1 = ax.get_ylim()
        X, Y, H = _safety_field(controller, cars, np.linspace(x0, x1, 121), np.linspace(y0, y1, 71),
                                rest=np.asarray(ep.agent[k])[2:])
        if np.isfinite(H).any():
            cs = ax.contourf(X, Y, H, levels=16, cmap="magma", alpha=0.45, zorder=1)
            if np.nanmin(H) < 0.0 < np.nanmax(H):
                ax.contour(X, Y, H, levels=[0.0], colors="red", linewidths=1.2, zorder=2)
            fig.colorbar(cs, ax=ax, shrink=0.8, label="min_j h_j over active obstacles")
    for j in range(cars.shape[0]):
        ax.add_patch(MPoly(_outline(shapes[j], cars[j], float(heads[j])), closed=True,
                           fc=colours[j], ec="k", alpha=0.8, zorder=3))
    trail = np.asarray(ep.agent[: k + 1])[:, :2]
    ax.plot(trail[:, 0], trail[:, 1], "-", color="tab:orange", lw=1.5, zorder=4)
    ax.add_patch(MCircle(trail[-1], max(float(scene.agent_radius), 0.1), fc="tab:orange", ec="k",
                         zorder=5))
    _draw_arrow(ax, scene, np.asarray(ep.agent[k]))
    ax.set_title(title or f"step {k} (t = {k * float(scene.dt):.1f} s)")
    fig.tight_layout()
    fig.savefig(str(out_file), dpi=110)
    plt.close(fig)


def scene_animation(out_file, scene, cfg, ep, last: int, stride: int = 3, title: str = "", headings=None):
    """GIF of one episode up to step ``last`` (every ``stride``-th step), via pillow; ``cfg`` and
    ``headings`` as in :func:`scene_snapshot`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.animation import FuncAnimation, PillowWriter
    from matplotlib.patches import Circle as MCircle
    from matplotlib.patches import Polygon as MPoly

    fig, ax = plt.subplots(figsize=(7, 4) if getattr(cfg, "kind", "street") == "street" else (6, 5.5))
    _setup_axes(ax, scene, cfg)
    J = scene.n_cars
    heads = np.asarray(scene.headings if headings is None else headings, float)
    shapes, colours = _element_shapes(scene), _colours(scene)
    cars = np.asarray(ep.cars)
    states = np.asarray(ep.agent)
    agent = states[:, :2]
    patches = [ax.add_patch(MPoly(_outline(shapes[j], cars[0, j], heads[j]), closed=True,
                                  fc=colours[j], ec="k", alpha=0.8, zorder=3)) for j in range(J)]
    (line,) = ax.plot([], [], "-", color="tab:orange", lw=1.5, zorder=4)
    dot = ax.add_patch(MCircle(agent[0], max(float(scene.agent_radius), 0.1), fc="tab:orange",
                               ec="k", zorder=5))
    arrow = [_draw_arrow(ax, scene, states[0])]
    ttl = ax.set_title("")
    frames = list(range(0, last + 1, stride))
    if frames[-1] != last:
        frames.append(last)

    def draw(k):
        for j in range(J):
            patches[j].set_xy(_outline(shapes[j], cars[k, j], heads[j]))
        line.set_data(agent[: k + 1, 0], agent[: k + 1, 1])
        dot.set_center(agent[k])
        if arrow[0] is not None:
            arrow[0].remove()
            arrow[0] = _draw_arrow(ax, scene, states[k])
        ttl.set_text(f"{title}  t = {k * float(scene.dt):.1f} s")
        return [*patches, line, dot, ttl] + [a for a in arrow if a is not None]

    anim = FuncAnimation(fig, draw, frames=frames, blit=False)
    fps = max(1, round(1.0 / (float(scene.dt) * stride)))
    anim.save(str(out_file), writer=PillowWriter(fps=fps), dpi=70)
    plt.close(fig)
