"""Online composition of element primitives: the CBF-like QCQP of MATH.md section 5.

A scene is a list of :class:`ElementSpec` (a primitive, a pose and the
element's world-frame velocity). :func:`make_composer` checks it (outside jit)
and packs it into a :class:`Composer` pytree; :func:`compose_step` is the pure,
jittable, vmappable control law, in the robot's own input space (MATH.md section 8),

    u = argmin_u (u - u_g)^T R (u - u_g)   s.t.   Eq. (11) for each active obstacle,
                                                  u^T R u <= u_max^2

(Eq. (12); ``R`` the robot's input weight), solved exactly by :func:`hjb_jax.qcqp.exact.solve`
in the scaled input ``w = R^{1/2} u`` (``robot.scale_input``), where it is today's problem
``min |w - w_g|^2, |w| <= u_max`` with the rows mapped by ``R^{-1/2}``. For a robot with
``R = I`` (the single and double integrators: the class does not override ``Robot.R``) no
scaling is done at all, so the single integrator's numbers are exactly those of the planar
composer.

Robots and frames (MATH.md sections 6 and 8): the agent's state is its *world state*
``s`` (``robot.state_dim``,: the position for the single integrator, ``(P, Theta)`` for
the unicycle, ``(P, W)`` for the double integrator). Obstacle ``j`` with pose
``(p_j, theta_j)`` and world velocity ``v_j`` is evaluated at its relative state
``x_j = robot.relative_state(s, p_j, theta_j, v_j)`` (for the single integrator
``Rot(theta_j)^T (p_agent - p_j)``), and its element-frame ``u*_j`` and Eq. (11) row return
to the robot's input by ``robot.input_from_element_frame`` (``Rot(theta_j)`` for the
integrators, the identity for the unicycle). Each primitive keeps the motion it was trained
with; the composer reads element velocities only from the scene (they are checked once, at
construction, against the primitive's training motion) and only where the relative state
holds a velocity (the double integrator's). Every primitive of a scene must be trained for
the same robot; :func:`make_composer` refuses a mix, naming the field ``robot``.

Eq. (11) with the corrected sign, in the general ``R``, ``u_c`` form of Eq. (10)
and divided by ``p V^{p-1} > 0`` (the same half-plane, but finite as ``V -> 0``):

    (u* - u_c)^T R u  <=  (c / p) (V^p - V_min) V^{1-p}
                          + 1/2 u*^T R u* - 1/2 u_c^T R u_c - q + lambda V,

all in the element frame (Eq. (14) of MATH.md: the same row for any ``g``); the row is
mapped to the robot's input by ``robot.input_from_element_frame`` (which must be the
transpose of ``input_to_element_frame``: an orthogonal map, checked at construction).
``V`` is floored at ``v_floor`` so that ``V <= 0`` (inside the element, or a learned
undershoot) gives a finite row.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from hjb_jax.compose.family import SpeedFamily
from hjb_jax.compose.frames import pull_back
from hjb_jax.compose.spec import ElementSpec
from hjb_jax.element.robots import Robot, robot_to_dict
from hjb_jax.primitive.core import Primitive
from hjb_jax.qcqp import exact as qcqp

__all__ = ["ComposeInfo", "Composer", "ObstacleGroup", "cbf_row", "compose_step", "from_element_frame",
           "make_composer", "relative_states"]


def _deployable(prim: Primitive | SpeedFamily) -> Primitive | SpeedFamily:
    """``prim`` with its model in the form fastest to evaluate every step (``ValueModel.prepared``)."""
    if isinstance(prim, SpeedFamily):
        return prim.prepared()
    return eqx.tree_at(lambda t: t.model, prim, prim.model.prepared())


class ObstacleGroup(eqx.Module):
    """Obstacles that share one primitive: one model, stacked poses (evaluated batched).

    Attributes:
        primitive: the shared primitive, or a :class:`hjb_jax.compose.family.SpeedFamily` (one
            element shape at a range of speeds).
        heading: (n,) headings ``theta_j``.
        velocity: (n, 2) world velocities ``v_j``, or None for a robot whose relative state does
            not read them (the single integrator, the unicycle: one argument fewer per call).
        c: (n,) CBF rates.
        V_min: () this group's safety level (the composer's ``V_min``, or the level that
            :func:`clearance_level` gives the clearance in metres).
        index: static positions of these obstacles in ``element_positions``.
        speed: (n,) each element's speed along its heading (a speed family's group), else None.
    """

    primitive: Primitive | SpeedFamily
    heading: Float[Array, " n"]
    velocity: Float[Array, "n 2"] | None
    c: Float[Array, " n"]
    V_min: Float[Array, ""]
    index: tuple[int, ...] = eqx.field(static=True)
    speed: Float[Array, " n"] | None = None


class Composer(eqx.Module):
    """The composed controller of Eq. (12) for one scene (a pytree; numbers are traced).

    Attributes:
        robot: the robot every primitive was trained for (the agent's dynamics).
        goal: goal primitive.
        goal_position: (2,) goal position (default for :func:`compose_step`).
        goal_heading: () goal heading.
        goal_velocity: (2,) goal world velocity (None where the relative state does not read it).
        groups: obstacle groups (one per distinct primitive), each with its safety level
            ``V_min`` (``h = V^p - V_min``).
        p: () sharpening exponent, ``0 < p <= 1`` (the paper's ``q``).
        u_max: () input bound of Eq. (12).
        domain_margin: () an obstacle is active iff ``|x_j| <= domain_radius - domain_margin``.
        pullback: () fraction of the goal's domain radius onto which the goal state is pulled.
        scale: (m, m) ``L^T`` with ``R = L L^T`` (``w = scale @ u``: ``robot.scale_input``);
            None when ``scaled`` is False.
        unscale: (m, m) its inverse (``u = unscale @ w``: ``robot.unscale_input``); None likewise.
        n_obstacles: static number of obstacles ``J``.
        v_floor: static floor on ``V`` inside Eq. (11) (keeps ``V^{1-p}``, ``V^p`` finite).
        sign: static +1 (Eq. (11), corrected) or -1 (the paper's printed sign, for tests only).
        scaled: static; False when the robot's ``R`` is ``I`` by construction (its class keeps
            ``Robot.R``): Eq. (12) is then solved in ``u`` itself, with no scaling.
        deadlock: static ``none`` or ``tangent`` (:func:`_tangent_goal`).
        moving: static, per obstacle (``element_positions`` order): its primitive was trained
            on a moving element.
        positional: static; the robot's input is a world-frame planar vector (its element-frame
            map is the rotation: the integrators), so positions can steer the deadlock rule.
        risk_kappa: static ``kappa >= 0`` of the risk-aware rows (:func:`_risk_rows`; 0: off, the
            rows of Eq. (11) exactly).
        risk_mode: static ``margin`` or ``chance``.
        row_residual: static; add each obstacle primitive's ``row_correction(x)`` (the fitted
            negative part of its row's HJB residual, ``hjb_jax.learn.row_residual``) to the
            offset of its row (False: the rows of Eq. (11) exactly).
    """

    robot: Robot
    goal: Primitive
    goal_position: Float[Array, " 2"]
    goal_heading: Float[Array, ""]
    goal_velocity: Float[Array, " 2"] | None
    groups: tuple[ObstacleGroup, ...]
    p: Float[Array, ""]
    u_max: Float[Array, ""]
    domain_margin: Float[Array, ""]
    pullback: Float[Array, ""]
    scale: Float[Array, "m m"] | None
    unscale: Float[Array, "m m"] | None
    n_obstacles: int = eqx.field(static=True)
    v_floor: float = eqx.field(static=True, default=1e-6)
    sign: int = eqx.field(static=True, default=1)
    scaled: bool = eqx.field(static=True, default=False)
    deadlock: str = eqx.field(static=True, default="none")
    moving: tuple[bool, ...] = eqx.field(static=True, default=())  # one flag per obstacle (make_composer)
    positional: bool = eqx.field(static=True, default=False)  # the input is a world-frame planar vector
    risk_kappa: float = eqx.field(static=True, default=0.0)
    risk_mode: str = eqx.field(static=True, default="margin")
    row_residual: bool = eqx.field(static=True, default=False)

    def step(self, agent_state: Float[ArrayLike, " n"], element_positions: Float[ArrayLike, "J 2"]
             ) -> tuple[Float[Array, " m"], ComposeInfo]:
        """:func:`compose_step` as a method (the controller interface of ``scenarios``)."""
        return compose_step(self, agent_state, element_positions)

    def with_motion(self, headings: Float[ArrayLike, " J"], velocities: Float[ArrayLike, "J 2"]) -> Composer:
        """This composer for a scene whose obstacles have these headings (J,) and world
        velocities (J, 2), in ``element_positions`` order (jittable and vmappable: a scene that
        draws its elements' motion per seed calls it inside the rollout).

        Each group gets its headings; a group whose relative state reads velocities gets them;
        a speed family's group gets each element's speed along its heading. Nothing is checked
        here (the scene draws motions its primitives serve: :func:`hjb_jax.scenarios.field`
        checks its ranges where it is built); a fixed-speed primitive's velocity must be its
        trained one turned by the heading, as :class:`ElementSpec` checks."""
        th = jnp.asarray(headings, jnp.float32).reshape(self.n_obstacles)
        vel = jnp.asarray(velocities, jnp.float32).reshape(self.n_obstacles, 2)
        groups = []
        for g in self.groups:
            h = _take_rows(th, g.index)
            v = _take_rows(vel, g.index)
            new = eqx.tree_at(lambda t: t.heading, g, h)
            if g.velocity is not None:
                new = eqx.tree_at(lambda t: t.velocity, new, v)
            if g.speed is not None:
                new = eqx.tree_at(lambda t: t.speed, new, v[:, 0] * jnp.cos(h) + v[:, 1] * jnp.sin(h))
            groups.append(new)
        return eqx.tree_at(lambda t: t.groups, self, tuple(groups))

    @property
    def headings(self) -> Float[Array, " J"]:
        """(J,) obstacle headings in ``element_positions`` order."""
        out = jnp.zeros(self.n_obstacles, jnp.float32)
        for g in self.groups:
            out = out.at[np.asarray(g.index)].set(g.heading)
        return out

    @property
    def c(self) -> Float[Array, " J"]:
        """(J,) CBF rates in ``element_positions`` order."""
        out = jnp.zeros(self.n_obstacles, jnp.float32)
        for g in self.groups:
            out = out.at[np.asarray(g.index)].set(g.c)
        return out


class ComposeInfo(NamedTuple):
    """What one composer step saw and decided (a pytree; batches under vmap).

    Attributes:
        V: (J,) ``V_j`` at the agent (0 for inactive obstacles).
        h: (J,) ``h_j = max(V_j, v_floor)^p - V_min`` (0 for inactive obstacles); with
            ``risk.mode=margin``, ``V_min + t kappa sigma_V`` in place of ``V_min``, ``t`` the
            share of the tightening the step kept (``risk_scale``).
        active: (J,) bool, obstacle inside its trusted domain (its row is in the QP).
        G: (J, m) rows of Eq. (11) in the robot's input (world frame for the integrators;
            zero rows for inactive obstacles): ``G u <= rhs``.
        rhs: (J,) right-hand sides (1 for inactive obstacles: ``0 u <= 1``).
        u_goal: (m,) ``u_g``, the goal primitive's input in the robot's input frame.
        feasible: () bool, from :func:`hjb_jax.qcqp.exact.solve`; also False when an input
            position was NaN/inf or a model gave NaN/inf inside its trusted disc.
        violation: () largest normalised row violation of the returned ``u`` (in the scaled
            input ``w = R^{1/2} u`` where the robot's ``R`` is not ``I``).
        deadlock: () bool, the deadlock rule replaced ``u_g`` at this step (``deadlock=tangent``;
            always False otherwise and for the oracle).
        risk_scale: () the share of the risk tightening that the step kept (``risk.kappa > 0``):
            1 when the tightened rows have a solution (or when not even the untightened rows
            have one), less when they had to be relaxed (:func:`_relaxed_risk_solve`), 0 for the
            untightened rows; 1 at ``kappa = 0``.
    """

    V: Float[Array, " J"]
    h: Float[Array, " J"]
    active: Bool[Array, " J"]
    G: Float[Array, "J m"]
    rhs: Float[Array, " J"]
    u_goal: Float[Array, " m"]
    feasible: Bool[Array, ""]
    violation: Float[Array, ""]
    deadlock: Bool[Array, ""] = False
    risk_scale: Float[Array, ""] = 1.0


def make_composer(elements: Sequence[ElementSpec], *, p: float = 1.0, c: float | Sequence[float] = 1.0,
                  V_min: float = 0.6, u_max: float | None = None, domain_margin: float = 1.0,
                  pullback: float = 0.6, v_floor: float = 1e-6, sign: int = 1,
                  clearance: float | None = None, deadlock: str = "none", risk_kappa: float = 0.0,
                  risk_mode: str = "margin", row_residual: bool = False) -> Composer:
    """Pack a validated scene into a :class:`Composer` (not jittable: reads concrete values).

    The defaults were tuned for GP primitives from the default trainer (q = 0.5,
    lambda = 0, training disc 5.5) on street crossings of several densities and
    layouts (``experiments/demo.py``): ``V >= 0.6`` keeps about 0.3 m behind a car
    at 0.8, 0.5 m beside it and 1.25 m ahead of it; the car primitive is trusted
    to 4.5 m (``domain_margin = 1``), beyond which its policy degrades, and the
    goal primitive is read at 60% of its disc (3.3 m), well inside the region
    where its policy is accurate. A goal primitive that is accurate only near its
    element needs a smaller ``pullback`` (with one whose policy was poor beyond
    2 m, 0.9 gave 0% success and 0.35 gave 100%); reading it further out brings
    ``u_g`` closer to the true optimal direction (exact primitives: 0.35 left 3%
    of episodes in QP deadlocks, 0.6 and 0.8 none).

    Args:
        elements: exactly one ``role="goal"`` element and any number of obstacles.
            The order of the obstacles is the order of ``element_positions`` in
            :func:`compose_step`.
        p: sharpening exponent in (0, 1].
        c: CBF rate, a scalar or one per obstacle (``ElementSpec.c`` overrides).
        V_min: safety level >= 0 (the safe set is ``V >= V_min^{1/p}``).
        u_max: input bound; default the goal primitive's ``u_max``.
        domain_margin: shrink each obstacle's trusted disc by this much (>= 0).
        pullback: the goal state is pulled onto ``pullback * goal.domain_radius``, in (0, 1].
        v_floor: floor on ``V`` in Eq. (11), > 0.
        sign: +1 (default). -1 reproduces the paper's printed sign (an erratum; tests only).
        clearance: a safety margin in metres (the agent's radius plus a margin), or None. Given,
            each obstacle primitive gets its own level, :func:`clearance_level`: the smallest
            ``V_min`` whose safe set ``V^p >= V_min`` leaves out every state within
            ``clearance`` of the element, read along the primitive's own level sets (``V_min``
            is then unused).
        deadlock: ``none`` (default) or ``tangent``: where a binding obstacle row holds the agent
            away from the goal, the goal input is turned along that row's boundary
            (:func:`_tangent_goal`; issue 17, item 3).
        risk_kappa: ``kappa >= 0``: tighten each obstacle's row by its primitive's uncertainty
            (:func:`_risk_rows`; every obstacle primitive needs a posterior). 0 (default): off.
        risk_mode: ``margin`` (``V_min + kappa sigma_V``) or ``chance`` (the row's own Gaussian).
        row_residual: tighten each obstacle's row by ``min(r(x), 0)``, the learned pair's HJB
            residual fitted on held-out transitions at training (``Primitive.row_correction``;
            a speed family's, its members' with the value's weights; every obstacle primitive
            needs one: ``trainer.row_residual.enabled``). Where
            ``r < 0`` Eq. (11) over-predicts ``Vdot`` and ``h`` can fall below 0 with no row
            violated; the corrected row is never looser than Eq. (11). False (default): off.
    """
    goals = [e for e in elements if e.role == "goal"]
    if not (math.isfinite(risk_kappa) and risk_kappa >= 0.0):
        raise ValueError(f"risk.kappa must be >= 0 (got {risk_kappa})")
    if risk_mode not in ("margin", "chance"):
        raise ValueError(f"risk.mode must be margin or chance (got {risk_mode!r})")
    if deadlock not in ("none", "tangent"):
        raise ValueError(f"deadlock must be none or tangent (got {deadlock!r})")
    obstacles = [e for e in elements if e.role == "obstacle"]
    if len(goals) != 1:
        raise ValueError(f"a scene needs exactly one goal element (got {len(goals)})")
    if not (math.isfinite(p) and 0.0 < p <= 1.0):
        raise ValueError(f"p must be in (0, 1] (got {p})")
    if not (math.isfinite(V_min) and V_min >= 0.0):
        raise ValueError(f"V_min must be >= 0 (got {V_min})")
    if not (math.isfinite(domain_margin) and domain_margin >= 0.0):
        raise ValueError(f"domain_margin must be >= 0 (got {domain_margin})")
    if not (0.0 < pullback <= 1.0):
        raise ValueError(f"pullback must be in (0, 1] (got {pullback})")
    if sign not in (1, -1):
        raise ValueError(f"sign must be +1 or -1 (got {sign})")
    if not (math.isfinite(v_floor) and v_floor > 0.0):  # V <= 0 with p < 1 would give NaN rows
        raise ValueError(f"v_floor must be > 0 (got {v_floor})")
    for e in elements:  # a NaN weight would silently drop the element's row at every step
        leaves = [np.asarray(x) for x in jax.tree.leaves(eqx.filter(e.primitive, eqx.is_inexact_array))]
        if not all(np.all(np.isfinite(x)) for x in leaves):
            raise ValueError(f"element '{e.name or e.role}': primitive has NaN or inf weights")
    cs = np.broadcast_to(np.asarray(c, dtype=float), (len(obstacles),)) if np.ndim(c) == 0 else \
        np.asarray(c, dtype=float)
    if cs.shape != (len(obstacles),):
        raise ValueError(f"c must be a scalar or one value per obstacle ({len(obstacles)}); "
                         f"got shape {cs.shape}")
    cs = np.array([e.c if e.c is not None else ci for e, ci in zip(obstacles, cs)], dtype=float)
    if not np.all(np.isfinite(cs) & (cs > 0)):
        raise ValueError(f"c must be > 0 (got {cs.tolist()})")
    g = goals[0]
    robot = _scene_robot(g, obstacles)
    u_max = float(g.primitive.u_max) if u_max is None else float(u_max)
    if not (math.isfinite(u_max) and u_max > 0):
        raise ValueError(f"u_max must be > 0 (got {u_max})")
    if risk_kappa > 0:
        for j, e in enumerate(obstacles):
            nm = e.name or f"obstacle {j}"
            if isinstance(e.primitive, SpeedFamily):
                raise ValueError(f"{nm}: risk.kappa > 0 reads each primitive's posterior; a speed family has no "
                                 "single one (use risk.kappa=0 with speed families)")
            if e.primitive.posterior is None:
                raise ValueError(f"{nm}: risk.kappa > 0 needs primitives with a posterior (trained with "
                                 "trainer.posterior.enabled=true); this one has none")
    if row_residual:
        for j, e in enumerate(obstacles):
            nm = e.name or f"obstacle {j}"
            fam = isinstance(e.primitive, SpeedFamily)
            for i, member in enumerate(e.primitive.members if fam else (e.primitive,)):
                if member.row_residual is None:
                    who = f"{nm}, speed family member {i}" if fam else nm
                    raise ValueError(f"{who}: row_residual=true needs primitives with a stored row residual (trained "
                                     "with trainer.row_residual.enabled=true, the default); this one has none")
    by_prim: dict[int, list[int]] = {}
    for j, e in enumerate(obstacles):
        by_prim.setdefault(id(e.primitive), []).append(j)
    f32 = jnp.float32
    reads_vel = _relative_state_reads_velocity(robot)
    levels = {k: float(V_min) if clearance is None else
              clearance_level(obstacles[idx[0]].primitive, clearance, p=p, domain_margin=domain_margin,
                              name=obstacles[idx[0]].name or f"obstacle {idx[0]}")
              for k, idx in by_prim.items()}

    def speeds(idx):
        if not isinstance(obstacles[idx[0]].primitive, SpeedFamily):
            return None
        return jnp.asarray([obstacles[j].speed for j in idx], f32)

    groups = tuple(
        ObstacleGroup(primitive=obstacles[idx[0]].primitive if risk_kappa > 0 else
                      _deployable(obstacles[idx[0]].primitive),  # the posterior reads the model's own rows
                      heading=jnp.asarray([obstacles[j].heading for j in idx], f32),
                      velocity=jnp.asarray([obstacles[j].velocity for j in idx], f32).reshape(len(idx), 2)
                      if reads_vel else None,
                      c=jnp.asarray(cs[idx], f32), V_min=f32(levels[k]), index=tuple(idx), speed=speeds(idx))
        for k, idx in by_prim.items())
    scaled = type(robot).R is not Robot.R
    th = 0.7
    ex = np.asarray(robot.input_from_element_frame(jnp.asarray([1.0, 0.0], jnp.float32), jnp.float32(th)))
    positional = bool(np.allclose(ex, [math.cos(th), math.sin(th)], atol=1e-5))
    eye = jnp.eye(int(robot.input_dim), dtype=f32)
    scale = jnp.asarray(jax.vmap(robot.scale_input, out_axes=1)(eye), f32) if scaled else None  # columns: images of e_i
    unscale = jnp.asarray(jax.vmap(robot.unscale_input, out_axes=1)(eye), f32) if scaled else None
    return Composer(robot=robot, goal=_deployable(g.primitive), goal_position=jnp.asarray(g.position, f32),
                    goal_heading=f32(g.heading), goal_velocity=jnp.asarray(g.velocity, f32) if reads_vel else None,
                    groups=groups, p=f32(p), u_max=f32(u_max), domain_margin=f32(domain_margin),
                    pullback=f32(pullback), scale=scale, unscale=unscale,
                    n_obstacles=len(obstacles), v_floor=float(v_floor), sign=int(sign), scaled=bool(scaled),
                    deadlock=deadlock, positional=positional, risk_kappa=float(risk_kappa), risk_mode=risk_mode,
                    row_residual=bool(row_residual),
                    moving=tuple(isinstance(e.primitive, SpeedFamily) or
                                 bool(np.linalg.norm(np.asarray(e.primitive.velocity, float)) > 0) for e in obstacles))


def clearance_level(prim: Primitive, clearance: float, *, p: float = 1.0, domain_margin: float = 1.0,
                    name: str = "obstacle", n_boundary: int = 256, n_directions: int = 48) -> float:
    """The safety level ``V_min`` (for ``h = V^p - V_min``) that keeps the agent ``clearance``
    metres from the element, read along the primitive's own level sets (issue 17, item 6).

    It is ``(max V)^p`` over the offset curve ``{x : sdf(x) = clearance}`` in the primitive's
    frame: every safe state ``V >= max V`` lies outside the ``clearance``-neighbourhood of the
    element wherever V grows outward along the rays from the element (tested against the exact
    static and moving values). The curve is sampled by moving the points ``b + clearance e``
    (``b`` on the boundary, ``e`` in ``n_directions`` directions) along their normal rays onto
    distance ``clearance``; a unicycle primitive is read at the evaluation headings
    (``reference.choice.evaluation_headings``, the largest counts). Not jittable.

    Raises:
        ValueError: ``clearance`` is not finite and > 0; the curve leaves the primitive's trusted
            disc (``domain_radius - domain_margin``); the primitive's state has coordinates other
            than the position and periodic headings (the double integrator: its V depends on the
            relative velocity, so a distance is no level of it; give ``V_min``).
    """
    from hjb_jax.element.shapes import sdf_of
    from hjb_jax.reference.choice import evaluation_headings

    if not (math.isfinite(clearance) and clearance > 0.0):
        raise ValueError(f"clearance must be > 0 metres (got {clearance})")
    if isinstance(prim, SpeedFamily):
        # The interpolated V is a convex combination of the members', so the largest member level
        # bounds its level on the curve; an exact family is read at speeds across its range.
        if prim.exact:
            from hjb_jax.primitive.exact import exact_primitive

            m = prim.members[0].model
            members = [exact_primitive(m.shape, velocity=(float(v), 0.0), q=float(m.q), method="exact_moving",
                                       domain_radius=float(prim.domain_radius), u_max=float(prim.u_max))
                       for v in np.linspace(*prim.speed_range, 6)]
        else:
            members = list(prim.members)
        return max(clearance_level(mm, clearance, p=p, domain_margin=domain_margin, name=name,
                                   n_boundary=n_boundary, n_directions=n_directions) for mm in members)
    robot = prim.robot
    periodic = tuple(robot.periodic)
    if not all(periodic[2:]):
        raise ValueError(f"{name}: clearance in metres needs a primitive whose state is the position (and "
                         f"headings); robot {robot.name!r} has other coordinates: give V_min instead")
    shape = prim.shape
    b = np.asarray(shape.boundary_points(n_boundary), np.float64)
    a = 2 * np.pi * np.arange(n_directions) / n_directions
    cand = (b[:, None, :] + clearance * np.stack([np.cos(a), np.sin(a)], -1)[None]).reshape(-1, 2)
    # each candidate moved along its own normal ray onto distance ``clearance`` (closest point + r e)
    near = np.asarray(_closest(shape, jnp.asarray(cand, jnp.float32)), np.float64)
    e = cand - near
    norm = np.linalg.norm(e, axis=1)
    ring = (near + clearance * e / np.maximum(norm, 1e-12)[:, None])[norm > 1e-6]
    sd = np.asarray(sdf_of(shape, jnp.asarray(ring, jnp.float32)))
    ring = ring[np.abs(sd - clearance) <= 1e-3 * max(clearance, 1.0)]  # off where another face is nearer
    if len(ring) == 0:
        raise ValueError(f"{name}: no point of the shape's {clearance:g} m offset curve was found")
    trusted = float(prim.domain_radius) - float(domain_margin)
    far = float(np.max(np.linalg.norm(ring, axis=1)))
    if far > trusted:
        raise ValueError(f"{name}: clearance {clearance:g} m reaches {far:.2f} m from the element's "
                         f"centre, outside its trusted disc ({trusted:.2f} m = domain_radius - domain_margin)")
    x = ring
    if len(periodic) > 2:
        k = len(periodic) - 2
        x = np.concatenate([np.c_[ring, np.tile(t, (len(ring), k))] for t in evaluation_headings()])
    V = np.asarray(_values(prim.model, jnp.asarray(x, jnp.float32)))
    if not np.all(np.isfinite(V)):
        raise ValueError(f"{name}: the primitive's V is not finite on the clearance curve")
    return float(max(float(V.max()), 0.0) ** p)


@eqx.filter_jit
def _values(model, x):
    return model.value(x)


@eqx.filter_jit
def _closest(shape, x):
    return shape.closest_point(x)


def _relative_state_reads_velocity(robot: Robot) -> bool:
    """Whether ``robot.relative_state`` depends on the element's world velocity (two probes)."""
    s = jnp.arange(1.0, 1.0 + int(robot.state_dim), dtype=jnp.float32) * 0.37
    p, th = jnp.asarray([0.3, -0.2], jnp.float32), jnp.float32(0.4)
    a = np.asarray(robot.relative_state(s, p, th, jnp.zeros(2, jnp.float32)))
    b = np.asarray(robot.relative_state(s, p, th, jnp.asarray([0.7, -0.5], jnp.float32)))
    return not np.array_equal(a, b)


def _robot_label(robot: Robot) -> str:
    d = robot_to_dict(robot)
    opts = ", ".join(f"{k} {v:g}" for k, v in d["options"].items())
    return f"{d['name']!r} (state_dim {d['state_dim']}{', ' + opts if opts else ''})"


def _scene_robot(goal: ElementSpec, obstacles: Sequence[ElementSpec]) -> Robot:
    """The one robot of a scene: every primitive's ``robot`` must be the goal's (same class and
    options), with two inputs and orthogonal input-frame maps. Raises ``ValueError`` naming ``robot``."""
    robot = goal.primitive.robot
    want = (type(robot), robot_to_dict(robot))
    for e in obstacles:
        r = e.primitive.robot
        if (type(r), robot_to_dict(r)) != want:
            raise ValueError(f"robot: element '{e.name or e.role}' has a primitive trained for robot "
                             f"{_robot_label(r)}, but the goal's primitive was trained for {_robot_label(robot)}; "
                             "compose primitives of one robot")
    if int(robot.input_dim) != 2:
        raise ValueError(f"robot: the composer's exact QP needs a planar input (input_dim 2); robot "
                         f"{robot.name!r} has input_dim {robot.input_dim}")
    # Eq. (11) rows go back to the robot's input by input_from_element_frame, which is right when it
    # is the transpose of input_to_element_frame (true of rotations and of the identity).
    eye = jnp.eye(2, dtype=jnp.float32)
    for th in (0.7, -2.3):
        to = np.asarray(jax.vmap(lambda u, t=th: robot.input_to_element_frame(u, t), out_axes=1)(eye))
        back = np.asarray(jax.vmap(lambda u, t=th: robot.input_from_element_frame(u, t), out_axes=1)(eye))
        if not (np.allclose(back, to.T, atol=1e-5) and np.allclose(to.T @ to, np.eye(2), atol=1e-5)):
            raise ValueError(f"robot: {robot.name!r}'s input_from_element_frame must be the transpose (and "
                             "inverse) of input_to_element_frame, an orthogonal map, for the composer to map "
                             "Eq. (11) rows back to the robot's input")
    return robot


# ----------------------------------------------------------------------------- Eq. (11)
def _vec_mat(v: Float[Array, "n m"], R: Float[Array, "m m"]) -> Float[Array, "n m"]:
    """Rows ``v_i^T R`` as multiply-adds (``m`` is static and tiny: a ``dot`` here would be a
    kernel of its own on CPU)."""
    m = R.shape[0]
    return jnp.stack([sum(v[:, k] * R[k, j] for k in range(m)) for j in range(m)], -1)


def _quad_form(v: Float[Array, "n m"], R: Float[Array, "m m"]) -> Float[Array, " n"]:
    """``v_i^T R v_i`` for each row, as multiply-adds."""
    vR = _vec_mat(v, R)
    return sum(vR[:, k] * v[:, k] for k in range(R.shape[0]))


def cbf_row(V: Float[Array, " n"], u_star: Float[Array, "n 2"], prim: Primitive, c: Float[Array, " n"],
            p, V_min, v_floor: float = 1e-6, sign: int = 1):
    """Eq. (11) of MATH.md (general ``R``, ``u_c`` form via Eq. (10)), in the element frame.

    Divided by ``p V^{p-1}``: returns rows ``a`` (n, 2) and offsets ``b`` (n,) of
    ``a . u <= b`` together with ``h = V^p - V_min`` (n,), with ``V`` floored at
    ``v_floor``. ``sign = -1`` flips the last term (the paper's misprint).
    """
    cost = prim.cost
    Vc = jnp.maximum(V, v_floor)
    Vp = Vc**p
    h = Vp - V_min
    du = u_star - cost.u_c
    a = _vec_mat(du, cost.R)  # a . u = (u* - u_c)^T R u
    quad = 0.5 * _quad_form(u_star, cost.R) - 0.5 * _quad_form(cost.u_c[None], cost.R)[0]
    vdot0 = quad - cost.q + prim.discount * Vc  # Vdot at u = 0, Eq. (10)
    b = (c / p) * h * Vc ** (1.0 - p) + sign * vdot0
    return a, b, h


def _take_rows(x: Float[Array, "J ..."], index: tuple[int, ...]) -> Float[Array, "n ..."]:
    """``x[index]`` for a static index: a slice when the index is a contiguous run."""
    if index == tuple(range(index[0], index[0] + len(index))):
        return x[index[0]:index[0] + len(index)]
    return x[np.asarray(index)]


def relative_states(robot: Robot, agent_state: Float[Array, " n"], positions: Float[Array, "k 2"],
                    headings: Float[Array, " k"], velocities: Float[Array, "k 2"]) -> Float[Array, "k n"]:
    """The agent's relative state in each element's frame, ``robot.relative_state`` per element: (k, n)."""
    return jax.vmap(robot.relative_state, in_axes=(None, 0, 0, 0))(agent_state, positions, headings, velocities)


def from_element_frame(robot: Robot, u_elem: Float[Array, "k m"], headings: Float[Array, " k"]) -> Float[Array, "k m"]:
    """Element-frame inputs (or Eq. (11) rows) back in the robot's input, per element: (k, m)."""
    return jax.vmap(robot.input_from_element_frame)(u_elem, headings)


def _risk_rows(composer: Composer, prim: Primitive, x, V, us, c, V_min, u_nom_elem):
    """Eq. (11) tightened by the primitive's uncertainty (MATH.md section 10), in the element frame.

    ``margin``: ``h = V^p - (V_min + kappa sigma_V(x))``: the uncertainty as a state-dependent
    margin on the safety level (its derivative along the motion would need ``f``, so it enters as
    a level, not as a function of the trajectory).
    ``chance``: the row ``a(u*) . u <= b(V, u*)`` linearised in the uncertain ``V`` and ``u*``
    (independent Gaussians ``sigma_V``, ``sigma_u``) has the std
    ``s(u) = sqrt((c + lambda)^2 sigma_V^2 + sum_k ((R (u - u*))_k sigma_u,k)^2)`` (``p = 1``;
    for ``p < 1`` the ``V`` coefficient is read at ``p = 1``); the row becomes
    ``a . u <= b - kappa s(u_nom)`` with ``s`` read at the goal's input ``u_nom`` (the exact
    chance row is a second-order cone in ``u``; read at ``u_nom`` it stays one half-plane, so
    the exact two-input solver still applies).

    Returns ``a (n, m), b (n,), h (n,), b0 (n,), h0 (n,)``: ``b0`` and ``h0`` are the untightened
    offset and safety value of Eq. (11) (``kappa = 0``), from which the step relaxes the
    tightening when the rows are infeasible (``b - b0`` is proportional to ``h - h0``, so one
    share relaxes both)."""
    k = composer.risk_kappa
    sv = prim.value_std(x)
    a, b0, h0 = cbf_row(V, us, prim, c, composer.p, V_min, composer.v_floor, composer.sign)
    if composer.risk_mode == "margin":
        a, b, h = cbf_row(V, us, prim, c, composer.p, V_min + k * sv, composer.v_floor, composer.sign)
        return a, b, h, b0, h0
    su = prim.policy_std(x)
    du = _vec_mat(u_nom_elem - us, prim.cost.R)
    var = ((c + prim.discount) * sv) ** 2 + jnp.sum((du * su) ** 2, -1)
    return a, b0 - k * jnp.sqrt(var), h0, b0, h0


def _group_rows(composer: Composer, agent_state, pos, u_goal=None):
    """Eq. (11) for every obstacle, group by group (each group's primitive evaluated once on
    its stacked relative states), returned in ``element_positions`` order. ``u_goal``: the goal
    input in the robot's input (read by ``risk_mode=chance`` only).

    Returns ``V, h, active, G, rhs, lost, rhs0, h0``: (K,), (K,), (K,) bool, (K, m), (K,), () bool,
    (K,), (K,); ``rhs0`` and ``h0``: the right-hand sides and safety values without the risk
    tightening (``rhs`` and ``h`` themselves at ``kappa = 0``). ``K = J + E``: the first ``J``
    rows are the obstacles', then one row for the other branch of each obstacle whose primitive is
    ``V = min(W, W o S)`` (``hjb_jax.models.reversal``; :func:`_extra_index` names their obstacles)."""
    robot = composer.robot
    m = int(robot.input_dim)
    parts, extra = [], []
    for grp in composer.groups:
        prim = grp.primitive
        vel = jnp.zeros((len(grp.index), 2), jnp.float32) if grp.velocity is None else grp.velocity
        x = relative_states(robot, agent_state, _take_rows(pos, grp.index), grp.heading, vel)  # (n, d)
        two = _two_branches(grp)
        if grp.speed is not None:
            V, us = prim.value_policy(x, grp.speed)
        elif two:  # V = min(W, W o S): both branches from one evaluation of W
            V, us, Vo, uo = prim.model.branches(x)
        else:
            V, us = prim.model.value_policy(x)
        if composer.risk_kappa > 0:
            u_nom = jax.vmap(robot.input_to_element_frame, in_axes=(None, 0))(u_goal, grp.heading)
            a_loc, b, h, b0, h0 = _risk_rows(composer, prim, x, V, us, grp.c, grp.V_min, u_nom)
        else:
            a_loc, b, h = cbf_row(V, us, prim, grp.c, composer.p, grp.V_min, composer.v_floor,
                                  composer.sign)
            b0, h0 = b, h
        if composer.row_residual:
            corr = prim.row_correction(x, grp.speed) if grp.speed is not None else prim.row_correction(x)
            b, b0 = b + corr, b0 + corr
        in_domain = jnp.sqrt(x[:, 0] * x[:, 0] + x[:, 1] * x[:, 1]) <= prim.domain_radius - composer.domain_margin
        rows = _masked_rows(V, h, from_element_frame(robot, a_loc, grp.heading), b, b0, h0, in_domain)
        parts.append(rows)
        if two:  # the other branch's row too (untightened, uncorrected), wherever the obstacle's row is active:
            # far from the ridge its h is large and the row loose (unicycle crossing, 100 episodes: keeping it
            # only within 0.3 of V gave success 0.88 against 0.89)
            a_o, b_o, h_o = cbf_row(Vo, uo, prim, grp.c, composer.p, grp.V_min, composer.v_floor, composer.sign)
            extra.append(_masked_rows(Vo, h_o, from_element_frame(robot, a_o, grp.heading), b_o, b_o, h_o, rows[2]))
    if not parts:
        J = composer.n_obstacles
        z = jnp.zeros(J, jnp.float32)
        return z, z, jnp.zeros(J, bool), jnp.zeros((J, m), jnp.float32), jnp.ones(J, jnp.float32), \
            jnp.zeros((), bool), jnp.ones(J, jnp.float32), z
    order = np.concatenate([np.asarray(g.index, np.int64) for g in composer.groups])
    out = [jnp.concatenate(cols) if len(cols) > 1 else cols[0] for cols in zip(*parts)]
    if not np.array_equal(order, np.arange(order.size)):  # back to element_positions order
        inv = np.argsort(order)
        out = [o[inv] for o in out]
    if extra:  # after the J rows of element_positions, in _extra_index order
        out = [jnp.concatenate([o, *cols]) for o, cols in zip(out, zip(*extra))]
    V, h, active, G, rhs, lost, rhs0, h0 = out
    return V, h, active, G, rhs, jnp.any(lost), rhs0, h0


def _masked_rows(V, h, a, b, b0, h0, allowed):
    """One group's Eq. (11) rows as the QP reads them: ``(V, h, active, a, b, lost, b0, h0)``, each (n,)
    or (n, m). A row is active where ``allowed`` and finite; an inactive row is ``0 . u <= 1``, and
    ``lost`` flags the allowed rows left out for a non-finite model output."""
    ok = jnp.isfinite(b)
    for k in range(a.shape[1]):
        ok = ok & jnp.isfinite(a[:, k])
    active = allowed & ok
    return (jnp.where(active, V, 0.0), jnp.where(active, h, 0.0), active, jnp.where(active[:, None], a, 0.0),
            jnp.where(active, b, 1.0), allowed & ~ok, jnp.where(active, b0, 1.0), jnp.where(active, h0, 0.0))


def _two_branches(grp) -> bool:
    """The group's primitive is ``V = min(W, W o S)`` (``ReversalModel``; speed families excluded)."""
    from hjb_jax.models.reversal import ReversalModel

    return grp.speed is None and isinstance(grp.primitive.model, ReversalModel)


def _extra_index(composer: Composer) -> tuple[int, ...]:
    """The obstacle index of each row after the first ``J`` (:func:`_group_rows`)."""
    return tuple(i for grp in composer.groups if _two_branches(grp) for i in grp.index)


def _pull_back_state(x: Float[Array, " n"], radius) -> Float[Array, " n"]:
    """The relative state with its *position* moved onto ``|p| <= radius`` along its ray (MATH.md
    section 6); heading or velocity coordinates are kept."""
    if x.shape[-1] == 2:
        return pull_back(x, radius)
    return jnp.concatenate([pull_back(x[:2], radius), x[2:]])


def _mat_vec(A: Float[Array, "m m"], v: Float[Array, "... m"]) -> Float[Array, "... m"]:
    """``A v`` (batched over leading axes of ``v``) as multiply-adds (``m`` static and tiny)."""
    m = A.shape[0]
    return jnp.stack([sum(A[i, k] * v[..., k] for k in range(m)) for i in range(m)], -1)


def compose_step(composer: Composer, agent_state: Float[ArrayLike, " n"],
                 element_positions: Float[ArrayLike, "J 2"],
                 goal_position: Float[ArrayLike, " 2"] | None = None
                 ) -> tuple[Float[Array, " m"], ComposeInfo]:
    """One step of the composed controller, Eq. (12) of MATH.md in the robot's input space
    (section 8). Pure: jit and vmap it.

    Args:
        composer: from :func:`make_composer`.
        agent_state: (n,) the agent's world state, ``n = composer.robot.state_dim``: its position
            for the single integrator, ``(x, y, theta)`` for the unicycle, ``(x, y, vx, vy)``
            for the double integrator.
        element_positions: (J, 2) obstacle positions (world), in the scene's order.
        goal_position: (2,) optional; defaults to ``composer.goal_position``.

    Returns:
        ``u`` (m,) in the robot's input with ``u^T R u <= u_max^2``, and a :class:`ComposeInfo`.

    Raises:
        ValueError: (at trace time) ``agent_state`` is not of shape ``(robot.state_dim,)``.
    """
    robot = composer.robot
    agent_state = jnp.asarray(agent_state, jnp.float32)
    n = int(robot.state_dim)
    if agent_state.shape != (n,):
        raise ValueError(f"agent_state: robot {robot.name!r} has a world state of shape ({n},) "
                         f"(got shape {agent_state.shape})")
    pos = jnp.asarray(element_positions, jnp.float32).reshape(composer.n_obstacles, 2)
    gp = composer.goal_position if goal_position is None else jnp.asarray(goal_position, jnp.float32)
    gv = jnp.zeros(2, jnp.float32) if composer.goal_velocity is None else composer.goal_velocity
    xg = robot.relative_state(agent_state, gp, composer.goal_heading, gv)
    xg = _pull_back_state(xg, composer.pullback * composer.goal.domain_radius)
    u_goal = robot.input_from_element_frame(composer.goal.model.value_policy(xg[None])[1][0], composer.goal_heading)
    finite = jnp.isfinite(u_goal[0])
    for k in range(1, u_goal.shape[0]):
        finite = finite & jnp.isfinite(u_goal[k])
    u_goal = jnp.where(finite, u_goal, 0.0)
    V_all, h_all, act_all, G, rhs, lost, rhs0, h0 = _group_rows(composer, agent_state, pos, u_goal)
    J, ext = composer.n_obstacles, _extra_index(composer)
    if composer.scaled:  # w = L^T u: |w - w_g|^2 = (u - u_g)^T R (u - u_g), G u = (G L^{-T}) w
        w_goal, Gw = _mat_vec(composer.scale, u_goal), _mat_vec(composer.unscale.T, G)
    else:
        w_goal, Gw = u_goal, G
    risk_scale = jnp.ones((), jnp.float32)
    if composer.risk_kappa > 0:
        sol, rhs, risk_scale = _relaxed_risk_solve(w_goal, Gw, rhs, rhs0, composer.u_max)
        h_all = h0 - risk_scale * (h0 - h_all)  # margin mode: the level the kept share enforced
    else:
        sol = qcqp.solve(w_goal, Gw, rhs, composer.u_max)
    stuck = jnp.zeros((), bool)
    if composer.deadlock == "tangent" and composer.n_obstacles > 0:  # no row, no equilibrium to break
        away = None
        if composer.positional:  # unit vectors from each element to the agent, in the (scaled) input
            r = robot.position(agent_state)[None] - pos
            r = r / jnp.maximum(jnp.sqrt(r[:, 0] ** 2 + r[:, 1] ** 2), 1e-12)[:, None]
            away = _mat_vec(composer.scale, r) if composer.scaled else r
            if ext:
                away = jnp.concatenate([away, away[np.asarray(ext)]])
        moving = jnp.asarray(tuple(composer.moving) + tuple(composer.moving[i] for i in ext), bool)
        sol, stuck = _tangent_goal(sol, w_goal, Gw, rhs, act_all, moving, composer.u_max, away=away)
    if composer.scaled:
        sol = sol._replace(u=_mat_vec(composer.unscale, sol.u))
    # Issue 8: non-finite input never gives NaN, and the step says so. A non-finite agent,
    # obstacle or goal position, or a model output that is non-finite inside its trusted
    # disc, leaves rows out of the QP (and a non-finite u_g is read as 0): ``feasible`` is
    # then False. With a NaN agent position every row is out and u = 0.
    inputs_ok = jnp.all(jnp.isfinite(agent_state)) & jnp.all(jnp.isfinite(pos)) & jnp.all(jnp.isfinite(gp))
    info = ComposeInfo(V=V_all[:J], h=h_all[:J], active=act_all[:J], G=G[:J], rhs=rhs[:J], u_goal=u_goal,
                       feasible=sol.feasible & inputs_ok & ~lost, violation=sol.violation, deadlock=stuck,
                       risk_scale=risk_scale)
    return sol.u, info


# The shares of the risk tightening tried, in order, when the tightened rows have no solution.
RISK_LADDER = (1.0, 0.5, 0.25, 0.0)


def _relaxed_risk_solve(w_goal, G, rhs, rhs0, u_max):
    """The QP with the risk-tightened rows ``rhs``, or, when it has no solution, with the largest
    share ``t`` of :data:`RISK_LADDER` of the tightening that does (``rhs0 - t (rhs0 - rhs)``; the
    rows themselves stay, down to the untightened ones at ``t = 0``). When no share has a solution,
    not even the untightened rows, the tightened rows' own least-violation answer (``t = 1``,
    ``feasible`` False), as without the ladder. One batched solve of the ladder (m = 2: a few
    microseconds each).

    Returns ``(sol, rhs_used, t)``; ``t`` is what :attr:`ComposeInfo.risk_scale` reports."""
    ts = jnp.asarray(RISK_LADDER, rhs.dtype)
    rhs_t = rhs0[None] - ts[:, None] * (rhs0 - rhs)[None]
    sols = jax.vmap(lambda r: qcqp.solve(w_goal, G, r, u_max))(rhs_t)
    idx = jnp.argmax(sols.feasible)  # the first feasible share; 0 (t = 1) when there is none
    return jax.tree.map(lambda a: a[idx], sols), rhs_t[idx], ts[idx]


def _tangent_goal(sol, w_goal, G, rhs, active, moving, u_max, progress: float = 0.1, slack_tol: float = 1e-3,
                  away=None):
    """The deadlock rule ``deadlock=tangent`` (issue 17, MATH.md section 11), in the scaled input.

    CLF-CBF QPs have equilibria on the safe set's boundary where a binding row cancels the goal
    term (Reis, Aguiar and Tabuada 2020). Detected without memory, from this step's QP alone:
    a row binds at the solution ``w`` (slack within ``slack_tol``), the QP is feasible, ``u_g``
    is not zero, and the agent makes no progress toward the goal: its speed along ``w_g``
    (``Vdot`` of the goal primitive is ``-w_g . w``, Eq. (10)) is below ``-progress u_max``
    (driven away from the goal, as when a car pushes the agent along its lane), or below
    ``+progress u_max`` against a static element (an equilibrium that waiting cannot undo,
    unlike a moving car that will pass). Resolved by a rotating goal term: ``w_g`` is replaced
    by the binding row's boundary tangent at the same speed, on the side of ``w_g`` (ties turn
    counter-clockwise, so a symmetric head-on case does not stall), and the QP is solved again;
    its solution is kept where it is feasible. Stateless, so jittable and vmappable.

    Against a *static* element, the side also leans toward the element's nearer end: ``away``
    (J, 2), the unit vector from each element's centre to the agent (in the input, for robots
    whose input is a world-frame planar vector), is added to ``w_g``'s direction before the side is
    read. Where ``u_g`` is normal to a flat face (an agent under a wall, the goal straight above)
    ``w_g`` alone is a tie, and its sign flips with learning noise, so the agent slid away from
    the door as often as toward it; the nearer end is the shorter way around a convex element.

    Returns ``(solution, fired)``."""
    w = sol.u
    ng = jnp.sqrt(w_goal[0] * w_goal[0] + w_goal[1] * w_goal[1])
    speed = (w[0] * w_goal[0] + w[1] * w_goal[1]) / jnp.maximum(ng, 1e-12)
    slack = jnp.where(active, rhs - (G[:, 0] * w[0] + G[:, 1] * w[1]), jnp.inf)
    slack = slack / jnp.maximum(jnp.sqrt(G[:, 0] ** 2 + G[:, 1] ** 2), 1e-12)
    j = jnp.argmin(slack)
    binds = slack[j] <= slack_tol
    limit = jnp.where(moving[j], -progress, progress) * u_max
    fired = binds & sol.feasible & (ng > 1e-3) & (speed < limit)
    a = G[j] / jnp.maximum(jnp.sqrt(G[j, 0] ** 2 + G[j, 1] ** 2), 1e-12)
    t = jnp.stack([-a[1], a[0]])  # counter-clockwise of the row's outward normal
    side = (t[0] * w_goal[0] + t[1] * w_goal[1]) / jnp.maximum(ng, 1e-12)
    if away is not None:
        side = side + jnp.where(moving[j], 0.0, t[0] * away[j, 0] + t[1] * away[j, 1])
    t = jnp.where(side < 0, -t, t)
    alt = qcqp.solve(jnp.minimum(ng, u_max) * t, G, rhs, u_max)
    use = fired & alt.feasible
    return jax.tree.map(lambda x, y: jnp.where(use, y, x), sol, alt), use
