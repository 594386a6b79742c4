"""A trained element primitive: V, u*, frame, motion, domain; save and load.

A primitive works in its element's frame (MATH.md section 6). It carries the
cost, discount, motion and training domain it was trained with, so that the
composer can refuse a mismatched use. On disk a primitive directory holds

    primitive.json   format version, resolved config (shape, motion, cost,
                     discount, domain, model spec) and metrics; plain JSON
    model/           an orbax checkpoint of the model's arrays (no pickle)

and is written atomically (to a temporary sibling, then renamed).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from hjb_jax.element import geometry
from hjb_jax.element.cost import Cost
from hjb_jax.element.robots import Robot, SingleIntegrator, robot_from_dict, robot_to_dict
from hjb_jax.learn.posterior import CellCovariance, Posterior
from hjb_jax.models.banded import BlockTridiag
from hjb_jax.models.bspline import BSplineModel, Warp
from hjb_jax.models.gp import GPModel
from hjb_jax.models.mlp import MLPModel
from hjb_jax.models.ppo import PPOModel
from hjb_jax.models.reversal import ReversalModel
from hjb_jax.storage import array_leaves, fill_leaves, read_arrays, write_arrays, write_json

FORMAT_VERSION = 1


class Primitive(eqx.Module):
    """A learned element: ``value``/``policy`` in element coordinates, jittable.

    Attributes:
        model: the critic/actor (``GPModel`` or ``MLPModel``).
        shape: element set ``S`` (for drawing and for checks; never read by the model).
        velocity: (2,) element velocity the primitive was trained with (its frame).
        cost: running cost it was trained with.
        discount: lambda.
        domain_radius: radius of the training disc: trusted only inside it.
        u_max: deployment input bound.
        kind: ``"goal"`` or ``"obstacle"`` or ``"element"`` (static metadata).
        robot: the robot it was trained for (``hjb_jax.element.robots``; the single integrator
            by default): the state ``x`` is that robot's relative state, (N, robot.state_dim).
        posterior: the error bars of ``hjb_jax.learn.posterior`` (``value_std``, ``policy_std``),
            or None (a model without linear heads, or a primitive trained without one).
        row_residual: the fitted negative part of the Eq. (11) row's residual
            (``hjb_jax.learn.row_residual``; ``row_correction``), or None (trained with
            ``trainer.row_residual.enabled=false`` or before the field existed).
    """

    model: eqx.Module
    shape: eqx.Module
    velocity: jax.Array
    cost: Cost
    discount: jax.Array
    domain_radius: jax.Array
    u_max: jax.Array
    kind: str = eqx.field(static=True, default="element")
    robot: Robot = eqx.field(default_factory=SingleIntegrator)
    posterior: Posterior | None = None
    row_residual: BSplineModel | None = None

    def value(self, x):
        """V: (N, n) -> (N,) (``n = robot.state_dim``)."""
        return self.model.value(x)

    def policy(self, x):
        """u*: (N, n) -> (N, m), in the element frame."""
        return self.model.policy(x)

    def grad_value(self, x):
        """grad V: (N, n) -> (N, n)."""
        return self.model.grad_value(x)

    def _posterior(self) -> Posterior:
        if self.posterior is None:
            raise ValueError("this primitive has no posterior (trained with trainer.posterior.enabled=false, "
                             "by a rule other than maximal_subsolution, or before posteriors existed): "
                             "retrain it to get value_std and policy_std")
        return self.posterior

    def value_std(self, x):
        """sigma_V: (N, n) -> (N,), > 0 and finite, wide outside the training disc."""
        return self._posterior().value_std(self.model, x)

    def policy_std(self, x):
        """Per-input std of u*: (N, n) -> (N, m), in the element frame."""
        return self._posterior().policy_std(self.model, x)

    def row_correction(self, x):
        """``min(r(x), 0)``: (N, n) -> (N,), <= 0; what ``hjb-compose row_residual=true`` adds to the
        offset ``b`` of this obstacle's Eq. (11) row (``hjb_jax.learn.row_residual``). 0 outside
        the training disc (no data there)."""
        if self.row_residual is None:
            raise ValueError("this primitive has no row residual (trained with trainer.row_residual.enabled=false, "
                             "or before the field existed): retrain it, or compose with row_residual=false")
        return jnp.where(self.in_domain(x), jnp.minimum(self.row_residual.value(x), 0.0), 0.0)

    def in_domain(self, x):
        """(N, n) -> (N,) bool: the relative position inside the training disc."""
        return jnp.linalg.norm(x[..., :2], axis=-1) <= self.domain_radius

    @property
    def motion(self) -> dict[str, Any]:
        return {"velocity": np.asarray(self.velocity).tolist()}


def model_spec(model) -> dict[str, Any]:
    """JSON description of a model sufficient to rebuild its skeleton."""
    if isinstance(model, GPModel):
        return {"type": "gp", "n_base": int(model.n_base), "lengthscale": float(model.lengthscale)}
    if isinstance(model, MLPModel):
        return {"type": "mlp", "width": int(model.width),
                "depth": int(model.depth), "input_scale": float(model.input_scale),
                "value_scale": float(model.value_scale)}
    if isinstance(model, BSplineModel):
        return {"type": "bspline", "lo": np.asarray(model.lo).tolist(), "spacing": np.asarray(model.spacing).tolist(),
                "shape": list(model.shape), "smoothness": float(model.smoothness), "m": int(model.w_u.shape[1]),
                "warp": None if model.warp is None else model.warp.to_dict(),
                "period": list(model.period), "tie": float(model.tie), "degree": int(model.degree)}
    if isinstance(model, ReversalModel):
        return {"type": "reversal", "forward": model_spec(model.forward), "angle": int(model.angle),
                "speed": int(model.speed)}
    if isinstance(model, PPOModel):
        return {"type": "ppo", "policy_sizes": model.policy_sizes, "value_sizes": model.value_sizes,
                "activation": model.activation, "squash": model.squash}
    raise TypeError(f"unknown model type {type(model).__name__}")


def _skeleton(spec: dict[str, Any]):
    if spec["type"] == "gp":
        n = spec["n_base"]
        return GPModel(np.zeros((n, 2), np.float32), spec["lengthscale"],
                       kinv=np.zeros((n, n), np.float32))
    if spec["type"] == "mlp":
        return MLPModel(jax.random.PRNGKey(0), spec["width"], spec["depth"], spec["input_scale"],
                        spec["value_scale"])
    if spec["type"] == "bspline":
        warp = spec.get("warp")  # absent in primitives written before the warp existed: the plain grid
        return BSplineModel(spec["lo"], spec["spacing"], spec["shape"], m=spec["m"], smoothness=spec["smoothness"],
                            warp=None if warp is None else Warp(**warp), period=spec.get("period"),
                            tie=spec.get("tie", 1e4), degree=spec.get("degree", 3))
    if spec["type"] == "reversal":
        return ReversalModel(_skeleton(spec["forward"]), int(spec["angle"]), int(spec["speed"]))
    if spec["type"] == "ppo":
        return PPOModel.skeleton(spec["policy_sizes"], spec["value_sizes"], spec["activation"], spec["squash"])
    raise ValueError(f"primitive.json: model.type must be 'gp', 'bspline', 'mlp', 'ppo' or 'reversal' "
                     f"(got {spec['type']!r})")


def save_primitive(directory, prim: Primitive, config: dict | None = None,
                   metrics: dict | None = None) -> Path:
    """Write ``prim`` into ``directory`` (created if needed); returns the path.

    The write is atomic per file: the model checkpoint goes to a temporary
    sibling that is renamed into place, and ``primitive.json`` (written last,
    through ``os.replace``) is the commit marker; a directory without it is not a
    primitive. Other files in ``directory`` are left alone.
    """
    directory = Path(directory).absolute()
    directory.mkdir(parents=True, exist_ok=True)
    arrays = array_leaves(prim.model)
    write_arrays(directory / "model", arrays, digits=3)
    if prim.posterior is not None:
        write_arrays(directory / "posterior", array_leaves(prim.posterior), digits=3)
    if prim.row_residual is not None:
        write_arrays(directory / "row_residual", array_leaves(prim.row_residual), digits=3)
    meta = {
        "format_version": FORMAT_VERSION,
        "kind": prim.kind,
        "shape": geometry.shape_to_dict(prim.shape),
        "velocity": np.asarray(prim.velocity).tolist(),
        "cost": {"q": float(prim.cost.q), "R": np.asarray(prim.cost.R).tolist(),
                 "u_c": np.asarray(prim.cost.u_c).tolist()},
        "discount": float(prim.discount),
        "domain_radius": float(prim.domain_radius),
        "u_max": float(prim.u_max),
        "model": model_spec(prim.model),
        "robot": robot_to_dict(prim.robot),
        "posterior": None if prim.posterior is None else posterior_spec(prim.posterior),
        "row_residual": None if prim.row_residual is None else model_spec(prim.row_residual),
        "n_leaves": len(arrays),
        "config": config or {},
        "metrics": metrics or {},
    }
    write_json(directory / "primitive.json", json.dumps(meta, indent=2))
    return directory


def _cov_spec(cov) -> dict[str, Any]:
    if isinstance(cov, CellCovariance):
        return {"storage": "cells", "n": int(cov.blocks.shape[0]), "stencil": list(cov.stencil)}
    if isinstance(cov, BlockTridiag):
        return {"storage": "banded", "n": int(cov.n), "b": int(cov.b)}
    return {"storage": "dense", "n": int(cov.shape[0])}


def posterior_spec(post: Posterior) -> dict[str, Any]:
    """JSON description of a posterior's storage, enough to rebuild its skeleton."""
    return {"critic": _cov_spec(post.critic), "actor": [_cov_spec(c) for c in post.actor],
            "error_field": None if post.error_field is None else model_spec(post.error_field),
            "n_leaves": len(array_leaves(post))}


