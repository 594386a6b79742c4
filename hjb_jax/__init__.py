"""hjb_jax: composable model-free navigation with input-affine systems (arXiv 2602.12492).

Nothing is written on import, and Hydra is imported only by ``hjb_jax.cli``.
"""

from hjb_jax.primitive import Primitive, load_primitive, save_primitive

__all__ = ["Primitive", "load_primitive", "save_primitive"]
__version__ = "0.1.0"
