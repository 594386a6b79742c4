"""GP posterior-mean model of Eq. (7) of MATH.md.

    J(x) = K(x, X#) (K(X#, X#) + s2 I)^{-1},   V(x) = J(x) mu_V,   u*(x) = J(x) mu_u,

with an RBF kernel ``k(a, b) = exp(-|a - b|^2 / (2 l^2))``. ``mu_V`` (n,) and
``mu_u`` (n, 2) are the posterior means at the base points ``X#`` (n, 2); the model
is linear in them, which is what the second-order and constrained trainers use.
``s2`` is a jitter (default 1e-2) that keeps ``(K + s2 I)^{-1}`` small: with
1e-4 its entries reach ~2e3 and float32 evaluation of ``V`` cancels
catastrophically (measured: jitted and eager V differed by 0.02).
Outside the base points' support the mean decays to the prior 0, so a GP
primitive is trusted only inside its training domain (MATH.md section 6).
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from hjb_jax.models.base import LinearHeads, ValueModel


def disc_base_points(radius: float, spacing: float) -> np.ndarray:
    """A square grid of spacing ``spacing`` clipped to the disc ``|x| <= radius``: (n, 2)."""
    if not (spacing > 0 and radius > 0):
        raise ValueError(f"model.spacing and domain radius must be > 0 (got {spacing}, {radius})")
    k = int(np.floor(radius / spacing))
    g = np.arange(-k, k + 1) * spacing
    xx, yy = np.meshgrid(g, g, indexing="ij")
    pts = np.stack([xx.ravel(), yy.ravel()], -1)
    return pts[np.linalg.norm(pts, axis=1) <= radius + 1e-9].astype(np.float32)


def rbf(a: Float[Array, "N 2"], b: Float[Array, "n 2"], lengthscale) -> Float[Array, "N n"]:
    """The RBF kernel matrix ``k(a_i, b_j)``: the one kernel evaluation of every GP here.

    Squared distances are formed as differences (not ``|a|^2 + |b|^2 - 2 a.b``,
    which cancels in float32 near the base points: up to 3e-3 in V, measured).
    """
    d2 = jnp.sum((a[:, None, :] - b[None, :, :]) ** 2, -1)
    return jnp.exp(-0.5 * d2 / lengthscale**2)


class GPModel(LinearHeads):
    """Eq. (7) over fixed base points.

    Attributes:
        base: (n, 2) base points ``X#``.
        lengthscale: RBF lengthscale.
        kinv: (n, n) cached ``(K + s2 I)^{-1}`` (derived from ``base``; kept to
            avoid a solve per call).
        mu_v: (n,) value means at the base points.
        mu_u: (n, 2) policy means at the base points.
    """

    base: Float[Array, "n 2"]
    lengthscale: Float[Array, ""]
    kinv: Float[Array, "n n"]
    mu_v: Float[Array, " n"]
    mu_u: Float[Array, "n 2"]
    critic_field: ClassVar[str] = "mu_v"
    actor_field: ClassVar[str] = "mu_u"

    def __init__(self, base, lengthscale=0.75, jitter=1e-2, mu_v=None, mu_u=None, kinv=None):
        base = jnp.asarray(base, jnp.float32)
        n = base.shape[0]
        self.base = base
        self.lengthscale = jnp.asarray(lengthscale, jnp.float32)
        if kinv is None:
            K = rbf(base, base, self.lengthscale) + jitter * jnp.eye(n)
            kinv = jnp.linalg.inv(K.astype(jnp.float32) if jax.config.jax_enable_x64 else K)
            kinv = 0.5 * (kinv + kinv.T)
        self.kinv = jnp.asarray(kinv, jnp.float32)
        self.mu_v = jnp.zeros(n, jnp.float32) if mu_v is None else jnp.asarray(mu_v, jnp.float32)
        self.mu_u = jnp.zeros((n, 2), jnp.float32) if mu_u is None else jnp.asarray(mu_u, jnp.float32)

    @property
    def n_base(self) -> int:
        return self.base.shape[0]

    def features(self, x: Float[Array, "N 2"]) -> Float[Array, "N n"]:
        """J(x) of Eq. (7): (N, 2) -> (N, n)."""
        return rbf(x, self.base, self.lengthscale) @ self.kinv

    def value1(self, x):
        return self.value(x[None])[0]

    def policy1(self, x):
        return self.policy(x[None])[0]

    def value(self, x):
        return self.prepared().value_policy(x)[0]

    def policy(self, x):
        return self.prepared().value_policy(x)[1]

    def value_policy(self, x):
        return self.prepared().value_policy(x)

    def prepared(self) -> GPWeights:
        """The same posterior mean with ``K^{-1} [mu_V, mu_u]`` formed once (the composer's form)."""
        return GPWeights(self.base, self.lengthscale, self.kinv @ jnp.concatenate([self.mu_v[:, None], self.mu_u], 1))

    def trainable(self):
        spec = jax.tree.map(lambda _: False, self)
        return eqx.tree_at(lambda m: (m.mu_v, m.mu_u), spec, (True, True))

    # --- the LinearHeads view (hjb_jax.learn.rules)
    def critic_features(self, x):
        return self.features(x)

    def actor_features(self, x):
        return self.features(x)


class GPWeights(ValueModel):
    """A GP posterior mean as kernel weights: ``[V, u*](x) = k(x, X#) @ alpha``.

    ``GPModel.prepared()`` gives it, with ``alpha = K^{-1} [mu_V, mu_u]``; it
    evaluates through the same :func:`rbf` as ``GPModel`` (one kernel evaluation
    for V and u*), so the two agree to float rounding of the product order.

    Attributes:
        base: (n, 2) base points. lengthscale: (). alpha: (n, 3) columns ``K^{-1} mu_V``, ``K^{-1} mu_u``.
    """

    base: Float[Array, "n 2"]
    lengthscale: Float[Array, ""]
    alpha: Float[Array, "n 3"]

    def value1(self, x):
        return self.value_policy(x[None])[0][0]

    def policy1(self, x):
        return self.value_policy(x[None])[1][0]

    def value(self, x):
        return self.value_policy(x)[0]

    def policy(self, x):
        return self.value_policy(x)[1]

    def value_policy(self, x: Float[Array, "N 2"]) -> tuple[Float[Array, " N"], Float[Array, "N 2"]]:
        out = rbf(x, self.base, self.lengthscale) @ self.alpha
        return out[:, 0], out[:, 1:]
