"""The posterior around the maximal subsolution (issue 16; hjb_jax.learn.posterior).

- the banded selected inverse is the dense inverse on every entry it holds;
- sequential information updates equal the batch posterior of a linear-Gaussian toy, computed
  independently by a covariance-form Kalman filter in NumPy;
- a trained primitive's ``value_std`` and ``policy_std`` are finite and > 0 everywhere, wide
  outside the training disc, and survive save/load;
- ``risk.kappa = 0`` is today's composer bit for bit, and ``kappa > 0`` tightens the rows exactly
  as a raised ``V_min`` does (margin) or as the row's Gaussian says (chance).
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_jax.compose import composer as Cm
from hjb_jax.element.geometry import Rectangle
from hjb_jax.learn.posterior import CellCovariance, calibration, covariance, information_update, spearman
from hjb_jax.models.banded import BlockTridiag
from hjb_jax.models.rows import DenseRows, SparseRows
from hjb_jax.primitive.core import load_primitive, save_primitive
from hjb_jax.primitive.exact import exact_primitive


def _banded_spd(n, w, seed=0):
    rng = np.random.default_rng(seed)
    A = np.zeros((n, n))
    for i in range(n):
        for j in range(max(0, i - w), min(n, i + w + 1)):
            A[i, j] = rng.normal()
    return A @ A.T + n * np.eye(n)


@pytest.mark.parametrize("n,b", [(23, 9), (7, 9), (40, 10)])
def test_selected_inverse_is_the_dense_inverse_on_its_pattern(n, b):
    with jax.enable_x64(True):
        A = _banded_spd(n, 4)  # band 8 <= b
        S = BlockTridiag.from_dense(jnp.asarray(A), b).cholesky().selected_inverse()
        r, c = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
        held = np.abs(r // b - c // b) <= 1
        E = np.asarray(S.entries(jnp.asarray(r), jnp.asarray(c)))
        inv = np.linalg.inv(A)
    np.testing.assert_allclose(E[held], inv[held], rtol=1e-9, atol=1e-12)
    assert np.all(E[~held] == 0.0)


def _kalman(P, x, H, y, noise):
    """Covariance-form Kalman update (NumPy): the independent reference."""
    S = H @ P @ H.T + np.diag(noise)
    K = P @ H.T @ np.linalg.inv(S)
    return x + K @ (y - H @ x), (np.eye(P.shape[0]) - K @ H) @ P


def test_sequential_information_updates_equal_the_batch_kalman_posterior():
    """A linear-Gaussian toy: w ~ N(0, s0^2 I), y = H w + e. Three batches through
    ``information_update`` (dense and banded storage) against one covariance-form Kalman filter
    run batch by batch and against the closed form on the union."""
    rng = np.random.default_rng(1)
    n, s0 = 30, 2.0
    stencil = (0, 1, 5, 6)  # a 2-D grid stencil with rows of 5 nodes: band 6
    k = len(stencil)
    batches = []
    for _ in range(3):
        M = 50
        idx = rng.integers(0, n - 6, M)[:, None] + np.asarray(stencil)[None]
        batches.append((idx, rng.normal(size=(M, k)), rng.normal(size=M), 0.1 + rng.random(M)))
    with jax.enable_x64(True):
        dense = jnp.eye(n) / s0**2
        banded = BlockTridiag.zeros(n, 12, jnp.float64).add_identity(1.0 / s0**2)
        eta = jnp.zeros(n)
        P, x = s0**2 * np.eye(n), np.zeros(n)
        for idx, val, y, nv in batches:
            rows = SparseRows(jnp.asarray(idx), jnp.asarray(val), n, stencil)
            dense = information_update(dense, DenseRows(rows.dense()), jnp.asarray(nv))
            banded = information_update(banded, rows, jnp.asarray(nv))
            eta = eta + rows.rmatvec(jnp.asarray(y / nv))
            H = np.asarray(rows.dense())
            x, P = _kalman(P, x, H, y, nv)
        cov = np.asarray(covariance(dense))
        mean = np.linalg.solve(np.asarray(dense), np.asarray(eta))
        Sb = covariance(banded)
        r, c = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
        held = np.abs(r // 12 - c // 12) <= 1
        Eb = np.asarray(Sb.entries(jnp.asarray(r), jnp.asarray(c)))
        # the per-cell storage a primitive keeps reads the same quadratic forms
        q_cells = np.asarray(CellCovariance.from_banded(Sb, stencil).quad(rows))
    np.testing.assert_allclose(cov, P, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(q_cells, np.einsum("ni,ij,nj->n", H, P, H), rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(mean, x, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(Eb[held], P[held], rtol=1e-8, atol=1e-10)
    # and the closed-form batch posterior on the union of the data
    H = np.zeros((sum(i.shape[0] for i, *_ in batches), n))
    rows_at = np.concatenate([i for i, *_ in batches])
    np.add.at(H, (np.arange(H.shape[0])[:, None], rows_at), np.concatenate([v for _, v, *_ in batches]))
    N = np.concatenate([b[3] for b in batches])
    batch = np.linalg.inv(np.eye(n) / s0**2 + H.T @ (H / N[:, None]))
    np.testing.assert_allclose(cov, batch, rtol=1e-8, atol=1e-10)


def test_spearman_and_calibration_figures():
    a = jnp.arange(10.0)
    assert float(spearman(a, a**3)) == pytest.approx(1.0)
    assert float(spearman(a, -a)) == pytest.approx(-1.0)
    err = jnp.asarray([0.5, 1.5, 2.5, 3.5])
    m = calibration(err, jnp.ones(4))
    assert [float(m[f"value_coverage_{k}"]) for k in (1, 2, 3)] == [0.25, 0.5, 0.75]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A CI-sized B-spline car primitive (40,000 transitions, knot spacing 0.5) with its posterior."""
    from hjb_jax.cli.train import train_config
    from hjb_jax.runs.pipeline import run

    out = tmp_path_factory.mktemp("post")
    cfg, d = train_config(["element=car", "model=bspline", "trainer=default", "model.knot_spacing=0.5",
                           "model.refine=1", "progress=false", "figures=false", "discount=0"])
    m = run(cfg, out, resolved=d)
    return out, m