def _cov_skeleton(spec: dict[str, Any]):
    if spec["storage"] == "cells":
        k = len(spec["stencil"])
        return CellCovariance(jnp.zeros((int(spec["n"]), k, k), jnp.float32), tuple(int(o) for o in spec["stencil"]))
    if spec["storage"] == "banded":
        return BlockTridiag.zeros(int(spec["n"]), int(spec["b"]))
    if spec["storage"] == "dense":
        return jnp.zeros((int(spec["n"]), int(spec["n"])), jnp.float32)
    raise PrimitiveLoadError(f"posterior storage must be cells, banded or dense (got {spec['storage']!r})")


def _posterior_skeleton(spec: dict[str, Any]) -> Posterior:
    z = jnp.zeros((), jnp.float32)
    n = int(spec["critic"]["n"])
    ef = spec.get("error_field")  # absent in primitives written before the field existed
    if ef is not None and ef.get("type") != "bspline":
        raise PrimitiveLoadError(f"posterior.error_field must be a bspline field (got type {ef.get('type')!r})")
    return Posterior(critic=_cov_skeleton(spec["critic"]), actor=tuple(_cov_skeleton(a) for a in spec["actor"]),
                     gap=jnp.zeros(n, jnp.float32), value_scale=z, policy_scale=z, domain_radius=z,
                     outside_ramp=z, noise_rms=z, tau=z, error_field=None if ef is None else _skeleton(ef),
                     error_scale=None if ef is None else z)


