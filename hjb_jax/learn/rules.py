"""Update rules: optax-style ``init`` / ``update`` pairs that the training program composes.

A rule sees the model, its own state, one epoch's flat batch of transitions and
the task (cost, discount); it returns the new model and state and a dict of
scalar diagnostics. Swapping the rule never touches the model or the
environment. Each rule owns its settings, a dataclass defined here beside it
(``hjb_jax.config`` nests them under ``trainer.``); its defaults are the
project's defaults, written nowhere else.

Rules provided:

- :func:`maximal_subsolution` (``SubsolutionSettings``): the GP default. Critic
  by the maximal-subsolution QP, actor by Levenberg-Marquardt on Eq. (6)
  (``hjb_jax.learn.subsolution``). Needs a ``LinearHeads`` model.
- :func:`subsolution_distill` (``SubsolutionSettings`` + ``DistillSettings``):
  the MLP default. The same fit in a kernel basis, then projected onto any
  model by Adam (a Sobolev fit of V and grad V, and u*).
- :func:`first_order` (``FirstOrderSettings``): gradient descent on
  ``hjb.hjb_loss`` with an optax transformation (the paper's Adam/SGD protocol).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import optax

from hjb_jax.learn.hjb import LossWeights, hjb_loss
from hjb_jax.learn.subsolution import subsolution_fit
from hjb_jax.models.base import LinearHeads, ValueModel


class Task(eqx.Module):
    """What an update may know of the task: its own cost and discount."""

    cost: Any
    discount: jax.Array


class UpdateRule(NamedTuple):
    """``init(model) -> state``; ``update(model, state, batch, task, epoch) -> (model, state, info)``."""

    init: Callable
    update: Callable


def folded(rule: UpdateRule, fold: Callable) -> UpdateRule:
    """``rule`` reading ``fold(batch)`` instead of each batch (``hjb_jax.models.reversal.fold_transitions``:
    every transition of a reversing robot made a forward one, so the rule learns the forward branch)."""

    def update(model, state, batch, task, epoch):
        return rule.update(model, state, fold(batch), task, epoch)

    return UpdateRule(init=rule.init, update=update)


@dataclass
class SubsolutionSettings:
    """The maximal-subsolution QP (``trainer.subsolution``).

    Attributes:
        ridge: ridge weight on the critic head, relative to the mean objective weight.
        qp_iters: interior-point iteration cap.
        actor_iters: Levenberg-Marquardt iterations of the actor fit (0: no actor fit).
        n_positivity: ``V >= 0`` rows on the first visited states (rarely binding).
        max_contacts: contact rows kept (static shape; padding fills the rest).
        working_set: rows per interior-point solve (constraint generation,
            ``ipm.solve_qp_working_set``); 0: every row at once.
        working_rounds: most constraint-generation rounds.
        actor: ``lm`` (Levenberg-Marquardt on Eq. (6), ``actor_iters`` solves) or ``linear``
            (one linear least-squares solve with a head for ``1/2 u*^T R u*`` plus the critic's
            residual, ``hjb_jax.learn.subsolution.actor_linear``).
        actor_cg_iters: ``actor=linear``: 0 solves directly; > 0 runs that many conjugate-gradient
            steps instead (matrix-free, for 3-D and 4-D grids).
        midpoint: read every row at the middle of its step (``subsolution.midpoints``): second
            order in ``dt`` for a robot whose velocity turns within a step (the unicycle).
        qp_dual_start: the interior-point method's starting multipliers (``ipm.solve_qp``;
            > 0). 1e-3 saves a quarter of the B-spline critic's iterations.
    """

    ridge: float = 1e-3
    qp_iters: int = 50
    actor_iters: int = 8
    n_positivity: int = 2000
    max_contacts: int = 2000
    working_set: int = 0
    working_rounds: int = 8
    actor: str = "lm"
    actor_cg_iters: int = 0
    midpoint: bool = False
    qp_dual_start: float = 1.0


@dataclass
class DistillSettings:
    """The projection of the kernel-basis solution onto the model (``trainer.distill``).

    Attributes:
        fit_steps: Adam steps (one cosine-decayed schedule per epoch).
        fit_batch: visited states per step.
        lr: Adam's initial learning rate (decays to 3% of it).
        w_grad: weight of the grad V term of the Sobolev fit.
        teacher: the basis of stage 1: ``gp`` (the dense GP of ``model.spacing``,
            ``model.lengthscale``, ...) or ``bspline`` (the sparse critic of ``model.knot_spacing``,
            ``model.refine``, ...; trainer/mlp.yaml's choice, with the B-spline trainer's budget).
    """

    fit_steps: int = 2000
    fit_batch: int = 4096
    lr: float = 3e-3
    w_grad: float = 1.0
    teacher: str = "gp"


@dataclass
class FirstOrderSettings:
    """Gradient descent on the weighted HJB loss (``trainer.first_order``).

    Attributes:
        lr, lr_end: cosine-decayed learning rate over the run's epochs.
        w_residual, w_actor_residual, w_contact, w_subsolution, w_positivity:
            the ``hjb.LossWeights``.
        push_start, push_end: the push toward larger V, annealed geometrically
            (0 = off).
    """

    lr: float = 1e-3
    lr_end: float = 1e-4
    w_residual: float = 1.0
    w_actor_residual: float = 0.0
    w_contact: float = 10.0
    w_subsolution: float = 0.0
    w_positivity: float = 0.0
    push_start: float = 0.0
    push_end: float = 0.0


def first_order(s: FirstOrderSettings, epochs: int, optimizer: str = "adam") -> UpdateRule:
    """Gradient steps of ``optimizer`` (``adam``, or ``sgd`` with momentum 0.9) on the weighted
    HJB loss; the learning-rate schedule spans ``epochs`` epochs."""
    if optimizer not in ("adam", "sgd"):
        raise ValueError(f"first_order: optimizer must be adam or sgd (got {optimizer!r})")
    sched = optax.cosine_decay_schedule(s.lr, epochs, alpha=s.lr_end / s.lr)
    tx = optax.adam(sched) if optimizer == "adam" else optax.sgd(sched, momentum=0.9)
    E = float(epochs)

    def weights(epoch):
        frac = jnp.clip(epoch / E, 0.0, 1.0)
        push = s.push_start * (s.push_end / s.push_start) ** frac if s.push_start > 0 else 0.0
        return LossWeights(residual=s.w_residual, actor_residual=s.w_actor_residual, contact=s.w_contact,
                           subsolution=s.w_subsolution, positivity=s.w_positivity, push=push)

    return optax_rule(tx, weights)


def optax_rule(tx: optax.GradientTransformation, weights: Callable[[jax.Array], LossWeights]) -> UpdateRule:
    """Gradient steps of any optax ``tx`` on the HJB loss with ``weights(epoch)`` (may anneal)."""

    def init(model: ValueModel):
        params, _ = eqx.partition(model, model.trainable())
        return tx.init(params)

    def update(model, opt_state, tr, task, epoch):
        params, static = eqx.partition(model, model.trainable())
        w = weights(epoch)

        def loss_fn(p):
            return hjb_loss(eqx.combine(p, static), tr, task.cost, task.discount, w)

        (loss, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        upd, opt_state = tx.update(grads, opt_state, params)
        model = eqx.combine(optax.apply_updates(params, upd), static)
        return model, opt_state, {"loss": loss, **terms}

    return UpdateRule(init, update)


def maximal_subsolution(s: SubsolutionSettings) -> UpdateRule:
    """GP default rule: critic by the maximal-subsolution QP, actor by LM on Eq. (6)."""

    def init(model):
        if not isinstance(model, LinearHeads):
            raise TypeError(f"trainer.rule=maximal_subsolution needs a model linear in its heads "
                            f"(hjb_jax.models.LinearHeads: GP, MLP), got {type(model).__name__}")
        return ()

    def update(model, state, tr, task, epoch):
        model, info = subsolution_fit(model, tr, task, s)
        return model, state, info

    return UpdateRule(init, update)


def subsolution_distill(basis: LinearHeads, s: SubsolutionSettings, d: DistillSettings,
                        seed: int = 0) -> UpdateRule:
    """MLP default rule: the maximal subsolution in a linear basis, then projected onto the model.

    Stage 1 is the maximal-subsolution rule on the epoch's transitions, with ``basis`` (an
    untrained B-spline or GP, ``DistillSettings.teacher``) as the basis: the QP for V, then the
    actor fit of ``s.actor`` for u*. Stage 2 fits the model's critic
    to that V *and its gradient* (a Sobolev fit, so that ``jax.grad`` of the
    model's V carries the policy-relevant shape) and its actor to that u*, by
    Adam on minibatches of the visited states. Both stages see only the
    transitions; the kernel basis is a solver device that the primitive does not
    keep: with an MLP the result is a plain MLP whose evaluation cost does not
    grow with base points.

    Why not Adam on the HJB loss directly: the maximal-subsolution problem is
    non-convex in MLP weights, and every first-order variant we measured
    (annealed push-up + subsolution hinge, full residual, head-QP polish)
    stalled at V rel. RMSE 0.35-0.67 on the static rectangle (README).
    """
    tx = optax.adam(optax.cosine_decay_schedule(d.lr, d.fit_steps, alpha=0.03))

    def init(model: ValueModel):
        if not isinstance(basis, LinearHeads):
            raise TypeError(f"subsolution_distill: the basis must be linear in its heads (got {type(basis).__name__})")
        return ()

    def update(model, state, tr, task, epoch):
        teacher, qp_info = subsolution_fit(basis, tr, task, s)
        X = tr.x
        Vt, Gt, Ut = teacher.value(X), teacher.grad_value(X), teacher.policy(X)
        sv = jnp.mean(Vt**2) + 1e-12
        sg = jnp.mean(jnp.sum(Gt**2, -1)) + 1e-12
        su = jnp.mean(jnp.sum(Ut**2, -1)) + 1e-12
        params, static = eqx.partition(model, model.trainable())

        def loss_fn(p, idx):
            m = eqx.combine(p, static)
            x = X[idx]
            lv = jnp.mean((m.value(x) - Vt[idx]) ** 2) / sv
            lg = jnp.mean(jnp.sum((m.grad_value(x) - Gt[idx]) ** 2, -1)) / sg
            lu = jnp.mean(jnp.sum((m.policy(x) - Ut[idx]) ** 2, -1)) / su
            return lv + d.w_grad * lg + lu, (lv, lg, lu)

        def step(carry, key):
            p, o = carry
            idx = jax.random.randint(key, (d.fit_batch,), 0, X.shape[0])
            (loss, parts), g = jax.value_and_grad(loss_fn, has_aux=True)(p, idx)
            upd, o = tx.update(g, o, p)
            return (optax.apply_updates(p, upd), o), (loss, *parts)

        keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), epoch), d.fit_steps)
        (params, _), (loss, lv, lg, lu) = jax.lax.scan(step, (params, tx.init(params)), keys)
        info = {**qp_info, "teacher_loss": qp_info["loss"], "loss": loss[-1], "fit_value": lv[-1],
                "fit_grad": lg[-1], "fit_policy": lu[-1]}
        return eqx.combine(params, static), state, info

    return UpdateRule(init, update)
