"""hjb_jax: composable model-free navigation with input-affine systems (arXiv 2602.12492).

Nothing is written on import, and Hydra is imported only by ``hjb_jax.cli``.
"""

import os as _os

from hjb_jax import _cache

# With the opt-in compilation cache (HJB_JAX_CACHE, hjb_jax.cli.compile_cache), XLA logs a line
# about CPU tuning flags for every program it loads; its C++ log level is read when jaxlib loads,
# i.e. here, before the first jax import.
if _cache.requested():
    _os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

from hjb_jax.primitive.core import Primitive, load_primitive, save_primitive  # noqa: E402

__all__ = ["Primitive", "load_primitive", "save_primitive"]
__version__ = "0.1.0"


def _register_gym() -> None:
    """``gymnasium.make("hjb_jax/Element-v0")`` (``hjb_jax.baselines.gym_env``); the module loads on first make."""
    import gymnasium

    if "hjb_jax/Element-v0" not in gymnasium.registry:
        gymnasium.register(id="hjb_jax/Element-v0", entry_point="hjb_jax.baselines.gym_env:ElementGymEnv")


_register_gym()
