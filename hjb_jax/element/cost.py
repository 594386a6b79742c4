"""Running cost of Eq. (2) of MATH.md and its discount.

    C(x, u) = 1/2 (u - u_c)^T R (u - u_c) + q_c,        R > 0.

``q_c = q > 0`` by default: the published choice ``q_c = 0`` makes ``u = 0`` free
and ``V = 0`` optimal (MATH.md section 1), so ``q = 0`` is accepted only as a
documented, degenerate configuration.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float


class Cost(eqx.Module):
    """Quadratic-in-``u`` running cost with constant ``R``, ``u_c`` and ``q_c``.

    Attributes:
        q: scalar running cost ``q_c`` (a time penalty).
        R: (m, m) symmetric positive-definite input weight.
        u_c: (m,) input offset.
    """

    q: Float[Array, ""]
    R: Float[Array, "m m"]
    u_c: Float[Array, " m"]

    def __init__(self, q=0.5, R=None, u_c=None, m: int = 2):
        self.q = jnp.asarray(q, jnp.float32)
        self.R = jnp.eye(m, dtype=jnp.float32) if R is None else jnp.asarray(R, jnp.float32)
        self.u_c = jnp.zeros(m, jnp.float32) if u_c is None else jnp.asarray(u_c, jnp.float32)

    def __call__(self, x: Float[Array, "... n"], u: Float[Array, "... m"]) -> Float[Array, "..."]:
        """C(x, u) of Eq. (2); broadcasts over leading dimensions."""
        du = u - self.u_c
        return 0.5 * jnp.einsum("...i,ij,...j->...", du, self.R, du) + self.q

    def quad(self, a: Float[Array, "... m"], b: Float[Array, "... m"]) -> Float[Array, "..."]:
        """1/2 (a - b)^T R (a - b): the actor advantage of Eq. (6)."""
        d = a - b
        return 0.5 * jnp.einsum("...i,ij,...j->...", d, self.R, d)

    @property
    def is_standard(self) -> bool:
        """True when ``R = I`` and ``u_c = 0`` (the setting of the exact references)."""
        return bool(jnp.allclose(self.R, jnp.eye(self.R.shape[0])) and jnp.allclose(self.u_c, 0.0))
