"""The local-support basis against brute force, and the sparse rows against dense algebra."""

from __future__ import annotations

import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_jax.models.bspline import BSplineModel, grid_for
from hjb_jax.models.rows import DenseRows, SparseRows, concat_rows


def _beta3(r):
    """The centred cubic B-spline, written from its textbook piecewise form (independent of _cubic)."""
    a = np.abs(r)
    return np.where(a < 1, 2 / 3 - a**2 + a**3 / 2, np.where(a < 2, (2 - a) ** 3 / 6, 0.0))


def _brute(model: BSplineModel, x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """sum_j prod_k beta3((x_k - c_jk) / h) w_j over every node j (float64 NumPy)."""
    lo, h = np.asarray(model.lo, np.float64), float(model.spacing)
    nodes = np.stack(np.meshgrid(*[lo[k] + h * np.arange(s) for k, s in enumerate(model.shape)], indexing="ij"),
                     -1).reshape(-1, model.d)
    B = np.prod(_beta3((x[:, None, :] - nodes[None]) / h), -1)  # (N, n)
    return B @ w


@pytest.mark.parametrize("d", [2, 3])
def test_basis_matches_brute_force_and_sums_to_one(d):
    m = BSplineModel.on_disc(1.5, 0.5, d=d)
    rng = np.random.default_rng(d)
    x = rng.uniform(-1.5, 1.5, (200, d))
    w = rng.normal(size=m.n_basis)
    mw = BSplineModel(m.lo, m.spacing, m.shape, w_v=w, w_u=np.stack([w, -2 * w], 1))
    V = np.asarray(mw.value(jnp.asarray(x, jnp.float32)))
    np.testing.assert_allclose(V, _brute(m, x, w), atol=2e-5 * np.max(np.abs(V)))
    U = np.asarray(mw.policy(jnp.asarray(x, jnp.float32)))
    np.testing.assert_allclose(U[:, 1], -2 * _brute(m, x, w), atol=4e-5 * np.max(np.abs(U)))
    ones = BSplineModel(m.lo, m.spacing, m.shape, w_v=np.ones(m.n_basis))
    np.testing.assert_allclose(np.asarray(ones.value(jnp.asarray(x, jnp.float32))), 1.0, atol=1e-5)
    idx, B = m.local_features(jnp.asarray(x, jnp.float32))
    assert idx.shape == (200, 4**d) and B.shape == (200, 4**d)
    assert all(len(set(r)) == 4**d for r in np.asarray(idx).tolist())  # distinct columns per row


@pytest.mark.parametrize("d", [2, 3])
def test_gradient_is_exact_derivative(d):
    m = BSplineModel.on_disc(1.2, 0.4, d=d)
    rng = np.random.default_rng(10 + d)
    mw = BSplineModel(m.lo, m.spacing, m.shape, w_v=rng.normal(size=m.n_basis))
    x = rng.uniform(-1.15, 1.15, (64, d))
    with jax.enable_x64(True):
        m64 = jax.tree.map(lambda a: a.astype(jnp.float64) if isinstance(a, jax.Array) and a.dtype == jnp.float32
                           else a, mw)
        xs = jnp.asarray(x, jnp.float64)
        g = np.asarray(m64.grad_value(xs))
        g_auto = np.asarray(jax.vmap(jax.grad(m64.value1))(xs))
        eps = 1e-6
        fd = np.stack([(np.asarray(m64.value(xs + eps * e)) - np.asarray(m64.value(xs - eps * e))) / (2 * eps)
                       for e in np.eye(d)], -1)
        v = rng.normal(size=(64, d))
        _, dB = m64.local_directional(xs, jnp.asarray(v))
        idx, _ = m64.local_features(xs)
        dirn = np.sum(np.asarray(dB) * np.asarray(m64.w_v)[np.asarray(idx)], -1)
    np.testing.assert_allclose(g, g_auto, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(dirn, np.sum(g * v, -1), rtol=1e-9, atol=1e-9)


def test_sparse_rows_products_equal_dense():
    rng = np.random.default_rng(0)
    n, M, k = 30, 50, 4
    idx = np.stack([rng.choice(n, k, replace=False) for _ in range(M)])
    val = rng.normal(size=(M, k))
    with jax.enable_x64(True):
        S = SparseRows(jnp.asarray(idx), jnp.asarray(val), n)
        A = np.asarray(S.dense())
        D = DenseRows(jnp.asarray(A))
        z, y, w = rng.normal(size=n), rng.normal(size=M), rng.uniform(0.1, 2.0, M)
        for rows in (S, D):
            np.testing.assert_allclose(np.asarray(rows.matvec(jnp.asarray(z))), A @ z, rtol=1e-12)
            np.testing.assert_allclose(np.asarray(rows.rmatvec(jnp.asarray(y))), A.T @ y, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(np.asarray(rows.gram(jnp.asarray(w))), A.T @ np.diag(w) @ A, rtol=1e-12,
                                       atol=1e-12)
            np.testing.assert_allclose(np.asarray(rows.norms()), np.linalg.norm(A, axis=1), rtol=1e-12)
        both = concat_rows([S, S.scale(jnp.asarray(2 * np.ones(M)))])
        np.testing.assert_allclose(np.asarray(both.dense()), np.concatenate([A, 2 * A]), rtol=1e-12)
    with pytest.raises(TypeError, match="mixed"):
        concat_rows([S, D])


@pytest.mark.parametrize("chunk", [4096, 7])
def test_stencil_gram_equals_the_scatter_gram(chunk, monkeypatch):
    """Rows of a B-spline carry their stencil: the per-cell Gram sum equals the plain scatter, in one
    chunk of rows or in many (300 rows in chunks of 7: a padded last chunk)."""
    monkeypatch.setattr(SparseRows, "CHUNK", chunk)
    m = BSplineModel.on_disc(2.0, 0.5)
    x = jnp.asarray(np.random.default_rng(4).uniform(-2.0, 2.0, (300, 2)), jnp.float32)
    with jax.enable_x64(True):
        rows = m.critic_rows(x)
        rows = SparseRows(rows.idx, rows.val.astype(jnp.float64), rows.n, rows.stencil)
        plain = SparseRows(rows.idx, rows.val, rows.n)
        w = jnp.asarray(np.random.default_rng(5).uniform(0.1, 3.0, 300))
        np.testing.assert_allclose(np.asarray(rows.gram(w)), np.asarray(plain.gram(w)), rtol=1e-12, atol=1e-14)
        g = jnp.asarray(np.random.default_rng(6).normal(size=(300, 2)))
        o, op = rows.outer(g), plain.outer(g)
        np.testing.assert_allclose(np.asarray(o.gram(w)), np.asarray(op.gram(w)), rtol=1e-12, atol=1e-14)


def test_grid_covers_the_cube():
    lo, shape = grid_for(5.5, 0.5)
    m = BSplineModel(lo, 0.5, shape)
    corners = jnp.asarray(list(itertools.product([-5.5, 5.5], repeat=2)), jnp.float32)
    idx, B = m.local_features(corners)
    assert int(jnp.min(idx)) >= 0 and int(jnp.max(idx)) < m.n_basis
    np.testing.assert_allclose(np.asarray(jnp.sum(B, -1)), 1.0, atol=1e-5)
    with pytest.raises(ValueError, match="spacing"):
        grid_for(5.5, 0.0)


class _DenseBSpline(BSplineModel):
    """The same basis, but every row handed to the solvers as a dense matrix."""

    def critic_rows(self, x):
        return DenseRows(super().critic_rows(x).dense())

    def critic_directional_rows(self, x, v):
        return DenseRows(super().critic_directional_rows(x, v).dense())

    def actor_rows(self, x):
        return DenseRows(super().actor_rows(x).dense())

    def qp_penalty(self, ridge, weight):
        """The P-spline penalty written densely from Kronecker products (independent of the
        block-tridiagonal scatter): ``ridge I + smoothness weight h^-4 sum_k D_k^T D_k``."""
        P = ridge * np.eye(self.n_basis)
        for k, s in enumerate(self.shape):
            D = np.diff(np.eye(s), 2, axis=0)
            L = np.ones((1, 1))
            for j, t in enumerate(self.shape):
                L = np.kron(L, D.T @ D if j == k else np.eye(t))
            P = P + self.smoothness * weight / self.spacing**4 * jnp.asarray(L)
        return jnp.asarray(P, self.w_v.dtype)


def test_sparse_subsolution_fit_equals_the_dense_solve():
    """The maximal-subsolution QP and the LM actor on sparse rows give the dense solve's answer to 1e-6."""
    from hjb_jax import config as C
    from hjb_jax.element import env as envlib
    from hjb_jax.learn.rules import SubsolutionSettings, Task
    from hjb_jax.learn.subsolution import subsolution_fit

    cfg = C.TrainConfig()
    cfg.env.domain_radius, cfg.env.eval_radius = 4.0, 3.5
    cfg.element.width, cfg.element.height = 2.0, 1.0
    env = C.build_env(C.validate(cfg))
    tr = envlib.flatten(envlib.rollout_explore(env, jax.random.PRNGKey(0), 60, 40))
    task = Task(env.cost, jnp.float32(0.1))
    sparse = BSplineModel.on_disc(4.0, 0.8, smoothness=1e-3)
    dense = _DenseBSpline(sparse.lo, sparse.spacing, sparse.shape, smoothness=1e-3)
    s = SubsolutionSettings(n_positivity=300, max_contacts=300)
    f64 = lambda a: a.astype(jnp.float64) if eqx.is_inexact_array(a) else a  # noqa: E731
    with jax.enable_x64(True):  # the actor's LM runs in the model's dtype: compare in float64
        tr64, task64 = jax.tree.map(f64, (tr, task))
        fit = jax.jit(lambda m: subsolution_fit(m, tr64, task64, s))
        ms, info_s = fit(jax.tree.map(f64, sparse))
        md, info_d = fit(jax.tree.map(f64, dense))
    assert float(info_s["qp_converged"]) == 1.0 and float(info_d["qp_converged"]) == 1.0
    scale_v = float(jnp.max(jnp.abs(md.w_v)))
    np.testing.assert_allclose(np.asarray(ms.w_v), np.asarray(md.w_v), atol=1e-6 * scale_v)
    np.testing.assert_allclose(np.asarray(ms.w_u), np.asarray(md.w_u), atol=1e-5 * float(jnp.max(jnp.abs(md.w_u))))
    assert scale_v > 0.1  # a real solve, not two zero vectors


def test_small_bspline_run_meets_its_bar_and_round_trips(tmp_path):
    """model=bspline end to end, CI-sized (the GP's trainer: 40,000 transitions, so the budget rule picks
    knot spacing 0.614, 837 weights): measured with this config V rel. RMSE 0.025-0.026, cosine 0.994-0.995
    on the static rectangle over seeds 0-2 (2026-12-24); bar 0.05 / 0.985. The primitive saved by the run, loaded again,
    reproduces the run's own errors against the reference."""
    from hjb_jax import load_primitive
    from hjb_jax.cli.train import train_config
    from hjb_jax.config.build import knot_spacing
    from hjb_jax.runs.pipeline import run

    cfg, d = train_config(["model=bspline", "trainer=default", "progress=false", "trainer.posterior.enabled=false",
                           "figures=false"])
    m = run(cfg, tmp_path, resolved=d)
    assert m["reference"] == "exact_static" and m["qp_converged"] == 1.0
    assert m["value_rel_rmse"] <= 0.05, m
    assert m["policy_cosine"] >= 0.985, m
    prim = load_primitive(tmp_path)
    assert knot_spacing(cfg) == 0.614 and m["knot_spacing"] == pytest.approx(0.614, rel=1e-6)  # stored in float32
    assert isinstance(prim.model, BSplineModel) and prim.model.n_basis == m["critic_weights"] == 837
    from hjb_jax.reference.choice import choose_reference
    from hjb_jax.reference.exact import metrics

    grid, Vr, ur = choose_reference(prim.shape, prim.velocity, prim.cost, prim.discount).on_grid(prim.shape, 5.0)
    again = metrics(*prim.model.value_policy(grid), Vr, ur)
    assert float(again["value_rel_rmse"]) == pytest.approx(m["value_rel_rmse"], rel=1e-4)
    assert float(again["policy_cosine"]) == pytest.approx(m["policy_cosine"], rel=1e-5)
    # the row residual's field (trainer.row_residual, on by default), fitted on 40,000 held-out
    # transitions and stored: <= 0 where it is read, and saved with the primitive
    assert m["row_residual_transitions"] == 40_000 and prim.row_residual is not None
    corr = np.asarray(prim.row_correction(grid))
    assert np.all(corr <= 0.0) and np.all(np.isfinite(corr)) and corr.min() < 0.0


def test_thin_data_is_warned_and_recorded(tmp_path):
    """Too few transitions for a fine basis: the run warns, naming the count, and metrics.json records it."""
    from hjb_jax.cli.train import train_config
    from hjb_jax.runs.pipeline import run

    cfg, d = train_config(["model=bspline", "model.knot_spacing=0.5", "trainer.n_envs=20", "trainer.n_steps=20",
                           "trainer.subsolution.qp_iters=5", "trainer.subsolution.actor_iters=1", "progress=false",
                           "trainer.posterior.enabled=false", "figures=false", "reference=none"])
    with pytest.warns(UserWarning, match="basis functions are touched by fewer than 10 visited states"):
        m = run(cfg, tmp_path, resolved=d)
    assert m["thin_basis"] > 0.05 * m["touched_basis"] > 0


def test_more_contacts_than_the_qp_keeps_warn_with_the_count(tmp_path):
    """An epoch with more contact transitions than ``trainer.subsolution.max_contacts``: the QP keeps
    the first ones only, the run says so with both numbers, and metrics.json records the count."""
    from hjb_jax.cli.train import train_config
    from hjb_jax.runs.pipeline import run

    cfg, d = train_config(["model=bspline", "model.knot_spacing=0.5", "model.refine=1", "trainer.n_envs=40",
                           "trainer.n_steps=20", "trainer.subsolution.qp_iters=5", "trainer.subsolution.max_contacts=1",
                           "trainer.subsolution.n_positivity=50", "env.near_fraction=1.0", "progress=false",
                           "trainer.posterior.enabled=false", "figures=false", "reference=none"])
    with pytest.warns(UserWarning, match=r"contact transitions in an epoch, but trainer.subsolution.max_contacts is 1"):
        m = run(cfg, tmp_path, resolved=d)
    assert m["contacts"] > 1


def _psi_quadrature(warp, x: np.ndarray) -> np.ndarray:
    """psi(x) = -R0 + integral of psi' from a far-left point, by the trapezoid rule (float64):
    independent of the closed-form softplus integral."""
    out = np.empty_like(x)
    for k in range(x.shape[1]):
        a, w = warp.lo[k], warp.width
        r = warp.ratio[k] if isinstance(warp.ratio, tuple) else warp.ratio
        far = a - 60 * w  # psi(far) = far to float64 precision
        for i, xi in enumerate(x[:, k]):
            t = np.linspace(far, xi, 40001)
            dens = 1 + (r - 1) * (1 / (1 + np.exp(-(t - a) / w)) - 1 / (1 + np.exp(-(t - warp.hi[k]) / w)))
            out[i, k] = far + np.trapezoid(dens, t)
    return out


def test_warped_basis_matches_brute_force_and_its_derivative():
    from hjb_jax.models.bspline import Warp

    warp = Warp([-1.0, -0.5], [1.0, 0.4], width=0.3, ratio=2.5)
    m = BSplineModel.on_disc(2.0, 0.4, warp=warp)
    assert m.shape[0] > grid_for(2.0, 0.4)[1][0]  # the refined axis has more nodes
    rng = np.random.default_rng(7)
    x = rng.uniform(-2.0, 2.0, (40, 2))
    xi = _psi_quadrature(warp, x)
    np.testing.assert_allclose(warp(x)[0], xi, atol=1e-6)
    w = rng.normal(size=m.n_basis)
    mw = BSplineModel(m.lo, m.spacing, m.shape, w_v=w, warp=warp)
    plain = BSplineModel(m.lo, m.spacing, m.shape)  # the same grid, unwarped, at the warped points
    V = np.asarray(mw.value(jnp.asarray(x, jnp.float32)))
    np.testing.assert_allclose(V, _brute(plain, xi, w), atol=5e-5 * np.max(np.abs(V)))
    with jax.enable_x64(True):
        m64 = jax.tree.map(lambda a: a.astype(jnp.float64) if isinstance(a, jax.Array) and a.dtype == jnp.float32
                           else a, mw)
        g = np.asarray(m64.grad_value(jnp.asarray(x)))
        eps = 1e-6
        val = lambda p: np.asarray(m64.value(jnp.asarray(p)))  # noqa: E731
        fd = np.stack([(val(x + eps * e) - val(x - eps * e)) / (2 * eps) for e in np.eye(2)], -1)
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())
    one = Warp([-1.0, -0.5], [1.0, 0.4], ratio=1.0)
    np.testing.assert_allclose(one(x)[0], x, atol=1e-12)  # ratio 1 is the identity


def test_per_axis_ratios_warp_each_axis_by_its_own():
    """A warp with one ratio per axis is, axis by axis, the one-ratio warp of that axis (checked
    against the quadrature of its density); a ratio of 1 leaves its axis alone, and the grid gains
    nodes on the refined axes only."""
    from hjb_jax.models.bspline import Warp, grid_on_axes

    warp = Warp([-1.0, -0.5, -0.6], [1.0, 0.4, 0.6], width=0.3, ratio=(2.5, 1.0, 3.0))
    rng = np.random.default_rng(3)
    x = rng.uniform(-2.0, 2.0, (30, 3))
    np.testing.assert_allclose(np.asarray(warp(x)[0]), _psi_quadrature(warp, x), atol=1e-6)
    np.testing.assert_allclose(np.asarray(warp(x)[0][:, 1]), x[:, 1], atol=1e-6)  # ratio 1: the identity
    for k, r in ((0, 2.5), (2, 3.0)):
        one = Warp([warp.lo[k]], [warp.hi[k]], width=0.3, ratio=r)
        np.testing.assert_allclose(np.asarray(warp(x)[0][:, k]), np.asarray(one(x[:, k:k + 1])[0][:, 0]), atol=1e-6)
    bounds, h = [(-2.0, 2.0)] * 3, [0.4] * 3
    plain = grid_on_axes(bounds, h, (False,) * 3, degree=2)[2]
    refined = grid_on_axes(bounds, h, (False,) * 3, warp, degree=2)[2]
    assert refined[1] == plain[1] and refined[0] > plain[0] and refined[2] > plain[2]
    assert Warp([0.0, 0.0], [1.0, 1.0], ratio=(2.0, 2.0)).ratio == (2.0, 2.0)
    with pytest.raises(ValueError, match="one per axis"):
        Warp([0.0, 0.0], [1.0, 1.0], ratio=(2.0, 2.0, 2.0))
    with pytest.raises(ValueError, match="ratio >= 1"):
        Warp([0.0, 0.0], [1.0, 1.0], ratio=(2.0, 0.5))


def test_speed_refinement_warps_the_velocity_axes_and_round_trips():
    """model.speed_refine (the double integrator's config): its velocity axes refined on
    |w| <= model.speed_refine_halfwidth, its positions by model.refine; the warp survives the
    primitive file; robots without velocity axes and bad values are refused by name."""
    from hjb_jax.cli.train import train_config
    from hjb_jax.config import ConfigError, build_model, validate
    from hjb_jax.primitive.core import _skeleton, model_spec

    cfg, _ = train_config(["robot=double_integrator", "model.speed_refine=3", "model.speed_refine_halfwidth=0.5"])
    m = build_model(validate(cfg))
    assert m.warp.ratio == (2.0, 2.0, 3.0, 3.0) and m.warp.lo[2:] == (-0.5, -0.5) and m.warp.hi[2:] == (0.5, 0.5)
    assert _skeleton(model_spec(m)).warp == m.warp
    cfg.model.refine = 1.0  # velocity only: the positions keep the plain grid
    m1 = build_model(validate(cfg))
    x = jnp.asarray([[1.3, -0.7, 0.2, -1.1]])
    np.testing.assert_allclose(np.asarray(m1.warp(x)[0][:, :2]), np.asarray(x[:, :2]), atol=1e-6)
    cfg.model.speed_refine = 1.0
    assert build_model(validate(cfg)).warp is None
    for over, msg in ((["robot=unicycle", "model.speed_refine=2"], "relative-velocity axes: robot=unicycle"),
                      (["model.speed_refine=2"], "relative-velocity axes: robot=single_integrator"),
                      (["robot=double_integrator", "model.speed_refine=0.5"], "model.speed_refine must be >= 1"),
                      (["robot=double_integrator", "model.speed_refine=2", "model.speed_refine_halfwidth=1.5"],
                       "speed_refine_halfwidth must lie")):
        bad, _ = train_config(over)
        with pytest.raises(ConfigError, match=msg):
            validate(bad)


def test_warp_round_trips_and_bad_warps_are_refused(tmp_path):
    from hjb_jax.config import ConfigError, TrainConfig, build_model, validate
    from hjb_jax.models.bspline import Warp
    from hjb_jax.primitive.core import _skeleton, model_spec

    cfg = TrainConfig()
    cfg.model.type, cfg.model.knot_spacing, cfg.model.refine = "bspline", 0.5, 2.0
    m = build_model(validate(cfg))
    assert m.warp is not None and m.warp.ratio == 2.0
    assert m.warp.lo[0] == pytest.approx(-2.0 - cfg.model.refine_margin, abs=1e-3)  # the 4x2 box, grown
    spec = model_spec(m)
    assert _skeleton(spec).warp == m.warp and _skeleton(spec).shape == m.shape
    spec.pop("warp")  # a primitive written before the warp existed loads on the plain grid
    assert _skeleton(spec).warp is None
    with pytest.raises(ValueError, match="ratio"):
        Warp([0.0], [1.0], ratio=0.5)
    with pytest.raises(ValueError, match="below"):
        Warp([1.0], [0.0])
    cfg.model.refine = 0.5
    with pytest.raises(ConfigError, match="model.refine"):
        validate(cfg)


@pytest.mark.slow
@pytest.mark.parametrize("case,over,bar,deficit", [
    ("rectangle", ["element=rectangle", "discount=0.1"], 0.03, None),
    ("car", ["element=car", "discount=0"], 0.04, 0.05),
])
def test_seed_sweep_meets_the_issue_bars(tmp_path, case, over, bar, deficit):
    """model=bspline at its shipped budget, seeds 0-9 (issue 14): V rel. RMSE below the bar on every
    seed, mean policy cosine >= 0.99, and near the element (``0 < d <= 1``) band RMSE <= 0.03 and the
    ``V = 0.3`` level set within 0.05 of the exact one on every seed; for the car the largest deficit
    <= 5% of max V. Measured (2-core CPU, refined grid, ``env.explore=u_star``): see the README's
    B-spline table (rectangle worst 0.010, car worst 0.013 at margin 1.5)."""
    from hjb_jax.cli.train import train_config
    from hjb_jax.runs.pipeline import run

    rows = []
    for seed in range(10):
        cfg, d = train_config(["model=bspline", f"seed={seed}", "progress=false", "figures=false",
                               "trainer.posterior.enabled=false"] + over)
        rows.append(run(cfg, tmp_path / f"{case}-{seed}", resolved=d))
    rmse = [r["value_rel_rmse"] for r in rows]
    assert max(rmse) <= bar, rmse
    assert np.mean([r["policy_cosine"] for r in rows]) >= 0.99
    assert max(r["band_value_rmse"] for r in rows) <= 0.03
    assert max(r["level_set_gap"] for r in rows) <= 0.05
    if deficit is not None:
        assert max(r["value_max_deficit"] for r in rows) <= deficit


def test_working_set_run_records_its_rounds_and_warns_when_capped(tmp_path):
    """Constraint generation through the CLI's config: a working set too small for one round to
    hold every binding row leaves rows violated; the run warns and records it (qp_converged 0,
    qp_rounds 1, qp_primal > 0) instead of passing the relaxed solution off as the fit."""
    from hjb_jax.cli.train import train_config
    from hjb_jax.runs.pipeline import run

    cfg, d = train_config(["model=bspline", "trainer=default", "model.knot_spacing=0.5", "model.refine=1",
                           "trainer.subsolution.working_set=3000", "trainer.subsolution.working_rounds=1",
                           "progress=false", "trainer.posterior.enabled=false", "figures=false"])
    with pytest.warns(UserWarning, match="stopped short"):
        m = run(cfg, tmp_path, resolved=d)
    assert m["qp_rounds"] == 1.0 and m["qp_converged"] == 0.0 and m["qp_primal"] > 1e-5, m
