"""Figures: V contours with the element drawn, the u* vector field, the training set-up.

Matplotlib with the non-interactive Agg backend; nothing is drawn on import.
"""

from __future__ import annotations

from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from hjb_jax.element.geometry import sdf_of


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _draw_element(ax, shape, **kw):
    o = np.asarray(shape.outline())
    ax.fill(o[:, 0], o[:, 1], color=kw.get("color", "0.3"), alpha=kw.get("alpha", 0.9), zorder=3)


def _grid(radius, n):
    g = np.linspace(-radius, radius, n, dtype=np.float32)
    X, Y = np.meshgrid(g, g, indexing="xy")
    return X, Y, np.stack([X.ravel(), Y.ravel()], -1)


# The figures' model evaluations, one compiled program each: run eagerly, each of the
# basis' small operations compiled and dispatched on its own (measured 6 s for the three figures of
# a B-spline primitive).
@eqx.filter_jit
def _value_sdf(prim, S, P):
    return prim.value(S), prim.shape.sdf(P)


@eqx.filter_jit
def _drive(prim, S):
    """``u*`` at ``S``; for a robot with a heading, the position rate ``g(x) u*`` it drives."""
    U = prim.policy(S)
    if any(prim.robot.periodic):
        U = jax.vmap(lambda x, u: (prim.robot.g(x) @ u)[:2])(S, U)
    return U


def _states(prim, P, extra):
    """Positions ``P`` (N, 2) as states of the primitive's robot, the coordinates past the position
    fixed at ``extra`` (a heading, or a relative velocity): (N, n)."""
    n = int(prim.robot.state_dim)
    if n == 2:
        return jnp.asarray(P)
    e = np.broadcast_to(np.asarray(extra, np.float32), (P.shape[0], n - 2))
    return jnp.asarray(np.concatenate([P, e], 1))


