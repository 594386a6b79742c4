"""A trained element primitive (``core``), its files (``io``) and folders of them (``library``).

Layer 4: imports ``element`` and ``models``.
"""

from hjb_jax.primitive.core import Primitive, PrimitiveLoadError, load_primitive, save_primitive

__all__ = ["Primitive", "PrimitiveLoadError", "load_primitive", "save_primitive"]
