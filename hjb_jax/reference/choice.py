"""Which reference a trained primitive is measured against: one rule for every learner."""

from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np
from jaxtyping import Array

from hjb_jax.element.cost import Cost
from hjb_jax.element.geometry import Shape
from hjb_jax.reference.exact import evaluation_grid, reference


class Reference(NamedTuple):
    """A reference solution ``fn: x (N, 2) -> (V (N,), u (N, 2))`` and its method's name."""

    name: str
    fn: Callable[[Array], tuple[Array, Array]]

    def on_grid(self, shape: Shape, radius: float, spacing: float = 0.1):
        """``(grid (N, 2), V_ref (N,), u_ref (N, 2))`` on the evaluation disc outside the element."""
        grid = evaluation_grid(shape, radius, spacing=spacing)
        V, u = self.fn(grid)
        return grid, V, u


def choose_reference(shape: Shape, velocity, cost: Cost, discount, method: str = "auto") -> Reference | None:
    """The reference for an element task, or ``None`` where none applies.

    The exact and grid references of MATH.md section 4 solve the standard cost
    (``R = I``, ``u_c = 0``) with ``q > 0``; any other cost, or ``method="none"``,
    has none. ``method`` is ``auto`` (the exact closed form where one exists) or
    any method of :func:`hjb_jax.reference.exact.reference`.
    """
    if method == "none" or not cost.is_standard or float(cost.q) <= 0:
        return None
    fn, name = reference(shape, np.asarray(velocity, float), float(cost.q), float(discount), method=method)
    return Reference(name, fn)
