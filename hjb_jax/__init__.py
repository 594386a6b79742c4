"""hjb_jax: composable model-free navigation with input-affine systems (arXiv 2602.12492).

Nothing is written on import, and Hydra is imported only by ``hjb_jax.cli``. The public
names below are re-exported from their subpackages (README, "Architecture"); all but the
primitive's load on first use, so ``import hjb_jax`` stays light.
"""

import os as _os

from hjb_jax import _cache

# With the opt-in compilation cache (HJB_JAX_CACHE, hjb_jax.cli.compile_cache), XLA logs a line
# about CPU tuning flags for every program it loads; its C++ log level is read when jaxlib loads,
# i.e. here, before the first jax import.
if _cache.requested():
    _os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

from hjb_jax.primitive.core import Primitive, load_primitive, save_primitive  # noqa: E402

# name -> module that defines it (loaded on first attribute access, PEP 562)
_LAZY = {
    "TrainConfig": "hjb_jax.config", "ConfigError": "hjb_jax.checks", "build": "hjb_jax.config",
    "validate": "hjb_jax.config",
    "run": "hjb_jax.runs.pipeline", "run_batch": "hjb_jax.runs.pipeline",
    "evaluate_primitive": "hjb_jax.runs.pipeline",
    "make_train": "hjb_jax.learn.train", "train": "hjb_jax.learn.train",
    "make_composer": "hjb_jax.compose", "compose_step": "hjb_jax.compose", "ElementSpec": "hjb_jax.compose",
    "solve_qcqp": ("hjb_jax.qcqp", "solve"),
    "GPModel": "hjb_jax.models", "MLPModel": "hjb_jax.models",
}

__all__ = ["Primitive", "load_primitive", "save_primitive", *_LAZY]
__version__ = "0.1.0"


def __getattr__(name: str):
    if name not in _LAZY:
        raise AttributeError(f"module 'hjb_jax' has no attribute {name!r}")
    import importlib

    mod, attr = _LAZY[name] if isinstance(_LAZY[name], tuple) else (_LAZY[name], name)
    return getattr(importlib.import_module(mod), attr)


def _register_gym() -> None:
    """``gymnasium.make("hjb_jax/Element-v0")`` (``hjb_jax.baselines.gym_env``); the module loads on first make."""
    import gymnasium

    if "hjb_jax/Element-v0" not in gymnasium.registry:
        gymnasium.register(id="hjb_jax/Element-v0", entry_point="hjb_jax.baselines.gym_env:ElementGymEnv")


_register_gym()
