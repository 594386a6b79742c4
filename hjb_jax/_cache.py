"""What ``HJB_JAX_CACHE`` asks for (``hjb_jax.cli.compile_cache``). Imports neither jax nor Hydra,
so that ``hjb_jax/__init__`` can read it before jaxlib loads."""

from __future__ import annotations

import os

ENV = "HJB_JAX_CACHE"
_OFF = ("", "0", "off", "none", "false")


def requested() -> str | None:
    """The cache directory that ``$HJB_JAX_CACHE`` names, or None when it is unset, empty or off."""
    d = os.environ.get(ENV, "")
    return None if d.strip().lower() in _OFF else os.path.expanduser(d)
