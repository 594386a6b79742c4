"""A primitive library: a directory of trained primitives with an index.

Any directory tree of primitive directories (each holding ``primitive.json``,
as written by ``hjb-train`` or a ``--multirun`` sweep) is a library. Its
*names* are the primitives' paths relative to the library root (``car-gp``,
``3-rectangle-mlp``, ``sweeps/goal``). :func:`index` scans the tree and
writes ``index.json`` (name, shape, motion, model, cost, discount and the
run's metrics) atomically; :func:`resolve` maps a name to its directory, so
``hjb-compose library=DIR goal=NAME obstacle=NAME`` picks primitives by name.
Reading a library reads JSON only; a malformed entry is reported by name and
skipped by the listing, never silently used.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

INDEX = "index.json"
_MAX_DEPTH = 4


class LibraryError(ValueError):
    """A library directory or a primitive name is not usable; the message says why."""


def _model_summary(spec: dict) -> str:
    """The model's type, with the forward branch's for a reversal model (``bspline+reversal``)."""
    if spec.get("type") == "reversal" and isinstance(spec.get("forward"), dict):
        return f"{spec['forward'].get('type')}+reversal"
    return spec["type"]


def _shape_summary(s: dict) -> str:
    kind = s.get("kind", "?")
    if kind == "rectangle":
        return f"rectangle {s['width']:g}x{s['height']:g}"
    if kind == "circle":
        return f"circle r={s['radius']:g}"
    if kind == "polygon":
        return f"polygon {len(s['vertices'])} vertices"
    return kind


def _entry(root: Path, meta_path: Path) -> dict[str, Any]:
    meta = json.loads(meta_path.read_text())
    d = meta_path.parent
    m = meta.get("metrics", {})
    return {
        "name": d.relative_to(root).as_posix() if d != root else ".",
        "path": str(d),
        "kind": meta.get("kind", "element"),
        "shape": _shape_summary(meta["shape"]),
        "velocity": meta["velocity"],
        "model": _model_summary(meta["model"]),
        "q": meta["cost"]["q"],
        "discount": meta["discount"],
        "domain_radius": meta["domain_radius"],
        "u_max": meta["u_max"],
        "metrics": {k: m[k] for k in ("value_rel_rmse", "policy_cosine", "hjb_residual", "train_seconds",
                                      "env_steps", "reference") if k in m},
    }


def _walk(root: Path, depth: int = 0):
    if (root / "primitive.json").is_file():
        yield root / "primitive.json"
        return
    if depth >= _MAX_DEPTH:
        return
    for p in sorted(root.iterdir()):
        if p.is_dir() and not p.name.startswith("."):
            yield from _walk(p, depth + 1)


def scan(root) -> tuple[list[dict[str, Any]], list[str]]:
    """``(entries, problems)``: the primitives under ``root`` and the unreadable ones (with why)."""
    root = Path(root)
    if not root.is_dir():
        raise LibraryError(f"library {root}: not a directory")
    entries, problems = [], []
    for meta_path in _walk(root):
        try:
            entries.append(_entry(root, meta_path))
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as e:
            problems.append(f"{meta_path.parent.relative_to(root).as_posix()}: unreadable primitive.json "
                            f"({type(e).__name__}: {e})")
    return entries, problems


def index(root) -> list[dict[str, Any]]:
    """Scan ``root``, write ``root/index.json`` atomically and return its entries."""
    root = Path(root)
    entries, problems = scan(root)
    fd, tmp = tempfile.mkstemp(prefix=".index-", dir=root)
    with os.fdopen(fd, "w") as f:
        json.dump({"primitives": entries, "problems": problems}, f, indent=2)
    os.replace(tmp, root / INDEX)
    return entries


def resolve(root, name: str) -> Path:
    """The directory of primitive ``name`` in library ``root`` (its path relative to the root)."""
    root = Path(root)
    if not root.is_dir():
        raise LibraryError(f"library {root}: not a directory")
    d = (root / name).resolve()
    if root.resolve() not in (d, *d.parents):
        raise LibraryError(f"library {root}: name {name!r} points outside the library")
    if not (d / "primitive.json").is_file():
        names = [e["name"] for e in scan(root)[0]]
        raise LibraryError(f"library {root}: no primitive named {name!r} (available: "
                           f"{', '.join(names) if names else 'none'})")
    return d


def format_table(entries: list[dict[str, Any]]) -> str:
    """A fixed-width table of the entries (what ``hjb-library list`` prints)."""
    cols = ["name", "kind", "shape", "velocity", "model", "q", "discount", "V rel.RMSE", "cosine", "train s"]
    rows = []
    for e in entries:
        m = e["metrics"]

        def f(k, fmt):
            return format(m[k], fmt) if isinstance(m.get(k), (int, float)) else "-"

        rows.append([e["name"], e["kind"], e["shape"], "[" + ", ".join(f"{v:g}" for v in e["velocity"]) + "]",
                     e["model"], f"{e['q']:g}", f"{e['discount']:g}", f("value_rel_rmse", ".3f"),
                     f("policy_cosine", ".3f"), f("train_seconds", ".0f")])
    widths = [max(len(c), *(len(r[i]) for r in rows)) if rows else len(c) for i, c in enumerate(cols)]
    line = lambda r: "  ".join(v.ljust(w) for v, w in zip(r, widths)).rstrip()  # noqa: E731
    return "\n".join([line(cols), line(["-" * w for w in widths]), *(line(r) for r in rows)])
