"""Robots that drive either way: V as the smaller of a forward branch and its reversal.

A unicycle that may reverse has an exact symmetry (MATH.md section 8): the state with the
heading turned by pi, driven at ``-v``, moves exactly as the original one at ``v``,

    g(S x) S_u u = g(x) u,   f(S x) = f(x),   C(S_u u) = C(u),

with ``S x = (p, theta + pi)`` and ``S_u (v, omega) = (-v, omega)``; contact reads the position
only. So ``V(S x) = V(x)``, and ``V`` is the smaller of two values: driving forward (``v >= 0``)
from ``x``, and driving forward from ``S x`` (which is reversing from ``x``),

    V(x) = min(W(x), W(S x)),      W = the value with ``v >= 0`` only.

Where the two tie (the agent side-on to where it must go), ``V`` has a ridge and ``v*`` changes
sign across it. A smooth basis fitted to ``V`` rounds the ridge over about one node spacing, and
in that band ``u*`` points the wrong way (measured: 7% of the evaluation states, docs/robots.md).
``W`` has no ridge where it is the smaller branch (its own kink, heading straight away from the
element, is where reversing wins), so a smooth basis fitted to ``W`` and the exact ``min`` give
the ridge sharp.

Learning ``W`` needs nothing but the transitions: a transition with ``v < 0`` from ``x`` is a
transition with ``-v`` from ``S x`` (:func:`fold_transitions`), so every transition becomes a
forward one (``hjb_jax.learn.rules.folded``), and the maximal subsolution of the folded rows is
the maximal subsolution of the forward problem. Equality ``V = min(W, W o S)`` assumes that an
optimal path does not switch between driving forward and reversing; the grid solver confirms it
for the rectangle, static and moving (``tests/test_reversal.py``: 0.3% relative RMSE).

A robot declares the symmetry as ``Robot.reversal = (angle_index, speed_index)``.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from hjb_jax.element.env import Transition
from hjb_jax.element.robots import wrap_angle
from hjb_jax.models.base import ValueModel


def reverse_state(x: Float[Array, "... n"], angle: int) -> Float[Array, "... n"]:
    """``S x``: coordinate ``angle`` turned by pi and wrapped to ``[-pi, pi)``; (..., n) -> (..., n)."""
    return x.at[..., angle].set(wrap_angle(x[..., angle] + math.pi))


def reverse_input(u: Float[Array, "... m"], speed: int) -> Float[Array, "... m"]:
    """``S_u u``: input ``speed`` negated; (..., m) -> (..., m)."""
    return u.at[..., speed].multiply(-1.0)


def fold_transitions(tr: Transition, angle: int, speed: int) -> Transition:
    """Every transition with ``u[speed] < 0`` replaced by its reversal (leaves ``(N, ...)``).

    ``x`` and ``x_next`` become ``S x`` and ``S x_next``, ``u`` becomes ``S_u u``; ``xdot``, the
    cost and the flags are unchanged (S shifts the angle by a constant)."""
    back = tr.u[:, speed] < 0
    col = back[:, None]
    return tr._replace(x=jnp.where(col, reverse_state(tr.x, angle), tr.x),
                       x_next=jnp.where(col, reverse_state(tr.x_next, angle), tr.x_next),
                       u=jnp.where(col, reverse_input(tr.u, speed), tr.u))


class ReversalModel(ValueModel):
    """``V(x) = min(W(x), W(S x))`` and the ``u*`` of the smaller branch, from a model ``forward`` of ``W``.

    Attributes:
        forward: the forward branch ``W`` (any :class:`ValueModel`; trained on folded transitions).
        angle: index of the heading in the state (turned by pi).
        speed: index of the signed speed in the input (negated).
    """

    forward: ValueModel
    angle: int = eqx.field(static=True)
    speed: int = eqx.field(static=True)

    @property
    def d(self) -> int:
        """The state dimension (the forward branch's)."""
        return self.forward.d

    def _at_both(self, fn, x: Float[Array, "N n"]):
        """``fn`` of the forward branch at ``x`` and at ``S x`` in one call: each output's two halves."""
        n = x.shape[0]
        out = fn(jnp.concatenate([x, reverse_state(x, self.angle)]))
        return jax.tree.map(lambda a: (a[:n], a[n:]), out)

    def branches(self, x: Float[Array, "N n"]):
        """``(V, u*, V_other, u*_other)``, each (N,) or (N, m): the smaller branch and the other one, each
        with its input in the frame of ``x`` (the composer keeps an Eq. (11) row for both)."""
        (Vf, Vb), (uf, ub) = self._at_both(self.forward.value_policy, x)
        back = Vb < Vf
        ub = reverse_input(ub, self.speed)
        col = back[:, None]
        return (jnp.where(back, Vb, Vf), jnp.where(col, ub, uf), jnp.where(back, Vf, Vb), jnp.where(col, uf, ub))

    def value_policy(self, x: Float[Array, "N n"]) -> tuple[Float[Array, " N"], Float[Array, "N m"]]:
        """``(V (N,), u* (N, m))``: the smaller branch and its input (reversed when it is ``W(S x)``)."""
        V, u, _, _ = self.branches(x)
        return V, u

    def value(self, x: Float[Array, "N n"]) -> Float[Array, " N"]:
        return jnp.minimum(*self._at_both(self.forward.value, x))

    def policy(self, x: Float[Array, "N n"]) -> Float[Array, "N m"]:
        return self.value_policy(x)[1]

    def grad_value(self, x: Float[Array, "N n"]) -> Float[Array, "N n"]:
        """grad of the smaller branch (``S`` is a shift: its Jacobian is the identity); (N, n) -> (N, n)."""
        Vf, Vb = self._at_both(self.forward.value, x)
        gf, gb = self._at_both(self.forward.grad_value, x)
        return jnp.where((Vb < Vf)[:, None], gb, gf)

    def value1(self, x: Float[Array, " n"]) -> Float[Array, ""]:
        return self.value(x[None])[0]

    def policy1(self, x: Float[Array, " n"]) -> Float[Array, " m"]:
        return self.policy(x[None])[0]

    def prepared(self) -> ReversalModel:
        return ReversalModel(self.forward.prepared(), self.angle, self.speed)
