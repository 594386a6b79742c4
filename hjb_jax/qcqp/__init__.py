"""The composer's QCQP, Eq. (12) of MATH.md, solved exactly for m = 2 (``hjb_jax.qcqp.exact``).

Layer 1: imports nothing of hjb_jax.
"""

from hjb_jax.qcqp.exact import QPSolution, solve

__all__ = ["QPSolution", "solve"]
