"""``hjb-compose``'s configuration: the schema and its range checks."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

from hjb_jax.checks import ConfigError, check_finite, check_int_at_least, check_nonneg, check_positive
from hjb_jax.config.schema import RobotConfig
from hjb_jax.scenarios.street import StreetCrossing, validate_street_crossing


@dataclass
class ComposeConfig:
    """Every key of ``hjb-compose`` (Hydra structured config: unknown keys fail).

    ``p``, ``c``, ``V_min``, ``clearance``, ``domain_margin`` and ``pullback`` configure the learned
    composer (:func:`hjb_jax.compose.composer.make_composer`); ``clearance`` (metres from the
    agent's centre, so the agent's radius plus a margin) replaces ``V_min`` by each obstacle
    primitive's own level (:func:`hjb_jax.compose.composer.clearance_level`); ``c`` is also the oracle's CBF
    rate and ``oracle_margin`` its distance margin beyond the agent radius. ``robot`` is the
    agent's robot; learned primitives must have been trained for it.
    """

    scenario: StreetCrossing = field(default_factory=StreetCrossing)
    robot: RobotConfig = field(default_factory=RobotConfig)
    goal: str | None = None
    obstacle: str | None = None
    library: str | None = None  # with it, goal and obstacle are primitive names in this library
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
    domain_margin: float = 1.0
    pullback: float = 0.6
    oracle_margin: float = 0.05
    cbf_tol: float = 0.01
    figures: bool = True
    gif: bool = True
    gif_stride: int = 3
    timing_calls: int = 300


def validate_compose(cfg: ComposeConfig) -> ComposeConfig:
    """Range checks of ``hjb-compose``'s config, one line naming the field."""
    if cfg.controller not in ("learned", "exact", "oracle"):
        raise ConfigError(f"controller must be learned, exact or oracle (got {cfg.controller!r})")
    check_positive("exact_q", cfg.exact_q)
    if cfg.controller == "learned":
        for k in ("goal", "obstacle"):
            if not getattr(cfg, k):
                raise ConfigError(f"controller=learned needs {k}=DIR (a primitive directory "
                                  "written by hjb-train)")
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
    validate_street_crossing(cfg.scenario)
    if cfg.deadlock not in ("none", "tangent"):
        raise ConfigError(f"deadlock must be none or tangent (got {cfg.deadlock!r})")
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
