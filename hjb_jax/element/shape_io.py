"""The JSON form of a shape, saved beside primitives and checkpoints."""

from __future__ import annotations

import numpy as np

from hjb_jax.element.shape_make import make_shape
from hjb_jax.element.shapes import Circle, Polygon, Rectangle, Shape


def shape_to_dict(shape: Shape) -> dict:
    """JSON-serialisable description ``{"kind": ..., <fields>}`` of one shape
    (not a batch). Inverse of :func:`shape_from_dict`."""
    if isinstance(shape, Circle):
        return {"kind": "circle", "radius": float(shape.radius)}
    if isinstance(shape, Rectangle):
        return {"kind": "rectangle", "width": float(shape.width), "height": float(shape.height)}
    if isinstance(shape, Polygon):
        v = np.asarray(shape.vertices, dtype=float)
        return {"kind": "polygon", "vertices": [[float(a), float(b)] for a, b in v]}
    raise TypeError(f"not a shape: {type(shape).__name__}")


def shape_from_dict(d: dict, prefix: str = "") -> Shape:
    """Validated shape from :func:`shape_to_dict`'s output (or a config dict); errors name
    ``prefix + field``."""
    d = dict(d)
    if "kind" not in d:
        raise ValueError(f"{prefix}kind is required")
    kind = d.pop("kind")
    unknown = set(d) - {"width", "height", "radius", "vertices"}
    if unknown:
        raise ValueError(f"{prefix or 'shape '}has unknown field(s) {sorted(unknown)}")
    return make_shape(kind, prefix=prefix, **d)
