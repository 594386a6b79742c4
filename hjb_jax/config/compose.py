"""``hjb-compose``'s configuration: the schema and its range checks."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

from hjb_jax.checks import ConfigError, check_finite, check_int_at_least, check_nonneg, check_positive
from hjb_jax.config.schema import RobotConfig
from hjb_jax.scenarios.field import FIELD_KINDS, Clutter, Crowd, Doorway, validate_field
from hjb_jax.scenarios.street import StreetCrossing, validate_street_crossing

SCENARIO_KINDS = {"street": StreetCrossing, "crowd": Crowd, "clutter": Clutter, "doorway": Doorway}


@dataclass
class NoiseConfig:
    """Closed-loop noise (issue 17, item 4): standard deviations, redrawn every step
    (:class:`hjb_jax.scenarios.rollout.Noise`)."""

    position: float = 0.0  # metres, on each observed element position
    velocity: float = 0.0  # m/s, on each observed element velocity (where the controller reads them)
    actuation: float = 0.0  # input units, on the applied input


@dataclass
class RiskConfig:
    """Risk-aware rows (issue 16, item 4; :func:`hjb_jax.compose.composer._risk_rows`)."""

    kappa: float = 0.0  # 0: off (today's rows, bit for bit); > 0 needs primitives with a posterior
    mode: str = "margin"  # margin: V_min + kappa sigma_V | chance: b - kappa std(row) at the goal's input


@dataclass
class ComposeConfig:
    """Every key of ``hjb-compose`` (Hydra structured config: unknown keys fail).

    ``p``, ``c``, ``V_min``, ``clearance``, ``domain_margin`` and ``pullback`` configure the learned
    composer (:func:`hjb_jax.compose.composer.make_composer`); ``clearance`` (metres from the
    agent's centre, so the agent's radius plus a margin) replaces ``V_min`` by each obstacle
    primitive's own level (:func:`hjb_jax.compose.composer.clearance_level`); ``c`` is also the oracle's CBF
    rate and ``oracle_margin`` its distance margin beyond the agent radius. ``robot`` is the
    agent's robot; learned primitives must have been trained for it.

    ``scenario`` is one of :data:`SCENARIO_KINDS`, chosen by its ``kind`` key (``street``: the
    street crossings, :class:`hjb_jax.scenarios.street.StreetCrossing`; ``crowd``, ``clutter``
    and ``doorway``: :mod:`hjb_jax.scenarios.field`). The street reads ``goal`` and ``obstacle``;
    the crowd reads ``goal`` and ``people``, the clutter ``goal`` and ``obstacles`` (one per
    ``scenario.obstacle_shapes``), the doorway ``goal``, ``wall`` and ``people``. ``people`` lists
    one primitive per trained speed (a speed family, :mod:`hjb_jax.compose.family`).
    """

    scenario: Any = field(default_factory=StreetCrossing)
    robot: RobotConfig = field(default_factory=RobotConfig)
    goal: str | None = None
    obstacle: str | None = None
    people: Optional[list] = None  # crowd, doorway: primitives of the person disc, one per trained speed
    obstacles: Optional[list] = None  # clutter: one primitive per scenario.obstacle_shapes entry
    wall: str | None = None  # doorway: the wall primitive
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    risk: RiskConfig = field(default_factory=RiskConfig)
    library: str | None = None  # with it, goal, obstacle, people, obstacles and wall are names in this library
    controller: str = "learned"  # learned | exact | oracle
    exact_q: float = 0.5  # controller=exact: the running cost q of the exact primitives
    episodes: int = 100
    seed: int = 0
    out_dir: str = "outputs/compose"
    p: float = 1.0
    c: float = 1.0
    V_min: float = 0.6
    clearance: Optional[float] = None
    deadlock: str = "none"  # none | tangent (hjb_jax.compose.composer._tangent_goal)
    row_residual: bool = False  # tighten each obstacle row by its primitive's stored HJB residual (learned only)
    domain_margin: float = 1.0
    pullback: float = 0.6
    oracle_margin: float = 0.05
    cbf_tol: float = 0.01
    figures: bool = True
    gif: bool = True
    gif_stride: int = 3
    timing_calls: int = 300


def scenario_from_dict(d: dict | None, prefix: str = "scenario."):
    """The scenario dataclass named by ``d["kind"]`` (default ``street``), unknown keys refused."""
    from hjb_jax.config.schema import from_dict

    d = dict(d or {})
    kind = d.get("kind", "street")
    if kind not in SCENARIO_KINDS:
        raise ConfigError(f"{prefix}kind must be one of {', '.join(SCENARIO_KINDS)} (got {kind!r})")
    return from_dict(SCENARIO_KINDS[kind], d, prefix)


def scenario_kind(cfg: ComposeConfig) -> str:
    return getattr(cfg.scenario, "kind", "street")


# which primitive keys each scene reads
_READS = {"street": ("goal", "obstacle"), "crowd": ("goal", "people"), "clutter": ("goal", "obstacles"),
          "doorway": ("goal", "wall", "people")}


def validate_compose(cfg: ComposeConfig) -> ComposeConfig:
    """Range checks of ``hjb-compose``'s config, one line naming the field."""
    if isinstance(cfg.scenario, dict):
        cfg.scenario = scenario_from_dict(cfg.scenario)
    if not isinstance(cfg.scenario, tuple(SCENARIO_KINDS.values())):
        raise ConfigError(f"scenario must be one of {', '.join(SCENARIO_KINDS)} (got {type(cfg.scenario).__name__})")
    if cfg.controller not in ("learned", "exact", "oracle"):
        raise ConfigError(f"controller must be learned, exact or oracle (got {cfg.controller!r})")
    check_positive("exact_q", cfg.exact_q)
    kind = scenario_kind(cfg)
    reads = _READS[kind]
    for k in ("obstacle", "people", "obstacles", "wall"):
        if k not in reads and getattr(cfg, k) not in (None, [], ""):
            raise ConfigError(f"scenario {kind} reads {', '.join(f'{r}=' for r in reads)} and not {k}= "
                              f"(got {k}={getattr(cfg, k)!r})")
    if kind in FIELD_KINDS and cfg.controller == "oracle":
        raise ConfigError(f"controller=oracle knows the street's cars only; scenario {kind} runs "
                          "controller=learned or controller=exact")
    if cfg.controller == "learned":
        for k in reads:
            v = getattr(cfg, k)
            if not v:
                if k in ("people", "obstacles"):
                    what = "one per trained speed" if k == "people" else "one per scenario.obstacle_shapes entry"
                    raise ConfigError(f"controller=learned with scenario {kind} needs {k}='[DIR,...]' "
                                      f"(primitive directories written by hjb-train, {what})")
                raise ConfigError(f"controller=learned needs {k}=DIR (a primitive directory "
                                  "written by hjb-train)")
        for k in ("people", "obstacles"):
            v = getattr(cfg, k)
            if k in reads and (isinstance(v, str) or not hasattr(v, "__len__")):
                raise ConfigError(f"{k} must be a list such as {k}='[DIR,DIR]' (got {v!r})")
        if kind == "clutter" and len(cfg.obstacles) != len(cfg.scenario.obstacle_shapes):
            raise ConfigError(f"obstacles lists {len(cfg.obstacles)} primitives; scenario.obstacle_shapes has "
                              f"{len(cfg.scenario.obstacle_shapes)} shapes (one primitive per shape, in order)")
    for k in ("episodes", "gif_stride", "timing_calls"):
        check_int_at_least(k, getattr(cfg, k), 1)
    if not 0.0 < check_finite("p", cfg.p) <= 1.0:
        raise ConfigError(f"p must be in (0, 1] (got {cfg.p})")
    check_positive("c", cfg.c)
    if float(cfg.c) * float(cfg.scenario.dt) >= 1.0:
        raise ConfigError(f"c * scenario.dt must be < 1 (got c={cfg.c}, dt={cfg.scenario.dt})")
    for k in ("V_min", "domain_margin", "oracle_margin", "cbf_tol"):
        check_nonneg(k, getattr(cfg, k))
    if not 0.0 < check_finite("pullback", cfg.pullback) <= 1.0:
        raise ConfigError(f"pullback must be in (0, 1] (got {cfg.pullback})")
    if kind == "street":
        validate_street_crossing(cfg.scenario)
    else:
        validate_field(cfg.scenario)
    for k in ("position", "velocity", "actuation"):
        check_nonneg(f"noise.{k}", getattr(cfg.noise, k))
    if cfg.deadlock not in ("none", "tangent"):
        raise ConfigError(f"deadlock must be none or tangent (got {cfg.deadlock!r})")
    check_nonneg("risk.kappa", cfg.risk.kappa)
    if cfg.risk.mode not in ("margin", "chance"):
        raise ConfigError(f"risk.mode must be margin or chance (got {cfg.risk.mode!r})")
    if not isinstance(cfg.row_residual, bool):
        raise ConfigError(f"row_residual must be true or false (got {cfg.row_residual!r})")
    if cfg.row_residual and cfg.controller != "learned":
        raise ConfigError(f"row_residual=true reads the learned primitives' stored residuals; controller="
                          f"{cfg.controller} has none (its rows are exact, or model-based: use row_residual=false)")
    if cfg.risk.kappa > 0 and cfg.controller != "learned":
        raise ConfigError(f"risk.kappa > 0 reads the learned primitives' posteriors; controller={cfg.controller} "
                          "has none (use risk.kappa=0)")
    if cfg.clearance is not None:
        if cfg.controller == "oracle":
            raise ConfigError("clearance sets the learned / exact composer's levels; the oracle keeps "
                              "oracle_margin metres beyond the agent's radius (leave clearance null)")
        r = check_positive("clearance", cfg.clearance)
        if r <= float(cfg.scenario.agent_radius):
            raise ConfigError(f"clearance ({r:g} m) must exceed scenario.agent_radius "
                              f"({float(cfg.scenario.agent_radius):g} m): it is measured from the agent's centre")
    robot = build_robot(cfg)
    if cfg.controller == "exact" and robot.name != "single_integrator":
        raise ConfigError(f"controller=exact needs robot=single_integrator (the closed forms of MATH.md "
                          f"section 4 are the single integrator's; got robot={robot.name})")
    return cfg


def build_robot(cfg: ComposeConfig):
    """The :class:`hjb_jax.element.robots.Robot` of ``cfg.robot`` (ConfigError naming the field)."""
    from hjb_jax.element.robots import robot_from_name

    return robot_from_name(cfg.robot.name, r_omega=cfg.robot.r_omega)
