"""Hydra command-line entry points (the only place Hydra is imported)."""

from __future__ import annotations

import sys
from pathlib import Path

CONF_DIR = str(Path(__file__).resolve().parents[2] / "conf")


def run_cli(fn):
    """Run ``fn()``; turn config and input errors into one line on stderr and exit code 2."""
    from omegaconf.errors import OmegaConfBaseException

    from hjb_jax.config import ConfigError
    from hjb_jax.primitive import PrimitiveLoadError

    try:
        return fn()
    except (ConfigError, PrimitiveLoadError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except OmegaConfBaseException as e:
        msg = str(e).strip().splitlines()[0]
        print(f"error: {msg}", file=sys.stderr)
        sys.exit(2)