def test_a_trained_primitive_has_finite_positive_error_bars_wide_outside(trained):
    out, m = trained
    prim = load_primitive(out)
    assert prim.posterior is not None and m["posterior"] == "laplace+gap_field"
    for k in ("value_coverage_1", "value_coverage_2", "value_coverage_3", "value_std_spearman", "posterior_seconds"):
        assert np.isfinite(m[k]), k
    assert m["value_coverage_1"] <= m["value_coverage_2"] <= m["value_coverage_3"]
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.uniform(-6, 6, (400, 2)), rng.uniform(-200, 200, (100, 2)),
                          [[0.0, 0.0], [5.5, 0.0], [1e4, -1e4]]]).astype(np.float32)
    sv, su = np.asarray(prim.value_std(pts)), np.asarray(prim.policy_std(pts))
    assert sv.shape == (pts.shape[0],) and su.shape == (pts.shape[0], 2)
    assert np.all(np.isfinite(sv)) and np.all(sv > 0) and np.all(np.isfinite(su)) and np.all(su > 0)
    far = np.linalg.norm(pts, axis=1) > float(prim.domain_radius) + 1.0
    inside = np.linalg.norm(pts, axis=1) < float(prim.domain_radius) - 1.0
    scale = float(prim.posterior.value_scale)
    assert np.all(sv[far] >= scale), "sigma_V far outside the training disc must reach the prior scale"
    assert np.median(sv[inside]) < 0.2 * scale, "inside, with data, sigma_V must be far below the prior scale"
    # the saved posterior is the one in memory
    again = load_primitive(out)
    np.testing.assert_array_equal(np.asarray(again.value_std(pts)), sv)


def test_the_error_field_is_the_model_error_term_and_old_posteriors_keep_the_branch_gap(trained, tmp_path):
    """With ``trainer.posterior.error_field`` (the default) ``sigma_V^2`` inside the disc is the Laplace
    term plus ``(scale max(e, 0))^2`` for the stored gap field ``e``; a posterior written before the
    field existed (no ``error_field`` in its spec) loads and keeps the branch gap. The field ranks the
    error: on this CI-sized car measured coverage 0.90 / 0.96 / 0.97 at k = 1 / 2 / 3 and Spearman
    0.71 (the branch gap ranked default primitives at -0.02 to 0.17); bar k = 2 >= 0.85, Spearman >= 0.5."""
    import equinox as eqx

    from hjb_jax.learn.posterior import _quad

    out, m = trained
    prim = load_primitive(out)
    post = prim.posterior
    assert post.error_field is not None and m["error_field_reached"] >= 0.95 * m["error_field_starts"]
    assert m["error_field_scale"] == pytest.approx(float(post.error_scale)) and float(post.error_scale) > 0
    assert m["value_coverage_2"] >= 0.85 and m["value_std_spearman"] >= 0.5, m
    rng = np.random.default_rng(1)
    pts = jnp.asarray(rng.uniform(-3.5, 3.5, (300, 2)), jnp.float32)
    rows = prim.model.critic_rows(pts)
    lap = np.maximum(np.asarray(_quad(post.critic, rows)), 0.0)
    e = np.maximum(np.asarray(post.error_field.value(pts)), 0.0)
    assert np.mean(e > 0) > 0.5  # a field, not a constant 0
    np.testing.assert_allclose(np.asarray(post.value_var(prim.model, pts)), lap + (float(post.error_scale) * e) ** 2,
                               rtol=1e-5, atol=1e-10)
    old = eqx.tree_at(lambda p: (p.error_field, p.error_scale), post, (None, None))
    save_primitive(tmp_path, eqx.tree_at(lambda p: p.posterior, prim, old))
    meta = json.loads((tmp_path / "primitive.json").read_text())
    assert meta["posterior"]["error_field"] is None
    del meta["posterior"]["error_field"]  # as written before the field existed
    (tmp_path / "primitive.json").write_text(json.dumps(meta))
    back = load_primitive(tmp_path).posterior
    assert back.error_field is None and back.error_scale is None
    gap = np.asarray(rows.matvec(post.gap)) ** 2
    np.testing.assert_allclose(np.asarray(back.value_var(prim.model, pts)), lap + gap, rtol=1e-5, atol=1e-10)


