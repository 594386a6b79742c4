"""``make bench``: run the benchmark scripts in one invocation and print their tables.

Each script measures its candidate against its baseline in the same process
(ratios, not absolute timings, are the comparable figures on a shared machine).
So far: the QCQP solver against piqp, and the composer step latency.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def machine() -> str:
    sys.path.insert(0, str(HERE))
    from bench_qcqp import machine as info

    m = info()
    return ", ".join(f"{k} {v}" for k, v in m.items())


def main() -> int:
    print(f"machine: {machine()}", flush=True)
    rc = 0
    for script in ("bench_qcqp.py", "bench_compose.py"):
        print(f"\n## {script}", flush=True)
        rc |= subprocess.call([sys.executable, str(HERE / script)])
    return rc


if __name__ == "__main__":
    sys.exit(main())
