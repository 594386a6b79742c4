"""Hydra command-line entry points (the only place Hydra is imported)."""

from __future__ import annotations

import sys
from pathlib import Path

# Hydra configs ship inside the package, one folder per CLI, so that each --help lists only
# its own groups: conf/train (config.yaml: element, model, trainer, cost) for hjb-train and
# conf/compose (compose.yaml: scenario) for hjb-compose.
CONF_ROOT = Path(__file__).resolve().parents[1] / "conf"
TRAIN_CONF_DIR = str(CONF_ROOT / "train")
COMPOSE_CONF_DIR = str(CONF_ROOT / "compose")
CONF_DIR = TRAIN_CONF_DIR  # the old name, hjb-train's folder (compose("config") with initialize_config_dir)


def quiet_logs() -> None:
    """Hydra logs at INFO; keep jax's backend probing and orbax's chatter out of it."""
    import logging

    for name in ("absl", "jax._src.xla_bridge", "jax"):
        logging.getLogger(name).setLevel(logging.WARNING)


def _host_key() -> str:
    """A short tag of this host's CPU (architecture and feature flags): cache entries compiled
    for one CPU are never loaded on another (XLA warns that a mismatch can raise SIGILL)."""
    import hashlib
    import platform

    flags = ""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((ln for ln in f if ln.startswith(("flags", "Features"))), "")
    except OSError:
        flags = platform.processor()
    return f"{platform.machine()}-{hashlib.sha1(flags.encode()).hexdigest()[:12]}"


def compile_cache() -> str | None:
    """Opt-in: keep compiled XLA programs on disk, so that repeated runs skip recompiling.

    ``HJB_JAX_CACHE=DIR`` turns it on (unset, empty or ``off``: off). Entries go to
    ``DIR/<machine>-<CPU flags hash>``, capped at 2 GiB (least recently used first). With it
    on, ``import hjb_jax`` sets ``TF_CPP_MIN_LOG_LEVEL=3`` unless set (XLA's C++ log then shows
    only fatal errors), because loading each cached program logs a line about CPU tuning flags.
    A ``JAX_COMPILATION_CACHE_DIR`` that the user set wins. JAX keys each entry by the
    program, the compiler flags, the device and the jax version. Returns the directory in
    use (None when off, or when the ``filelock`` package that the size cap needs is missing).
    """
    import os

    from hjb_jax import _cache

    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return os.environ["JAX_COMPILATION_CACHE_DIR"]
    d = _cache.requested()
    if d is None:
        return None
    try:  # jax enforces the size cap under a file lock; without the package, no cache
        import filelock  # noqa: F401
    except ImportError:
        return None
    import jax

    d = os.path.join(d, _host_key())
    jax.config.update("jax_compilation_cache_dir", d)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_compilation_cache_max_size", 2 << 30)
    return d


def run_cli(fn):
    """Run ``fn()``; turn config and input errors into one line on stderr and exit code 2.

    A diverged training run (NaN or inf) exits with code 3, naming the epoch, the
    term and the last good checkpoint."""
    from omegaconf.errors import OmegaConfBaseException

    from hjb_jax.checks import ConfigError
    from hjb_jax.primitive.core import PrimitiveLoadError
    from hjb_jax.runs.checkpoint import CheckpointError

    quiet_logs()
    compile_cache()
    # Warnings (odd but legal input, e.g. element speed >= u_max) as one line each,
    # "warning: ...", like the error lines, instead of Python's file:line + source pair.
    import warnings

    warnings.formatwarning = lambda message, category, *args, **kwargs: f"warning: {message}\n"
    try:
        return fn()
    except (ConfigError, PrimitiveLoadError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except FloatingPointError as e:  # training diverged: the message names the epoch and the term
        print(f"error: {e}", file=sys.stderr)
        sys.exit(3)
    except OmegaConfBaseException as e:
        msg = str(e).strip().splitlines()[0]
        print(f"error: {msg}", file=sys.stderr)
        sys.exit(2)


def run_hydra(hydra_main) -> None:
    """Call a ``@hydra.main`` function; composition errors become one ``error:`` line, exit 2.

    With ``HYDRA_FULL_ERROR=1`` Hydra re-raises composition errors (unknown key,
    wrong type) instead of printing several lines and exiting 1; they are caught
    here and printed as one line. A user who set it to 1 gets the full traceback.
    """
    import os

    user_full = os.environ.get("HYDRA_FULL_ERROR") == "1"
    os.environ["HYDRA_FULL_ERROR"] = "1"
    try:
        hydra_main()
    except SystemExit:
        raise
    except Exception as e:
        if user_full:
            raise
        print(f"error: {one_line(e)}", file=sys.stderr)
        sys.exit(2)


def one_line(e: BaseException) -> str:
    first = (str(e).strip().splitlines() or [type(e).__name__])[0]
    cause = e.__cause__
    if cause is not None and str(cause).strip():
        first += " " + str(cause).strip().splitlines()[0]
    return first