def slices(prim) -> list[tuple[np.ndarray, str]]:
    """The slices a figure of a robot with d > 2 shows: ``(extra coordinates, label)``; for the
    single integrator one slice with none."""
    rob = prim.robot
    if rob.state_dim == 2:
        return [(np.zeros(0), "")]
    if all(rob.periodic[2:]):
        return [(np.full(rob.state_dim - 2, a), f"heading {lab}")
                for a, lab in ((0.0, "0"), (np.pi / 2, "pi/2"), (-np.pi, "pi"), (-np.pi / 2, "-pi/2"))]
    return [(np.asarray(w, np.float32), f"rel. velocity {tuple(w)}")
            for w in ((0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (-1.0, 0.0))]


def value_contours(ax, prim, radius=5.0, n=121, title=None, levels=20, extra=()):
    X, Y, P = _grid(radius, n)
    V, d = _value_sdf(prim, _states(prim, P, extra), jnp.asarray(P))
    V = np.asarray(V).reshape(X.shape)
    mask = (np.linalg.norm(P, axis=1) > radius).reshape(X.shape) | np.asarray(d <= 0).reshape(X.shape)
    V = np.ma.array(V, mask=mask)
    cs = ax.contourf(X, Y, V, levels=levels, cmap="viridis")
    ax.contour(X, Y, V, levels=levels, colors="k", linewidths=0.3)
    _draw_element(ax, prim.shape)
    ax.set_aspect("equal")
    ax.set_title(title or "V")
    return cs


def policy_field(ax, prim, radius=5.0, n=21, title=None, extra=()):
    """The u* field; for the unicycle the position rate ``v (cos th, sin th)`` it drives (its input is
    ``(v, omega)``), for the double integrator the acceleration."""
    X, Y, P = _grid(radius, n)
    keep = (np.linalg.norm(P, axis=1) <= radius) & np.asarray(sdf_of(prim.shape, jnp.asarray(P)) > 0)
    P = P[keep]
    U = np.asarray(_drive(prim, _states(prim, P, extra)))
    sp = np.linalg.norm(U, axis=1)
    q = ax.quiver(P[:, 0], P[:, 1], U[:, 0], U[:, 1], sp, cmap="plasma", angles="xy")
    _draw_element(ax, prim.shape)
    v = np.asarray(prim.velocity)
    if np.any(v):
        ax.annotate("", xy=tuple(v * 2), xytext=(0, 0),
                    arrowprops=dict(arrowstyle="->", color="red", lw=2), zorder=4)
    ax.set_aspect("equal")
    ax.set_xlim(-radius, radius)
    ax.set_ylim(-radius, radius)
    ax.set_title(title or "u*")
    return q


def primitive_figures(prim, out_dir, eval_radius=5.0) -> list[Path]:
    """Write ``value.png``, ``policy.png`` and ``setup.png`` into ``out_dir`` (for a robot with d > 2,
    four slices side by side: headings 0, pi/2, pi, -pi/2, or four relative velocities)."""
    plt = _plt()
    out = Path(out_dir)
    paths = []
    cuts = slices(prim)
    k = len(cuts)
    fig, axs = plt.subplots(1, k, figsize=(5.5 * k, 5), squeeze=False)
    for ax, (extra, lab) in zip(axs[0], cuts):
        cs = value_contours(ax, prim, eval_radius, extra=extra, title=f"V, {lab}" if lab else None)
        fig.colorbar(cs, ax=ax)
    fig.tight_layout()
    paths.append(out / "value.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    fig, axs = plt.subplots(1, k, figsize=(5.5 * k, 5), squeeze=False)
    for ax, (extra, lab) in zip(axs[0], cuts):
        q = policy_field(ax, prim, eval_radius, extra=extra, title=f"u*, {lab}" if lab else None)
        fig.colorbar(q, ax=ax, label="|u*|")
    fig.tight_layout()
    paths.append(out / "policy.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(5.5, 5))
    th = np.linspace(0, 2 * np.pi, 200)
    R = float(prim.domain_radius)
    ax.plot(R * np.cos(th), R * np.sin(th), "b-", label="training domain")
    ax.plot(eval_radius * np.cos(th), eval_radius * np.sin(th), "g--", label="evaluation disc")
    base = getattr(prim.model, "base", None)
    if base is not None:
        b = np.asarray(base)
        ax.plot(b[:, 0], b[:, 1], "k.", ms=2, label="GP base points")
    lines = _bspline_node_lines(prim.model, R)
    if lines is not None:  # the B-spline's node lines, through its warp: finer near the element
        xs, ys = lines
        for k, v in enumerate(xs):
            ax.plot([v, v], [-R, R], color="0.6", lw=0.3, label="B-spline node lines" if k == 0 else None)
        for v in ys:
            ax.plot([-R, R], [v, v], color="0.6", lw=0.3)
    _draw_element(ax, prim.shape)
    ax.set_aspect("equal")
    ax.legend(loc="upper right", fontsize=7)
    ax.set_title("training set-up")
    fig.tight_layout()
    paths.append(out / "setup.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


def _bspline_node_lines(model, radius: float):
    """The position nodes of a B-spline model in physical coordinates, ``(x nodes, y nodes)``
    within ``radius``, or None for another model. The warp maps each axis monotonically; it is
    inverted by interpolation on a fine sample."""
    from hjb_jax.models.bspline import BSplineModel

    model = getattr(model, "forward", model)  # a ReversalModel's forward branch
    if not isinstance(model, BSplineModel):
        return None
    lo, h, shape = np.asarray(model.lo, float), np.asarray(model.spacing, float), tuple(model.shape)
    h = np.broadcast_to(h, lo.shape)
    t = np.linspace(-radius - 3.0, radius + 3.0, 4001)
    pts = np.zeros((t.size, lo.size), np.float32)
    pts[:, 0] = t
    pts[:, 1] = t
    warped = t[:, None] * np.ones((1, 2))
    if getattr(model, "warp", None) is not None:
        warped = np.asarray(model.warp(jnp.asarray(pts))[0])[:, :2]
    out = []
    for k in range(2):
        nodes = lo[k] + h[k] * np.arange(shape[k])
        phys = np.interp(nodes, warped[:, k], t)
        out.append(phys[np.abs(phys) <= radius])
    return tuple(out)



@eqx.filter_jit
def _std_on(prim, S):
    return prim.value(S), prim.value_std(S)


def uncertainty_figure(prim, out_dir, eval_radius=5.0, reference=None) -> Path | None:
    """``uncertainty.png`` for a primitive with a posterior (2-D states), else None: sigma_V over the
    evaluation disc, and, given the exact ``reference`` (``hjb_jax.reference.choice.Reference``),
    |V - V_ref| on the same colour scale and the reliability curve: the observed fraction of
    states with ``|V - V_ref| <= k sigma_V`` against k, beside a Gaussian's ``erf(k / sqrt 2)``."""
    if prim.posterior is None or int(prim.robot.state_dim) != 2:
        return None
    from math import erf, sqrt

    plt = _plt()
    X, Y, P = _grid(eval_radius, 121)
    outside = np.asarray(prim.shape.sdf(jnp.asarray(P))) > 0
    V, sd = (np.asarray(a) for a in _std_on(prim, jnp.asarray(P)))
    panels = 1 if reference is None else 3
    fig, axs = plt.subplots(1, panels, figsize=(5.5 * panels, 5), squeeze=False)
    axs = axs[0]
    disc = (X**2 + Y**2 <= eval_radius**2).ravel() & outside
    show = np.where(disc, sd, np.nan).reshape(X.shape)
    vmax = float(np.nanquantile(show, 0.99))
    cs = axs[0].contourf(X, Y, show, levels=np.linspace(0, vmax, 21), extend="max")
    fig.colorbar(cs, ax=axs[0])
    axs[0].set_title("sigma_V (posterior std of V)")
    if reference is not None:
        grid, Vr, _ = reference.on_grid(prim.shape, eval_radius)
        Vg, sg = (np.asarray(a) for a in _std_on(prim, jnp.asarray(grid)))
        err = np.abs(Vg - np.asarray(Vr))
        g = np.asarray(grid)
        sc = axs[1].scatter(g[:, 0], g[:, 1], c=np.minimum(err, vmax), s=3, vmin=0, vmax=vmax)
        fig.colorbar(sc, ax=axs[1])
        axs[1].set_title(f"|V - V_ref| ({reference.name})")
        axs[1].set_aspect("equal")
        ks = np.linspace(0, 4, 81)
        axs[2].plot(ks, [np.mean(err <= k * sg) for k in ks], "b-", label="observed")
        axs[2].plot(ks, [erf(k / sqrt(2)) for k in ks], "k--", label="Gaussian")
        for k in (1, 2):
            axs[2].axvline(k, color="0.8", lw=0.5)
        axs[2].set_xlabel("k")
        axs[2].set_ylabel("fraction with |V - V_ref| <= k sigma_V")
        axs[2].set_ylim(0, 1.02)
        axs[2].legend(loc="lower right")
        axs[2].set_title("reliability")
    for ax in axs[: 2 if reference is not None else 1]:
        _draw_element(ax, prim.shape)
        ax.set_aspect("equal")
    fig.tight_layout()
    path = Path(out_dir) / "uncertainty.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
