"""The B-spline's knot spacing follows the budget (``model.knot_spacing=null``, the default):
``hjb_jax.config.build.knot_spacing``. Weight counts come from the built models themselves."""

from __future__ import annotations

import math

import pytest

from hjb_jax import config as C
from hjb_jax.checks import ConfigError
from hjb_jax.cli.train import train_config
from hjb_jax.config.build import FINEST_KNOT_SPACING, fit_transitions, knot_spacing


def _cfg(*over):
    cfg, _ = train_config(["model=bspline", *over])
    return C.validate(cfg)


def _weights(cfg, spacing=None) -> int:
    if spacing is not None:
        cfg.model.knot_spacing = spacing
    return int(C.build_model(cfg).w_v.size)


@pytest.mark.parametrize("element", ["rectangle", "car", "circle", "polygon", "random_polygon", "goal"])
def test_the_default_budget_keeps_the_default_grid(element):
    """At the default 400,000 transitions every shipped 2-D element keeps spacing 0.2, so no default
    figure moves; and it has the stated transitions per weight."""
    cfg = _cfg(f"element={element}")
    assert fit_transitions(cfg) == 400_000
    assert knot_spacing(cfg) == FINEST_KNOT_SPACING == 0.2
    assert 400_000 / _weights(cfg) >= cfg.model.transitions_per_weight


@pytest.mark.parametrize("over", [("trainer.n_envs=100",), ("trainer.n_envs=400",), ("trainer.n_envs=800",),
                                  ("trainer.n_envs=4000",), ("robot=unicycle", "model.knot_spacing=null")])
def test_a_smaller_budget_gets_the_finest_ladder_spacing_with_enough_data_per_weight(over):
    """Both grid layouts (the 2-D cubic disc, and the unicycle's 3-D axes with the rule asked for)."""
    cfg = _cfg(*over)
    s, k, n = knot_spacing(cfg), cfg.model.transitions_per_weight, fit_transitions(cfg)
    assert s > 0.2
    # the rule holds at s, and fails one ladder step finer
    assert n >= k * _weights(_cfg(*over), s)
    step = round(math.log(s / 0.2) / math.log(1.05))
    assert s == pytest.approx(round(0.2 * 1.05 ** step, 3))
    finer = round(0.2 * 1.05 ** (step - 1), 3)
    assert n < k * _weights(_cfg(*over), finer)
    # the model that the run builds is on that grid
    assert _weights(cfg) == _weights(_cfg(*over), s)


def test_an_explicit_spacing_is_used_whatever_the_budget_and_robots_keep_theirs():
    assert knot_spacing(_cfg("trainer.n_envs=100", "model.knot_spacing=0.3")) == 0.3
    assert knot_spacing(_cfg("robot=unicycle")) == 0.5  # conf/train/robot/unicycle.yaml
    assert knot_spacing(_cfg("model.transitions_per_weight=5", "trainer.n_envs=400")) < knot_spacing(
        _cfg("trainer.n_envs=400"))


def test_what_a_fit_reads_is_one_epoch_for_the_subsolution_and_every_epoch_for_first_order_rules():
    assert fit_transitions(_cfg("trainer.n_envs=400")) == 20_000
    assert fit_transitions(_cfg("trainer.n_envs=400", "trainer.epochs=3")) == 20_000
    assert fit_transitions(_cfg("trainer=paper")) == 20_000 * 16 * 100


def test_too_few_transitions_for_any_grid_warn_and_bad_settings_name_the_field():
    with pytest.warns(UserWarning, match="transitions_per_weight"):
        s = knot_spacing(_cfg("trainer.n_envs=10", "trainer.n_steps=10"))
    assert s == pytest.approx(0.5 * 5.5)
    for bad, field in (("model.transitions_per_weight=0", "model.transitions_per_weight"),
                       ("model.knot_spacing=-0.1", "model.knot_spacing")):
        with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
            _cfg(bad)
