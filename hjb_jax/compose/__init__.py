"""Online composition of primitives (MATH.md section 5): frames, scene spec, composer, oracle.

Layer 5: imports ``element``, ``models``, ``qcqp`` and ``primitive``.
"""

from hjb_jax.compose.composer import ComposeInfo, Composer, compose_step, make_composer
from hjb_jax.compose.spec import ElementSpec

__all__ = ["ComposeInfo", "Composer", "ElementSpec", "compose_step", "make_composer"]
