"""Policy evaluation by simulation, and the gap ``V - V^pi`` as an error indicator of a learned V.

``V^pi(x)`` is the discounted cost that a primitive's own policy pays from ``x`` until it reaches
the element, measured by stepping the simulator (the same ``hjb_jax.element.env.step`` that the
exploration reads, so nothing about ``f`` or ``g`` is used). For any policy ``V^pi >= V*``, and for
a near-optimal one the suboptimality ``V^pi - V*`` is second order in the policy's error. So

    V - V*  =  (V - V^pi)  +  (V^pi - V*)

splits the value's error into a part that can be measured without the exact solution (the *gap*
``V - V^pi``) and a small part of one sign. Measured on the default B-spline primitives (static 4x2
rectangle and the car at 0.8, seeds 0-2, 2026-12-24): the gap's magnitude ranks the true error
with a Spearman correlation of 0.56 to 0.74, against -0.02 to 0.17 for the posterior's ``sigma_V``
(docs/uncertainty.md, ``experiments/value_gap.py``); stored as a field (:func:`fit_field`), 0.52
to 0.71.

The episode ends at contact (the simulator's event detection: the last step is cut at the
crossing, and only that fraction of the step is charged), or when it leaves the training disc or
runs out of steps (``reached`` false: the gap is not defined there). Inputs are held for one step
(zero-order hold), so ``V^pi`` is the cost of the policy sampled every ``dt``.
"""

from __future__ import annotations

from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from hjb_jax.element import env as envlib
from hjb_jax.models.bspline import BSplineModel


def evaluation_params(params: envlib.EnvParams, dt: float | None = None, u_bound: float = 10.0) -> envlib.EnvParams:
    """``params`` for policy evaluation: the input ball centred at 0 with radius ``u_bound`` (wide
    enough that a policy's inputs are not clipped; the exploration ball may be offset), and the
    step ``dt`` when given."""
    p = eqx.tree_at(lambda q: (q.u_bound, q.u_center), params,
                    (jnp.asarray(u_bound, jnp.float32), jnp.zeros_like(params.u_center)))
    return p if dt is None else eqx.tree_at(lambda q: q.dt, p, jnp.asarray(dt, jnp.float32))


def policy_cost(params: envlib.EnvParams, policy: Callable, x0: Float[Array, " n"], n_steps: int,
                discount: float) -> tuple[Float[Array, ""], Bool[Array, ""]]:
    """``(V^pi(x0), reached)``: the discounted cost of ``policy`` from ``x0`` until contact.

    Args:
        params: the simulator (see :func:`evaluation_params`).
        policy: ``(n,) -> (m,)``, the input at one state.
        x0: (n,) start state, outside the element.
        n_steps: most steps (static).
        discount: lambda >= 0; each step of length ``h`` is charged ``C (1 - e^(-lambda h)) / lambda``
            times the discount at its start (``C h`` at lambda = 0).

    Returns:
        ``J`` () and ``reached`` (): whether the episode ended in contact within ``n_steps``
        without leaving the disc. Pure; vmap it over start states.
    """
    lam = jnp.asarray(discount, params.dt.dtype)

    def body(carry, _):
        x, J, disc, alive, reached = carry
        # t = 0 at every step: the episode's own step limit is n_steps, not params.max_steps
        state = envlib.EnvState(x=x, t=jnp.zeros((), jnp.int32), key=jax.random.PRNGKey(0))
        _, tr, tau = envlib.step_timed(params, state, policy(x))
        h = tau * params.dt
        w = jnp.where(lam > 0, -jnp.expm1(-lam * h) / jnp.where(lam > 0, lam, 1.0), h)
        J = J + jnp.where(alive, disc * tr.cost * w, 0.0)
        reached = reached | (alive & tr.terminated)
        alive = alive & ~(tr.terminated | tr.truncated)
        return (tr.x_next, J, disc * jnp.exp(-lam * h), alive, reached), None

    zero = jnp.zeros((), params.dt.dtype)
    init = (x0, zero, zero + 1.0, jnp.asarray(True), jnp.asarray(False))
    (_, J, _, _, reached), _ = jax.lax.scan(body, init, None, length=n_steps)
    return J, reached


def value_gap(model, params: envlib.EnvParams, x: Float[Array, "N n"], n_steps: int,
              discount: float) -> tuple[Float[Array, " N"], Float[Array, " N"], Bool[Array, " N"]]:
    """``(V - V^pi, V^pi, reached)`` at the states ``x`` (N, n) for a model with ``value`` (N, n) ->
    (N,) and ``policy`` (N, n) -> (N, m) (a primitive's ``model``, or an exact one).

    ``params`` as :func:`evaluation_params` gives it; ``n_steps`` must let the policy reach the
    element from every state (``reached`` says where it did: elsewhere the gap is meaningless).
    """
    pol = lambda s: model.policy(s[None])[0]  # noqa: E731
    J, reached = jax.vmap(lambda s: policy_cost(params, pol, s, n_steps, discount))(x)
    return model.value(x) - J, J, reached