def test_a_primitive_without_posterior_loads_and_says_so(trained, tmp_path):
    out, _ = trained
    prim = load_primitive(out)
    import equinox as eqx

    bare = eqx.tree_at(lambda p: p.posterior, prim, None, is_leaf=lambda v: v is None)
    save_primitive(tmp_path, bare)
    meta = json.loads((tmp_path / "primitive.json").read_text())
    assert meta["posterior"] is None
    del meta["posterior"]  # as written before posteriors existed
    (tmp_path / "primitive.json").write_text(json.dumps(meta))
    old = load_primitive(tmp_path)
    assert old.posterior is None
    with pytest.raises(ValueError, match="no posterior"):
        old.value_std(jnp.zeros((1, 2)))
    goal = exact_primitive(Rectangle(2.0, 2.0), kind="goal")
    with pytest.raises(ValueError, match="needs primitives with a posterior"):
        Cm.make_composer([Cm.ElementSpec(goal, position=(0.0, 10.0), role="goal"),
                          Cm.ElementSpec(old, velocity=(0.8, 0.0))], risk_kappa=1.0)


def _scene(prim, **kw):
    goal = exact_primitive(Rectangle(2.0, 2.0), kind="goal")
    specs = [Cm.ElementSpec(goal, position=(0.0, 10.0), role="goal"),
             Cm.ElementSpec(prim, position=(0.0, 0.0), velocity=(0.8, 0.0))]
    return Cm.make_composer(specs, **kw)