def _load_posterior(d: Path, spec: dict[str, Any] | None) -> Posterior | None:
    if spec is None:
        return None
    skel = _posterior_skeleton(spec)
    like = array_leaves(skel)
    if len(like) != spec["n_leaves"]:
        raise PrimitiveLoadError(f"{d}: posterior has {spec['n_leaves']} arrays, expected {len(like)}")
    new = read_arrays(d / "posterior", like, digits=3)
    if not all(bool(np.all(np.isfinite(a))) for a in new):
        raise PrimitiveLoadError(f"{d}: the posterior checkpoint holds NaN or inf entries")
    return fill_leaves(skel, new, str(d / "posterior"))


def _load_row_residual(d: Path, spec: dict[str, Any] | None) -> BSplineModel | None:
    if spec is None:  # trained without one, or written before the field existed
        return None
    if spec.get("type") != "bspline":
        raise PrimitiveLoadError(f"{d}: row_residual must be a bspline field (got type {spec.get('type')!r})")
    skel = _skeleton(spec)
    like = array_leaves(skel)
    new = read_arrays(d / "row_residual", like, digits=3)
    if not all(bool(np.all(np.isfinite(a))) for a in new):
        raise PrimitiveLoadError(f"{d}: the row_residual checkpoint holds NaN or inf entries")
    return fill_leaves(skel, new, str(d / "row_residual"))


