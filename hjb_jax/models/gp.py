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

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from hjb_jax.models.base import ValueModel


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
    d2 = jnp.sum((a[:, None, :] - b[None, :, :]) ** 2, -1)
    return jnp.exp(-0.5 * d2 / lengthscale**2)


class GPModel(ValueModel):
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
        return rbf(x[None], self.base, self.lengthscale)[0] @ (self.kinv @ self.mu_v)

    def policy1(self, x):
        return rbf(x[None], self.base, self.lengthscale)[0] @ (self.kinv @ self.mu_u)

    def value(self, x):
        return rbf(x, self.base, self.lengthscale) @ (self.kinv @ self.mu_v)

    def policy(self, x):
        return rbf(x, self.base, self.lengthscale) @ (self.kinv @ self.mu_u)

    # --- linear-in-the-head view shared with the MLP (used by hjb_jax.learn.rules)
    @property
    def critic_head(self):
        return self.mu_v

    @property
    def actor_head(self):
        return self.mu_u

    def critic_features(self, x):
        return self.features(x)

    def actor_features(self, x):
        return self.features(x)

    def critic_directional(self, x, d):
        return self.directional_features(x, d)


    def directional_features(self, x: Float[Array, "N 2"], d: Float[Array, "N 2"]) -> Float[Array, "N n"]:
        """Rows ``dJ(x_i)/dx . d_i`` so that ``grad V(x_i) . d_i = rows @ mu_v`` (by ``jax.jvp``)."""
        f1 = lambda xi: self.features(xi[None])[0]  # noqa: E731
        return jax.vmap(lambda xi, di: jax.jvp(f1, (xi,), (di,))[1])(x, d)