def test_kappa_zero_is_todays_composer_and_margin_is_a_raised_level(trained):
    prim = load_primitive(trained[0])
    step = jax.jit(Cm.compose_step)
    states = np.asarray([[0.5, -2.2], [2.8, 0.3], [-3.0, 1.6], [0.0, 2.5], [4.0, 4.0]], np.float32)
    car = np.zeros((1, 2), np.float32)
    base, zero = _scene(prim), _scene(prim, risk_kappa=0.0)
    kappa = 1.5
    margin = _scene(prim, risk_kappa=kappa, risk_mode="margin")
    chance = _scene(prim, risk_kappa=kappa, risk_mode="chance")
    tighter = same = 0
    for s in states:
        u0, i0 = step(base, s, car)
        u1, i1 = step(zero, s, car)
        np.testing.assert_array_equal(np.asarray(u0), np.asarray(u1))
        np.testing.assert_array_equal(np.asarray(i0.rhs), np.asarray(i1.rhs))
        if bool(i1.active[0]):  # kappa = 0 is Eq. (11) itself: the row from the primitive's own V and u*
            V, us = prim.model.value_policy(jnp.asarray(s)[None])  # car at the origin, heading 0
            a, b, _ = Cm.cbf_row(V, us, prim, jnp.ones(1), 1.0, 0.6)
            np.testing.assert_allclose(np.asarray(i1.rhs), np.asarray(b), rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(np.asarray(i1.G), np.asarray(a), rtol=1e-5, atol=1e-6)
        # margin: the same composer with V_min raised by kappa sigma_V at this state
        sv = float(prim.value_std(jnp.asarray(s)[None])[0])
        raised = _scene(prim, V_min=0.6 + kappa * sv, risk_kappa=0.0)
        # (where that raised level leaves no input in the ball, the risk step relaxes its tightening
        # instead: test_infeasible_risk_rows_are_relaxed_not_dropped)
        _, im = step(margin, s, car)
        _, ir = step(raised, s, car)
        if float(im.risk_scale) == 1.0:
            np.testing.assert_allclose(np.asarray(im.rhs), np.asarray(ir.rhs), rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(np.asarray(im.h), np.asarray(ir.h), rtol=1e-5, atol=1e-6)
            same += 1
        else:
            assert not bool(ir.feasible) and bool(im.feasible)
        _, ic = step(chance, s, car)
        if bool(i0.active[0]):
            assert float(ic.rhs[0]) < float(i0.rhs[0]) and float(im.rhs[0]) < float(i0.rhs[0])
            tighter += 1
    assert tighter >= 3 and same >= 3


def test_infeasible_risk_rows_are_relaxed_not_dropped(trained):
    """When the tightened row has no solution in ``|u| <= u_max``, the step keeps the largest share of
    the tightening in ``RISK_LADDER`` that has one and reports it (``info.risk_scale``), down to the
    untightened rows (``kappa = 0``'s answer)."""
    prim = load_primitive(trained[0])
    step = jax.jit(Cm.compose_step)
    car = np.zeros((1, 2), np.float32)
    s = np.asarray([0.5, -2.2], np.float32)
    u0, i0 = step(_scene(prim), s, car)
    assert bool(i0.active[0]) and bool(i0.feasible) and float(i0.risk_scale) == 1.0
    b0, a = float(i0.rhs[0]), np.asarray(i0.G[0])
    _, i1 = step(_scene(prim, risk_kappa=1.0, risk_mode="chance"), s, car)
    sd = b0 - float(i1.rhs[0])  # the row's std at this state, read at u_goal
    assert sd > 0 and float(i1.risk_scale) == 1.0
    # a kappa whose full tightening leaves no input in the ball (the row needs rhs >= -u_max |a|)
    # but whose half does
    k = 1.5 * (b0 + 1.0 * np.linalg.norm(a)) / sd
    uh, ih = step(_scene(prim, risk_kappa=float(k), risk_mode="chance"), s, car)
    assert float(ih.risk_scale) == 0.5 and bool(ih.feasible)
    np.testing.assert_allclose(float(ih.rhs[0]), b0 - 0.5 * k * sd, rtol=1e-4, atol=1e-5)
    assert float(a @ np.asarray(uh)) <= float(ih.rhs[0]) + 1e-4
    # no share but 0 is feasible: the kappa = 0 answer
    uz, iz = step(_scene(prim, risk_kappa=1e5, risk_mode="chance"), s, car)
    assert float(iz.risk_scale) == 0.0
    np.testing.assert_allclose(np.asarray(uz), np.asarray(u0), atol=1e-6)
    np.testing.assert_allclose(np.asarray(iz.rhs), np.asarray(i0.rhs), rtol=1e-6, atol=1e-6)
    # margin mode relaxes the safety value with the row: h is the level the kept share enforced
    _, im = step(_scene(prim, risk_kappa=1e5), s, car)
    assert float(im.risk_scale) == 0.0
    np.testing.assert_allclose(np.asarray(im.h), np.asarray(i0.h), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(im.rhs), np.asarray(i0.rhs), rtol=1e-6, atol=1e-6)


def test_risk_settings_are_checked():
    from hjb_jax.checks import ConfigError
    from hjb_jax.config.compose import ComposeConfig, validate_compose

    cfg = ComposeConfig(goal="g", obstacle="o")
    cfg.risk.kappa = -1.0
    with pytest.raises(ConfigError, match="risk.kappa"):
        validate_compose(cfg)
    cfg = ComposeConfig(goal="g", obstacle="o")
    cfg.risk.mode = "cvar"
    with pytest.raises(ConfigError, match="risk.mode"):
        validate_compose(cfg)
    cfg = ComposeConfig(controller="exact")
    cfg.risk.kappa = 1.0
    with pytest.raises(ConfigError, match="posteriors"):
        validate_compose(cfg)
    goal = exact_primitive(Rectangle(2.0, 2.0), kind="goal")
    with pytest.raises(ValueError, match="risk.mode"):
        Cm.make_composer([Cm.ElementSpec(goal, role="goal")], risk_mode="cvar")


def test_a_gp_primitive_keeps_a_dense_posterior(tmp_path):
    """The dense basis' path (the GP): dense covariances, finite positive stds that reach the prior
    scale far outside, reloaded unchanged."""
    from hjb_jax.cli.train import train_config
    from hjb_jax.runs.pipeline import run

    cfg, d = train_config(["model=gp", "trainer.n_envs=240", "progress=false", "figures=false"])
    m = run(cfg, tmp_path, resolved=d)
    prim = load_primitive(tmp_path)
    n = prim.model.n_base
    assert prim.posterior.critic.shape == (n, n) and all(a.shape == (n, n) for a in prim.posterior.actor)
    assert 0.0 <= m["value_coverage_1"] <= m["value_coverage_2"] <= 1.0
    pts = np.asarray([[3.0, 0.5], [-2.5, 2.0], [40.0, 0.0]], np.float32)
    sv, su = np.asarray(prim.value_std(pts)), np.asarray(prim.policy_std(pts))
    assert np.all(np.isfinite(sv)) and np.all(sv > 0) and np.all(np.isfinite(su)) and np.all(su > 0)
    assert sv[2] >= float(prim.posterior.value_scale) > sv[0]