class PrimitiveLoadError(ValueError):
    """A primitive directory is missing, truncated, corrupted or of another version."""


def _check_meta(path, meta: dict, arrays) -> None:
    """Ranges of a loaded primitive (issue 8): a hand-edited or corrupted file fails here,
    naming the field, rather than giving NaN controls later."""
    def num(name, v, lo, strict):
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise PrimitiveLoadError(f"{path}: {name} must be a number (got {v!r})") from None
        if not np.isfinite(f) or f < lo or (strict and f == lo):
            raise PrimitiveLoadError(f"{path}: {name} must be {'>' if strict else '>='} {lo:g} (got {v!r})")

    num("u_max", meta["u_max"], 0.0, True)
    num("domain_radius", meta["domain_radius"], 0.0, True)
    num("discount", meta["discount"], 0.0, False)
    num("cost.q", meta["cost"]["q"], 0.0, False)
    for name, v in (("velocity", meta["velocity"]), ("cost.R", meta["cost"]["R"]), ("cost.u_c", meta["cost"]["u_c"])):
        try:
            ok = bool(np.all(np.isfinite(np.asarray(v, dtype=float))))
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise PrimitiveLoadError(f"{path}: {name} must be finite numbers (got {v!r})")
    if not all(bool(jnp.all(jnp.isfinite(a))) for a in arrays):
        raise PrimitiveLoadError(f"{path}: the model checkpoint holds NaN or inf weights")


def load_primitive(directory, robot: Robot | None = None) -> Primitive:
    """Read a primitive written by ``save_primitive`` (or ``hjb-train``).

    ``robot``: pass the robot of a primitive trained for a user-defined robot (one that
    ``hjb_jax.element.robots.robot_from_name`` does not know); its name and state dimension
    must match the stored ones. A primitive written before robots existed is the single
    integrator's."""
    d = Path(directory)
    meta_path = d / "primitive.json"
    if not meta_path.is_file():
        raise PrimitiveLoadError(f"{d}: not a primitive directory (no primitive.json)")
    try:
        meta = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise PrimitiveLoadError(f"{meta_path}: corrupted JSON ({e})") from None
    ver = meta.get("format_version")
    if ver != FORMAT_VERSION:
        raise PrimitiveLoadError(
            f"{meta_path}: format_version {ver!r} is not supported (this hjb_jax reads {FORMAT_VERSION})")
    try:
        skel = _skeleton(meta["model"])
        like = array_leaves(skel)
        if len(like) != meta["n_leaves"]:
            raise PrimitiveLoadError(f"{d}: model has {meta['n_leaves']} arrays, expected {len(like)}")
        new = read_arrays(d / "model", like, digits=3)
        model = fill_leaves(skel, new, str(d))
        shape = geometry.shape_from_dict(meta["shape"])
        c = meta["cost"]
        _check_meta(meta_path, meta, new)
        try:
            rob = robot_from_dict(meta.get("robot"), robot)
        except ValueError as e:
            raise PrimitiveLoadError(f"{meta_path}: {e}") from None
        return Primitive(model=model, shape=shape, velocity=jnp.asarray(meta["velocity"], jnp.float32),
                         cost=Cost(c["q"], c["R"], c["u_c"]), discount=jnp.float32(meta["discount"]),
                         domain_radius=jnp.float32(meta["domain_radius"]),
                         u_max=jnp.float32(meta["u_max"]), kind=meta.get("kind", "element"), robot=rob,
                         posterior=_load_posterior(d, meta.get("posterior")),
                         row_residual=_load_row_residual(d, meta.get("row_residual")))
    except PrimitiveLoadError:
        raise
    except (KeyError, TypeError) as e:
        raise PrimitiveLoadError(f"{meta_path}: missing or malformed field {e}") from None
    except Exception as e:  # orbax / tensorstore errors on truncated or corrupted data
        raise PrimitiveLoadError(f"{d}: cannot read the model checkpoint ({type(e).__name__}: {e})") from None

