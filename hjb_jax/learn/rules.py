"""Update rules: optax-style ``init`` / ``update`` pairs that the trainer composes.

A rule sees the model, its own state, one epoch's flat batch of transitions and
the task (cost, discount, epoch index); it returns the new model and state and
a dict of scalar diagnostics. Swapping the rule never touches the model or the
environment.

Rules provided:

- ``first_order(optax_tx, weights)``: gradient descent on ``hjb.hjb_loss`` with
  any optax transformation (the paper's Adam/SGD protocol, and the MLP default).
- ``maximal_subsolution(...)``: the GP default. The critic is the *maximal
  subsolution* over the observed transitions (MATH.md section 2): maximise the
  mean of ``V`` over the visited states subject to ``A_critic >= 0`` on every
  transition, ``V <= 0`` at every contact state and ``V >= 0`` on the visited
  states. Because the GP is linear in ``mu_V`` this is a convex QP (an LP plus
  a tiny ridge) that a dense interior-point method solves exactly in a few
  seconds; no annealing schedule to tune and, unlike least squares on Eq. (6),
  no drift to the lower a.e. solutions when the element moves. The actor is
  then fitted to Eq. (6) with the critic fixed, by Levenberg-Marquardt (the
  residual is quadratic in ``mu_u``).
- ``gauss_newton(...)``: Levenberg-Marquardt on the whole Eq. (6) residual plus
  the annealed push-up, for models linear in their critic parameters (GP). It is
  kept as the measured alternative (MATH.md section 2 table).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import optax

from hjb_jax.learn.hjb import LossWeights, hjb_loss
from hjb_jax.learn.ipm import solve_qp
from hjb_jax.models.gp import GPModel


class Task(eqx.Module):
    """What an update may know of the task: its own cost and discount."""

    cost: Any
    discount: jax.Array


class UpdateRule(NamedTuple):
    """``init(model) -> state``; ``update(model, state, batch, task, epoch) -> (model, state, info)``."""

    init: Callable
    update: Callable


def trainable(model):
    """Filter spec of the trained leaves: ``mu_v``/``mu_u`` for a GP, all MLP weights otherwise."""
    spec = jax.tree.map(lambda _: False, model)
    if isinstance(model, GPModel):
        return eqx.tree_at(lambda m: (m.mu_v, m.mu_u), spec, (True, True))
    spec = jax.tree.map(eqx.is_inexact_array, model)
    return eqx.tree_at(lambda m: (m.input_scale, m.value_scale), spec, (False, False))



def first_order(tx: optax.GradientTransformation,
                weights: Callable[[jax.Array], LossWeights]) -> UpdateRule:
    """Gradient steps of ``tx`` on the weighted HJB loss; ``weights(epoch)`` may anneal."""

    def init(model):
        params, _ = eqx.partition(model, trainable(model))
        return tx.init(params)

    def update(model, opt_state, tr, task, epoch):
        params, static = eqx.partition(model, trainable(model))
        w = weights(epoch)

        def loss_fn(p):
            return hjb_loss(eqx.combine(p, static), tr, task.cost, task.discount, w)

        (loss, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        upd, opt_state = tx.update(grads, opt_state, params)
        model = eqx.combine(optax.apply_updates(params, upd), static)
        return model, opt_state, {"loss": loss, **terms}

    return UpdateRule(init, update)


def _unit_rows(A, b):
    n = jnp.linalg.norm(A, axis=1)
    s = jnp.where(n > 1e-12, 1.0 / jnp.maximum(n, 1e-12), 1.0)
    return A * s[:, None], b * s


def critic_qp(model: GPModel, tr, task: Task, reg: float = 1e-3, iters: int = 50,
              n_positivity: int = 2000, max_contacts: int = 2000):
    """The maximal-subsolution QP for ``mu_V`` (see module docstring).

    Rows (all ``<=``), one set per transition i:
        subsolution: ``-(dJ(x_i).xdot_i - lambda J(x_i)) mu_V <= C(x_i, u_i)``;
        contact (terminated i) ``J(x_next_i) mu_V <= 0``;
    and positivity ``-J(x_i) mu_V <= 0`` on the first ``n_positivity`` states
    (positivity rarely binds; a subset keeps the QP small).
    Objective: minimise ``-mean_i J(x_i) mu_V + reg/2 * mean|w| |mu_V|^2``.

    The QP is assembled and solved in float64 inside a scoped ``jax.enable_x64``
    (the rest of the program stays float32): in float32 the interior-point
    iteration stalls from round-off near the end of the central path (measured on
    the static rectangle: not converged, V rel. RMSE 0.6 instead of 0.03).

    Returns:
        ``(mu_v (n,) in the model's dtype, IPMResult)``.
    """
    out_dtype = model.critic_head.dtype
    with jax.enable_x64(True):
        f64 = lambda a: a.astype(jnp.float64) if eqx.is_inexact_array(a) else a  # noqa: E731
        model64, tr64 = jax.tree.map(f64, (model, tr))
        task64 = jax.tree.map(f64, task)
        z, res = _critic_qp64(model64, tr64, task64, reg, iters, n_positivity, max_contacts,
                              whiten=not isinstance(model, GPModel))
    return z.astype(out_dtype), res


def _critic_qp64(model, tr, task, reg, iters, n_positivity, max_contacts, whiten):
    J = model.critic_features(tr.x)
    D = model.critic_directional(tr.x, tr.xdot)
    A1 = -(D - task.discount * J)
    b1 = tr.cost
    # Contact rows: inactive padding (0 mu <= 1) where the transition did not terminate.
    # The first ``max_contacts`` terminated transitions (static shape); padding rows
    # ``0 mu <= 1`` fill the rest.
    idx = jnp.argsort(~tr.terminated, stable=True)[:max_contacts]
    term = tr.terminated[idx]
    A2 = jnp.where(term[:, None], model.critic_features(tr.x_next[idx]), 0.0)
    b2 = jnp.where(term, 0.0, 1.0)
    A3 = -J[:n_positivity]
    b3 = jnp.zeros(A3.shape[0], b1.dtype)
    A = jnp.concatenate([A1, A2, A3])
    b = jnp.concatenate([b1, b2, b3])
    w = jnp.mean(J, 0)
    if whiten:
        # Solve in coordinates where the features on the data are orthonormal
        # (head = T z), dropping directions the data cannot see. MLP features are
        # nearly collinear (condition ~1e8 at init) and the Newton matrix would be
        # singular even in float64.
        _, S, Vt = jnp.linalg.svd(J, full_matrices=False)
        keep = S > 1e-7 * S[0]
        T = jnp.where(keep[None, :], Vt.T / jnp.where(keep, S, 1.0)[None, :], 0.0)
        A, w = A @ T, w @ T
    A, b = _unit_rows(A, b)
    n = w.shape[0]
    P = reg * jnp.mean(jnp.abs(w)) * jnp.eye(n, dtype=w.dtype)
    res = solve_qp(P, -w, A, b, iters=iters)
    z = T @ res.z if whiten else res.z
    return z, res


def actor_lm(model: GPModel, tr, task: Task, iters: int = 8, damping: float = 1e-3,
             max_points: int = 12000):
    """Fit ``mu_u`` to the Eq. (6) residual with the critic fixed (Levenberg-Marquardt).

    ``r_i = 1/2 (u_i - J_i mu_u)^T R (u_i - J_i mu_u) - A_critic_i``.
    Uses the first ``max_points`` transitions (the actor has 2n parameters; more
    points cost time and buy no accuracy). Returns ``(mu_u (n, 2), final RMS residual)``.
    """
    tr = jax.tree.map(lambda a: a[:max_points], tr)
    R = task.cost.R
    V = model.value(tr.x)
    gV = jnp.sum(model.grad_value(tr.x) * tr.xdot, -1)
    a_critic = tr.cost + gV - task.discount * V
    J = model.actor_features(tr.x)
    N, n = J.shape

    def resid(mu_u):
        us = J @ mu_u
        du = tr.u - us
        return 0.5 * jnp.einsum("ni,ij,nj->n", du, R, du) - a_critic, us

    def body(_, mu_u):
        r, us = resid(mu_u)
        g = (us - tr.u) @ R.T  # dr/du*, (N, 2)
        Jr = (J[:, :, None] * g[:, None, :]).reshape(N, 2 * n)
        H = Jr.T @ Jr
        lam = damping * jnp.trace(H) / (2 * n)
        step = jnp.linalg.solve(H + lam * jnp.eye(2 * n, dtype=H.dtype), r @ Jr)
        return mu_u - step.reshape(n, 2)

    mu_u = jax.lax.fori_loop(0, iters, body, model.actor_head)
    r, _ = resid(mu_u)
    return mu_u, jnp.sqrt(jnp.mean(r**2))


def subsolution_fit(model, tr, task: Task, reg: float, qp_iters: int, actor_iters: int, n_positivity: int,
                    max_contacts: int):
    """Critic by the maximal-subsolution QP, then actor by LM: ``(model, info)`` with the QP diagnostics."""
    mu_v, res = critic_qp(model, tr, task, reg, qp_iters, n_positivity, max_contacts)
    model = model.with_heads(critic_head=mu_v)
    mu_u, r_rms = actor_lm(model, tr, task, actor_iters)
    model = model.with_heads(actor_head=mu_u)
    info = {"loss": 0.5 * r_rms**2, "qp_gap": res.gap, "qp_primal": res.primal_residual,
            "qp_dual": res.dual_residual, "qp_converged": res.converged.astype(jnp.float32),
            "qp_iterations": res.iterations}
    return model, info


def maximal_subsolution(reg: float = 1e-3, qp_iters: int = 50, actor_iters: int = 8,
                        n_positivity: int = 2000, max_contacts: int = 2000) -> UpdateRule:
    """GP default rule: critic by the maximal-subsolution QP, actor by LM on Eq. (6)."""

    def init(model):
        if not hasattr(model, "critic_features"):
            raise TypeError(f"trainer.rule=maximal_subsolution needs a model linear in its heads "
                            f"(GPModel, MLPModel), got {type(model).__name__}")
        return ()

    def update(model, state, tr, task, epoch):
        model, info = subsolution_fit(model, tr, task, reg, qp_iters, actor_iters, n_positivity, max_contacts)
        return model, state, info

    return UpdateRule(init, update)


def subsolution_distill(aux: GPModel, reg: float = 1e-3, qp_iters: int = 50, actor_iters: int = 8,
                        n_positivity: int = 2000, max_contacts: int = 2000, fit_steps: int = 3000,
                        fit_batch: int = 4096, lr: float = 3e-3, w_grad: float = 1.0,
                        seed: int = 0) -> UpdateRule:
    """MLP default rule: the maximal subsolution in a kernel basis, then projected onto the MLP.

    Stage 1 is the GP default rule on the epoch's transitions, with ``aux`` (a GP
    skeleton: base points, lengthscale) as the basis: the maximal-subsolution QP
    for V, Levenberg-Marquardt on Eq. (6) for u*. Stage 2 fits the MLP critic to
    that V *and its gradient* (a Sobolev fit, so that ``jax.grad`` of the MLP's
    V carries the policy-relevant shape) and the MLP actor to that u*, by Adam
    on minibatches of the visited states. Both stages see only the transitions;
    the kernel basis is a solver device that the primitive does not keep: the
    result is a plain MLP whose evaluation cost does not grow with base points.

    Why not Adam on the HJB loss directly: the maximal-subsolution problem is
    non-convex in MLP weights, and every first-order variant we measured
    (annealed push-up + subsolution hinge, full residual, head-QP polish)
    stalled at V rel. RMSE 0.35-0.67 on the static rectangle (README).
    """
    tx = optax.adam(optax.cosine_decay_schedule(lr, fit_steps, alpha=0.03))

    def init(model):
        if isinstance(model, GPModel):
            raise TypeError("trainer.rule=distill fits an MLP; a GP model uses maximal_subsolution directly")
        return ()

    def update(model, state, tr, task, epoch):
        teacher, qp_info = subsolution_fit(aux, tr, task, reg, qp_iters, actor_iters, n_positivity,
                                           max_contacts)
        X = tr.x
        Vt, Gt, Ut = teacher.value(X), teacher.grad_value(X), teacher.policy(X)
        sv = jnp.mean(Vt**2) + 1e-12
        sg = jnp.mean(jnp.sum(Gt**2, -1)) + 1e-12
        su = jnp.mean(jnp.sum(Ut**2, -1)) + 1e-12
        params, static = eqx.partition(model, trainable(model))

        def loss_fn(p, idx):
            m = eqx.combine(p, static)
            x = X[idx]
            lv = jnp.mean((m.value(x) - Vt[idx]) ** 2) / sv
            lg = jnp.mean(jnp.sum((m.grad_value(x) - Gt[idx]) ** 2, -1)) / sg
            lu = jnp.mean(jnp.sum((m.policy(x) - Ut[idx]) ** 2, -1)) / su
            return lv + w_grad * lg + lu, (lv, lg, lu)

        def step(carry, key):
            p, o = carry
            idx = jax.random.randint(key, (fit_batch,), 0, X.shape[0])
            (loss, parts), g = jax.value_and_grad(loss_fn, has_aux=True)(p, idx)
            upd, o = tx.update(g, o, p)
            return (optax.apply_updates(p, upd), o), (loss, *parts)

        keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), epoch), fit_steps)
        (params, _), (loss, lv, lg, lu) = jax.lax.scan(step, (params, tx.init(params)), keys)
        info = {**qp_info, "teacher_loss": qp_info["loss"], "loss": loss[-1], "fit_value": lv[-1],
                "fit_grad": lg[-1], "fit_policy": lu[-1]}
        return eqx.combine(params, static), state, info

    return UpdateRule(init, update)