def fit_field(x: Float[ArrayLike, "N 2"], y: Float[ArrayLike, " N"], radius: float, spacing: float,
              ridge: float = 1e-3) -> BSplineModel:
    """A smooth field of ``y`` over the plane: ridge least squares on a cubic B-spline over the disc
    of ``radius``, at node ``spacing`` (:func:`hjb_jax.learn.row_residual.fit_on_basis`: sparse
    design and Gram matrices); its ``value(x)`` (N, 2) -> (N,) reads the field (one basis
    evaluation per point, jittable). ``ridge`` is relative to the Gram matrix's mean diagonal.
    """
    from hjb_jax.learn.row_residual import fit_on_basis

    return fit_on_basis(BSplineModel.on_disc(radius, spacing, m=1), x, y, ridge)


# one compiled rollout program per model structure and step count (Python ints and floats are static
# under filter_jit), so a second field of a same-sized primitive does not compile again
_gaps = eqx.filter_jit(value_gap)


# the fitted field at its own starts, compiled (eagerly, one dispatch per op: 1.2 s)
_field_value = eqx.filter_jit(lambda field, x: field.value(x))


@eqx.filter_jit
def _starts(params: envlib.EnvParams, key, n: int) -> Float[Array, "n d"]:
    """``n`` start states of the exploration's start law, one compiled program (run eagerly, the
    vmapped rejection sampler dispatched its ops one by one: 2.8 s of a 7.7 s field)."""
    return jax.vmap(lambda k: envlib.sample_state(params, k))(jax.random.split(key, n))


def error_field(model, params: envlib.EnvParams, discount: float, key, n_starts: int, dt: float,
                horizon: float, spacing: float, unreached: str = "bound") -> tuple[BSplineModel | None, float, dict]:
    """A stored field of the gap's magnitude, for ``sigma_V`` (``trainer.posterior.error_field``).

    ``n_starts`` fresh starts of the exploration's start law (``params``: uniform in the disc, a
    share within ``near_band`` of the element), the model's own policy simulated from each at step
    ``dt`` for at most ``horizon`` seconds (:func:`value_gap`), ``|V - V^pi|`` at those that reach
    the element and its lower bound ``max(J - V, 0)`` at those that do not (``unreached="bound"``;
    ``"skip"`` leaves them out; ``J``: the cost paid until the rollout stopped, ``<= V^pi``), fitted on a cubic
    B-spline of ``spacing`` over the disc (:func:`fit_field`), and its scale ``c``: the 68% quantile
    of ``y / field`` over the fitted starts (no exact solution).

    ``"bound"`` (the pipeline's default) is the honest error bar where the policy fails, and it is
    large there: on a 5,000-transition car whose policy fails from 56% of the grid it lifted
    calibration (k = 1 / 2 coverage 0.52 / 0.54 -> 0.99 / 1.00, Spearman 0.01 -> 0.84). The
    composer relaxes risk rows that it makes infeasible (``compose.composer._relaxed_risk_solve``;
    without that, ``risk.kappa=2 risk.mode=chance`` collided on 92% of 200 crossings with it).
    ``"skip"`` fits the starts that arrived only (docs/uncertainty.md).

    Returns ``(field, c, stats)``: ``field.value(x)`` (N, 2) -> (N,) (may dip below 0 between data:
    clip it), or None with ``stats["why"]`` when fewer than 100 starts reach the element;
    ``stats``: ``starts``, ``reached``, ``gap_rms`` (over the starts that reached the element).
    """
    if unreached not in ("skip", "bound"):  # before any rollout
        raise ValueError(f"error_field: unreached must be 'skip' or 'bound' (got {unreached!r})")
    ep = evaluation_params(params, dt=dt)
    starts = _starts(params, key, n_starts)
    steps = max(1, int(round(horizon / dt)))
    gap, _, ok = _gaps(model, ep, starts, steps, float(discount))
    ok, gap = np.asarray(ok), np.asarray(gap, np.float64)
    # A rollout that does not reach the element still paid J so far, and V^pi >= J (costs are >= 0),
    # so |V - V^pi| >= max(J - V, 0): "bound" fits that lower bound there. "skip" leaves those starts
    # out: the field then holds where the policy works and misses where it does not (an
    # under-trained car's policy failed from 24-56% of the evaluation grid, where its V errs 5-10x more).
    y = np.where(ok, np.abs(gap), np.maximum(-gap, 0.0))
    X = np.asarray(starts)[:, :2]
    stats = {"starts": int(n_starts), "reached": int(ok.sum()),
             "gap_rms": float(np.sqrt(np.mean(y[ok] ** 2))) if ok.any() else float("nan")}
    if unreached == "skip":
        X, y = X[ok], y[ok]
    if ok.sum() < 100:
        stats["why"] = (f"only {int(ok.sum())} of {n_starts} rollouts of the learned policy reached the element "
                        f"within {horizon:g} s")
        return None, float("nan"), stats
    fitted = fit_field(X, y, float(params.domain_radius) + 0.1, spacing)
    fx = np.maximum(np.asarray(_field_value(fitted, jnp.asarray(X, jnp.float32)), np.float64), 0.0)
    c = float(np.quantile(y / np.maximum(fx, 1e-12), 0.68))
    return fitted, c, stats
