"""A trained element primitive (``core``), its files, folders of them (``library``), and the
primitive of an exact reference solution (``exact``).

Layer 4: imports ``element``, ``models`` and ``reference``.
"""

from hjb_jax.primitive.core import Primitive, PrimitiveLoadError, load_primitive, save_primitive
from hjb_jax.primitive.exact import exact_primitive

__all__ = ["Primitive", "PrimitiveLoadError", "exact_primitive", "load_primitive", "save_primitive"]
