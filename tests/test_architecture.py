"""The architecture as checks that can fail: layering, a light import, no recompiles."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

PKG = Path(__file__).resolve().parents[1] / "hjb_jax"

# Lower layers never import higher ones; subpackages of the same rank never import each other.
LAYERS = {
    "_cache": 0, "checks": 0, "storage": 0,
    "element": 1, "qcqp": 1,
    "models": 2, "reference": 2,
    "learn": 3,
    "primitive": 4,
    "compose": 5,
    "scenarios": 6,
    "plotting": 7,
    "config": 8,
    "baselines": 9,
    "runs": 10,
    "cli": 11,
}


def _imports(path: Path) -> set[str]:
    """Every hjb_jax module a file imports, at the top or inside a function."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("hjb_jax"):
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("hjb_jax"))
    return out


def _unit(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in LAYERS else None


def test_every_subpackage_has_a_layer():
    found = {p.stem if p.is_file() else p.name for p in PKG.iterdir()
             if (p.suffix == ".py" and p.stem != "__init__") or (p.is_dir() and (p / "__init__.py").exists())}
    assert found - {"conf"} == set(LAYERS), found ^ set(LAYERS)


def test_no_module_imports_a_higher_layer():
    bad = []
    for f in sorted(PKG.rglob("*.py")):
        rel = f.relative_to(PKG.parent).with_suffix("")
        mod = ".".join(rel.parts)
        own = _unit(mod)
        if own is None:  # hjb_jax/__init__.py: the public re-exports
            continue
        for imp in _imports(f):
            other = _unit(imp)
            if other is None or other == own:
                continue
            if LAYERS[other] >= LAYERS[own]:
                bad.append(f"{mod} (layer {LAYERS[own]}) imports {imp} (layer {LAYERS[other]})")
    assert not bad, "\n".join(bad)


def test_import_hjb_jax_loads_no_cli_or_hydra():
    code = ("import sys, hjb_jax; bad = sorted(m for m in sys.modules if m.split('.')[0] in ('hydra', 'omegaconf') "
            "or m.startswith('hjb_jax.cli')); print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


def test_public_names_are_reexported():
    import hjb_jax

    for name in ("Primitive", "load_primitive", "save_primitive", "TrainConfig", "run", "run_batch",
                 "make_composer", "ElementSpec", "compose_step", "make_train", "train"):
        assert callable(getattr(hjb_jax, name)), name


def test_a_second_element_of_the_same_shapes_does_not_recompile():
    """The training program takes the element as an argument (make_train): training a second,
    different rectangle with the same budget compiles nothing, and the two results differ."""
    from hjb_jax import config as C
    from hjb_jax.learn.train import train

    cfg = C.TrainConfig()
    cfg.model.spacing, cfg.trainer.n_envs, cfg.trainer.n_steps = 1.5, 16, 10
    cfg.trainer.subsolution.n_positivity, cfg.trainer.subsolution.max_contacts = 50, 50
    compiles: list[str] = []

    def listener(event, duration, **kw):
        if event.endswith("backend_compile_duration"):
            compiles.append(event)

    results = []
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        for width in (4.0, 3.0):
            cfg.element.width = width
            b = C.build(C.validate(cfg))
            compiles.clear()
            model, hist = train(b.env, b.model, b.rule, b.task, epochs=1, n_envs=16, n_steps=10, progress=False)
            results.append((len(compiles), hist["compile_seconds"], np.asarray(model.mu_v)))
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    (n1, c1, v1), (n2, c2, v2) = results
    assert n1 >= 1, "the first element must compile the program (the listener saw nothing)"
    assert n2 == 0, f"the second element compiled {n2} programs"
    assert not np.allclose(v1, v2), "the two elements gave the same critic: the element was not an argument"
    assert jnp.isfinite(c2)
