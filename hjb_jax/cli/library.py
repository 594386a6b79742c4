"""``hjb-library``: list and index a directory of primitives.

    hjb-library list DIR [--json]     print the primitives under DIR (and write DIR/index.json)
    hjb-library path DIR NAME         print the directory of primitive NAME

Names are paths relative to DIR (a ``hjb-train --multirun`` sweep directory is a
library: ``0-rectangle-gp``, ``1-rectangle-mlp``, ...). ``hjb-compose library=DIR
goal=NAME obstacle=NAME`` takes primitives from it by name.
"""

from __future__ import annotations

import argparse
import json
import sys


def main(argv=None) -> int:
    from hjb_jax.primitive import library as L

    ap = argparse.ArgumentParser(prog="hjb-library", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p_list = sub.add_parser("list", help="list the primitives under DIR and write DIR/index.json")
    p_list.add_argument("dir")
    p_list.add_argument("--json", action="store_true", help="print the index as JSON")
    p_path = sub.add_parser("path", help="print the directory of primitive NAME")
    p_path.add_argument("dir")
    p_path.add_argument("name")
    a = ap.parse_args(argv)
    try:
        if a.cmd == "path":
            print(L.resolve(a.dir, a.name))
            return 0
        entries = L.index(a.dir)
        _, problems = L.scan(a.dir)
    except (L.LibraryError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if a.json:
        print(json.dumps({"primitives": entries, "problems": problems}, indent=2))
    else:
        print(L.format_table(entries))
        print(f"{len(entries)} primitive(s) in {a.dir} (index: {a.dir.rstrip('/')}/{L.INDEX})")
    for p in problems:
        print(f"warning: {p}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
