"""hjb_jax.qcqp.exact (Eq. (12) of MATH.md) against an independent float64 reference.

The reference below is written for this test only and shares no code with
hjb_jax.qcqp.exact. Where the library picks the nearest feasible candidate, the
reference *certifies* optimality: a point is accepted only if it satisfies the
KKT conditions (primal feasibility and non-negative multipliers, solved for
explicitly), in float64. The least-violation value is certified the same way,
on the LP-with-ball problem min t s.t. a_i u - b_i <= t, |u| <= R. The
reference itself is checked against scipy's SLSQP.
"""

from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from piqp_reference import polygon_rows, solve_piqp
from scipy.optimize import minimize

from hjb_jax.qcqp import QPSolution, solve

# ----------------------------------------------------------------------------
# Independent reference, float64 NumPy, vectorised over N instances of equal M.
# ----------------------------------------------------------------------------

KKT_TOL = 1e-9


def ref_rows(G, h):
    """Unit rows; zero rows (all |G_ij| < 1e-30) become far-away inactive rows.

    G (N, M, 2), h (N, M) -> a (N, M, 2), b (N, M), zero (N, M).
    """
    norm = np.sqrt(np.sum(G * G, axis=-1))
    zero = np.max(np.abs(G), axis=-1, initial=0.0) < 1e-30
    safe = np.where(zero, 1.0, norm)
    a = np.where(zero[..., None], np.array([1.0, 0.0]), G / safe[..., None])
    b = np.where(zero, 1e6, h / safe)
    return a, b, zero


def _rows_max(u, a, b):
    """max_i (a_i u - b_i); u (N, K, 2), a (N, M, 2), b (N, M) -> (N, K)."""
    v = np.einsum("nkc,nmc->nkm", u, a) - b[:, None, :]
    return np.max(v, axis=-1, initial=-np.inf)


def _pick(cands, scores):
    """Per instance the certified candidate of smallest score (inf: none)."""
    u = np.concatenate([c for c, _ in cands], axis=1)
    s = np.concatenate(scores, axis=1)
    k = np.argmin(s, axis=1)
    n = np.arange(u.shape[0])
    return u[n, k], s[n, k]


def ref_qp(r, a, b, R):
    """KKT-certified solution of min |u - r|^2, a u <= b, |u| <= R.

    r (N, 2), a (N, M, 2), b (N, M), R (N,) -> u (N, 2), ok (N,) (a certified
    KKT point exists, i.e. the problem is feasible and non-degenerate).
    The stationarity condition is r - u = sum_i nu_i a_i + mu u.
    """
    N, M = b.shape
    scale = R + np.linalg.norm(r, axis=1)
    tp = KKT_TOL * scale[:, None]
    cands, scores = [], []

    def add(u, kkt):
        kkt = kkt & (_rows_max(u, a, b) <= tp) & (np.sum(u * u, -1) <= (R * R)[:, None] * (1 + 1e-12))
        cands.append((u, kkt))
        scores.append(np.where(kkt, np.sum((u - r[:, None]) ** 2, -1), np.inf))

    nr = np.linalg.norm(r, axis=1)
    add(r[:, None], np.ones((N, 1), bool))
    add((R / np.maximum(nr, 1e-300))[:, None, None] * r[:, None], (nr >= R)[:, None])
    if M:
        nu = np.einsum("nmc,nc->nm", a, r) - b
        add(r[:, None] - nu[..., None] * a, nu >= -tp)
        t = np.stack([-a[..., 1], a[..., 0]], -1)
        L = np.sqrt(np.maximum(R[:, None] ** 2 - b * b, 0.0))
        for sgn in (1.0, -1.0):
            u = b[..., None] * a + sgn * L[..., None] * t
            # Solve [a u] [nu mu]^T = r - u by Cramer's rule.
            w = r[:, None] - u
            det = a[..., 0] * u[..., 1] - a[..., 1] * u[..., 0]
            good = (np.abs(det) > 1e-9 * R[:, None] ** 1) & (b * b <= R[:, None] ** 2)
            det = np.where(good, det, 1.0)
            nu_ = (w[..., 0] * u[..., 1] - w[..., 1] * u[..., 0]) / det
            mu_ = (a[..., 0] * w[..., 1] - a[..., 1] * w[..., 0]) / det
            add(u, good & (nu_ >= -tp) & (mu_ >= -KKT_TOL))
    if M >= 2:
        pairs = np.array(list(itertools.combinations(range(M), 2)))
        A = np.stack([a[:, pairs[:, 0]], a[:, pairs[:, 1]]], axis=-2)  # (N, P, 2, 2) rows
        cond = np.abs(np.linalg.det(A)) > 1e-10
        A_safe = np.where(cond[..., None, None], A, np.eye(2))
        rhs = np.stack([b[:, pairs[:, 0]], b[:, pairs[:, 1]]], -1)
        u = np.linalg.solve(A_safe, rhs[..., None])[..., 0]
        nu = np.linalg.solve(np.swapaxes(A_safe, -1, -2), (r[:, None] - u)[..., None])[..., 0]
        add(u, cond & np.all(nu >= -tp[..., None], -1))
    u, s = _pick(cands, scores)
    return u, np.isfinite(s)


def ref_least_violation(a, b, R):
    """KKT-certified min over |u| <= R of t(u) = max_i (a_i u - b_i).

    a (N, M, 2), b (N, M), R (N,), M >= 1 -> t (N,), u (N, 2), ok (N,).
    Stationarity: sum lam_i a_i + 2 kappa u = 0, sum lam_i = 1, lam, kappa >= 0.
    Any certified point is optimal (the problem is convex), so the interior
    triples are only tried where no point on the circle was certified.
    """
    N, M = b.shape

    def certified(cands, a, b, R):
        us, ts = [], []
        for u, t, kkt in cands:
            kkt = kkt & (_rows_max(u, a, b) <= t + KKT_TOL * R[:, None])
            kkt = kkt & (np.sum(u * u, -1) <= (R * R)[:, None] * (1 + 1e-12))
            us.append((u, kkt))
            ts.append(np.where(kkt, t, np.inf))
        return _pick(us, ts)

    # One row active on the circle: u = -R a_i, kappa = 1 / (2R).
    cands = [(-R[:, None, None] * a, -R[:, None] - b, np.ones((N, M), bool))]
    if M >= 2:
        pairs = np.array(list(itertools.combinations(range(M), 2)))
        ai, aj = a[:, pairs[:, 0]], a[:, pairs[:, 1]]
        bi, bj = b[:, pairs[:, 0]], b[:, pairs[:, 1]]
        d = ai - aj
        nd = np.linalg.norm(d, axis=-1)
        c = (bi - bj) / np.maximum(nd, 1e-300)
        hit = (nd > 1e-12) & (np.abs(c) <= R[:, None])
        n = d / np.maximum(nd, 1e-300)[..., None]
        half = np.sqrt(np.maximum(R[:, None] ** 2 - c * c, 0.0))
        for sgn in (1.0, -1.0):
            u = c[..., None] * n + sgn * half[..., None] * np.stack([-n[..., 1], n[..., 0]], -1)
            # lam_i d + 2 kappa u = -a_j.
            Mx = np.stack([d, 2 * u], axis=-1)
            good = hit & (np.abs(np.linalg.det(Mx)) > 1e-12)
            Mx = np.where(good[..., None, None], Mx, np.eye(2))
            sol = np.linalg.solve(Mx, -aj[..., None])[..., 0]
            lam, kap = sol[..., 0], sol[..., 1]
            t = np.einsum("npc,npc->np", ai, u) - bi
            cands.append((u, t, good & (lam >= -1e-12) & (lam <= 1 + 1e-12) & (kap >= -1e-12)))
    u, t = certified(cands, a, b, R)
    need = np.flatnonzero(~np.isfinite(t))
    if M >= 3 and need.size:
        tri = np.array(list(itertools.combinations(range(M), 3)))
        A3, B3 = a[need][:, tri], b[need][:, tri]  # (n, T, 3, 2), (n, T, 3)
        # Barycentric lam: [a_i a_j a_k; 1 1 1] lam = [0 0 1].
        S = np.concatenate([np.swapaxes(A3, -1, -2), np.ones(A3.shape[:2] + (1, 3))], axis=-2)
        good = np.abs(np.linalg.det(S)) > 1e-10
        S = np.where(good[..., None, None], S, np.eye(3))
        e3 = np.broadcast_to(np.array([0.0, 0.0, 1.0]), S.shape[:-1])[..., None]
        lam = np.linalg.solve(S, e3)[..., 0]
        # Primal vertex: a_p u - t = b_p for p in the triple.
        K = np.concatenate([A3, -np.ones(A3.shape[:-1] + (1,))], axis=-1)
        K = np.where(good[..., None, None], K, np.eye(3))
        z = np.linalg.solve(K, B3[..., None])[..., 0]
        tri_cands = [(z[..., :2], z[..., 2], good & np.all(lam >= -1e-12, -1))]
        u[need], t[need] = certified(tri_cands, a[need], b[need], R[need])
    return t, u, np.isfinite(t)


def make_instances(rng, N, M):
    """Random float32 instances of Eq. (12), with the awkward rows mixed in.

    Returns float64 arrays holding float32-representable values:
    r (N, 2), G (N, M, 2), h (N, M), R (N,).
    """
    R = np.exp(rng.uniform(np.log(0.3), np.log(3.0), N))
    ang = rng.uniform(0, 2 * np.pi, N)
    r = (R * rng.uniform(0, 3, N))[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    th = rng.uniform(0, 2 * np.pi, (N, M))
    a = np.stack([np.cos(th), np.sin(th)], -1)
    b = R[:, None] * rng.uniform(-0.35, 1.2, (N, M))
    # Rows through the neighbourhood of r make the constraints bind often.
    near = rng.random((N, M)) < 0.4
    b = np.where(near, np.einsum("nmc,nc->nm", a, r) * rng.uniform(0.3, 0.95, (N, M)), b)
    s = 10.0 ** rng.uniform(-2, 2, (N, M))
    s = np.where(rng.random((N, M)) < 0.1, 1e4, s)
    G, h = a * s[..., None], b * s
    if M >= 2:  # duplicates of an earlier row, differently scaled
        dup = rng.random((N, M)) < 0.1
        dup[:, 0] = False
        src = rng.integers(0, np.arange(1, M + 1), (N, M))
        c = 10.0 ** rng.uniform(-4, 4, (N, M))
        n_idx = np.arange(N)[:, None]
        G = np.where(dup[..., None], G[n_idx, src] * c[..., None], G)
        h = np.where(dup, h[n_idx, src] * c, h)
    zero = rng.random((N, M)) < 0.04
    G = np.where(zero[..., None], 0.0, G)
    h = np.where(zero, rng.choice([1.0, 0.3, -0.5], (N, M), p=[0.6, 0.3, 0.1]), h)
    if M >= 1:  # padding rows 0 u <= 1 at the end of some instances
        pad = (rng.random(N) < 0.15)[:, None] & (np.arange(M) >= M - rng.integers(1, M + 1, N)[:, None])
        G = np.where(pad[..., None], 0.0, G)
        h = np.where(pad, 1.0, h)
    f32 = np.float32
    return (x.astype(f32).astype(np.float64) for x in (r, G, h, R))


def reference(r, G, h, R):
    """Reference answer: dict with u, feasible, margin, v_star (+ certificates)."""
    a, b, zero = ref_rows(G, h)
    N, M = h.shape
    u, qp_ok = ref_qp(r, a, b, R)
    if M:
        v, _, lv_ok = ref_least_violation(a, b, R)
    else:
        v, lv_ok = np.full(N, -np.inf), np.ones(N, bool)
    h_zero_min = np.min(np.where(zero, h, np.inf), axis=1, initial=np.inf)
    zero_ok = h_zero_min >= 0
    feasible = zero_ok & (v <= 0)
    margin = np.where(zero_ok, np.abs(v), np.maximum(-h_zero_min, np.abs(np.minimum(v, 0))))
    return {
        "u": u,
        "qp_ok": qp_ok,
        "v": v,
        "lv_ok": lv_ok,
        "feasible": feasible,
        "margin": margin,
        "zero": zero,
    }


@functools.cache
def batched():
    return jax.jit(jax.vmap(solve))


@functools.cache
def single():
    return jax.jit(solve)


def run_jax(r, G, h, R, dtype=jnp.float32):
    out = batched()(*(jnp.asarray(x, dtype) for x in (r, G, h, R)))
    return jax.tree.map(np.asarray, out)


# ----------------------------------------------------------------------------
# The reference is right.
# ----------------------------------------------------------------------------


def _slsqp(r, G, h, R):
    cons = [{"type": "ineq", "fun": lambda u: h - G @ u, "jac": lambda u: -G}]
    cons.append({"type": "ineq", "fun": lambda u: R * R - u @ u, "jac": lambda u: -2 * u})
    best = None
    for x0 in (np.zeros(len(r)), 0.5 * r / max(1.0, np.linalg.norm(r) / R)):
        res = minimize(
            lambda u: np.sum((u - r) ** 2),
            x0,
            jac=lambda u: 2 * (u - r),
            constraints=cons,
            method="SLSQP",
            options={"ftol": 1e-14, "maxiter": 500},
        )
        viol = max(np.max(G @ res.x - h, initial=-np.inf), res.x @ res.x - R * R)
        if viol <= 1e-8 and (best is None or res.fun < best.fun):
            best = res
    return best


def test_reference_agrees_with_slsqp():
    rng = np.random.default_rng(7)
    checked = 0
    for M in (1, 3, 6):
        r, G, h, R = make_instances(rng, 60, M)
        ref = reference(r, G, h, R)
        for n in np.flatnonzero(ref["qp_ok"] & (ref["margin"] > 1e-3)):
            keep = ~ref["zero"][n]
            res = _slsqp(r[n], G[n][keep], h[n][keep], R[n])
            assert res is not None
            assert np.linalg.norm(res.x - ref["u"][n]) <= 1e-5 * max(1.0, np.linalg.norm(r[n]))
            checked += 1
    assert checked >= 60


# ----------------------------------------------------------------------------
# Exactness on 10,000+ random float32 instances.
# ----------------------------------------------------------------------------


def pad_rows(rng, G, h, M):
    """Pad (N, k, 2) rows to M with rows 0 u <= 1 at random positions."""
    N, k = h.shape
    G = np.concatenate([G, np.zeros((N, M - k, 2))], axis=1)
    h = np.concatenate([h, np.ones((N, M - k))], axis=1)
    perm = np.argsort(rng.random((N, M)), axis=1)
    return np.take_along_axis(G, perm[..., None], 1), np.take_along_axis(h, perm, 1)


@pytest.fixture(scope="module")
def random_results():
    """10,400 instances with 0 to 12 rows. To bound compile time the shapes are
    M = 0, 1, 2 and 12; the M = 12 batch holds instances with 3 to 12 real
    rows, padded with 0 u <= 1 rows at random positions, and 10% of them have
    |u_ref| between 10 and 1000 u_max."""
    rng = np.random.default_rng(2024)
    rows = []
    for M in (0, 1, 2):
        r, G, h, R = make_instances(rng, 800, M)
        rows.append((M, (r, G, h, R), reference(r, G, h, R), run_jax(r, G, h, R)))
    parts = []
    for k in range(3, 13):
        r, G, h, R = make_instances(rng, 800, k)
        far = rng.random(800) < 0.1  # |u_ref| up to 1e3 u_max
        r = np.where(far[:, None], r * 10.0 ** rng.uniform(1, 3, (800, 1)), r)
        parts.append((r.astype(np.float32).astype(np.float64), *pad_rows(rng, G, h, 12), R))
    r, G, h, R = (np.concatenate(x) for x in zip(*parts))
    rows.append((12, (r, G, h, R), reference(r, G, h, R), run_jax(r, G, h, R)))
    return rows


def test_exact_m2_random(random_results):
    n_total = n_feas = n_infeas = n_flag = 0
    worst_u = worst_v = 0.0
    for M, (r, G, h, R), ref, sol in random_results:
        n_total += len(R)
        scale = np.maximum(1.0, np.linalg.norm(r, axis=1))
        assert np.all(np.isfinite(sol.u)) and np.all(np.isfinite(sol.violation))
        assert np.all(np.linalg.norm(sol.u, axis=1) <= R * (1 + 1e-5))
        clear = ref["margin"] > 1e-4
        assert ref["lv_ok"][clear].all()
        wrong = clear & (sol.feasible != ref["feasible"])
        assert not wrong.any(), f"M={M}: feasibility flag wrong on {np.flatnonzero(wrong)}"
        n_flag += clear.sum()
        # Feasible: the solution itself.
        f = ref["feasible"] & ref["qp_ok"]
        err = np.linalg.norm(sol.u - ref["u"], axis=1) / scale
        assert np.all(err[f] <= 1e-4), f"M={M}: max err {err[f].max()} at {np.flatnonzero(err > 1e-4)}"
        worst_u = max(worst_u, err[f].max(initial=0))
        n_feas += f.sum()
        # Infeasible (non-zero rows): the least violation is attained.
        inf = ~(ref["v"] <= 0) & ref["lv_ok"]
        if inf.any():
            a, b, _ = ref_rows(G, h)
            v_jax = np.max(np.einsum("nmc,nc->nm", a, sol.u) - b, axis=1)
            dv = (v_jax - ref["v"])[inf] / R[inf]
            assert np.all(dv <= 1e-4) and np.all(dv >= -1e-6), f"M={M}: {dv.min()} {dv.max()}"
            worst_v = max(worst_v, np.abs(dv).max())
            n_infeas += inf.sum()
    print(
        f"\n{n_total} instances: {n_feas} feasible, max |u - u*| / max(1,|r|) = {worst_u:.2e};"
        f" {n_infeas} infeasible, max |v - v*| / R = {worst_v:.2e}; flags checked on {n_flag}"
    )
    assert n_total >= 10_000 and n_feas >= 4000 and n_infeas >= 1500


# ----------------------------------------------------------------------------
# Awkward rows.
# ----------------------------------------------------------------------------


def _solve32(r, G, h, R):
    args = (r, np.reshape(G, (-1, len(r))), h, R)
    return single()(*(jnp.asarray(x, jnp.float32) for x in args))


def test_empty_constraints_project_onto_ball():
    for r in ([3.0, 4.0], [0.1, -0.2]):
        s = _solve32(r, np.zeros((0, 2)), np.zeros(0), 1.0)
        expect = np.array(r) / max(1.0, np.linalg.norm(r))
        np.testing.assert_allclose(s.u, expect, atol=1e-6)
        assert s.feasible and s.violation == 0 and s.active.shape == (0,)


def test_zero_duplicate_padding_and_scaled_rows():
    G = np.array([[1.0, 0.2], [-0.3, 1.0], [0.5, -1.0], [-1.0, -0.4]])
    h = np.array([0.3, 0.4, 0.5, 0.2])
    r, R = np.array([1.5, 1.0]), 1.0
    u_star, ok = ref_qp(r[None], *ref_rows(G[None], h[None])[:2], np.array([R]))
    assert ok[0]
    k = np.array([1e4, 1.0, 1e-4, 1.0])
    variants = {
        "plain": (G, h),
        "scaled 1e4 vs 1": (G * k[:, None], h * k),
        "duplicates": (np.vstack([G, 7 * G[:2]]), np.concatenate([h, 7 * h[:2]])),
        "padding": (np.vstack([G[:2], np.zeros((2, 2)), G[2:]]), np.r_[h[:2], np.ones(2), h[2:]]),
        "zero row h=0": (np.vstack([np.zeros((1, 2)), G, 1e-3 * G[3]]), np.r_[0.0, h, 1e-3 * h[3]]),
    }
    for name, (Gv, hv) in variants.items():
        s = _solve32(r, Gv, hv, R)
        assert s.feasible and np.isfinite(s.violation), name
        np.testing.assert_allclose(s.u, u_star[0], atol=2e-6, err_msg=name)
    # An infeasible zero row cannot be fixed: same u, flagged, violation -h.
    bad = _solve32(r, np.vstack([G, np.zeros((2, 2))]), np.r_[h, -0.25, 1.0], R)
    np.testing.assert_allclose(bad.u, u_star[0], atol=2e-6)
    assert not bad.feasible and abs(bad.violation - 0.25) < 1e-6


def test_extreme_inputs_stay_finite_and_in_the_ball():
    f32 = np.finfo(np.float32)
    cases = [  # (u_ref, G, h, u_max), all with M = 3 (shared compile)
        ([1.0, 2.0], [[1, 0], [0, 1], [0, 0]], [np.inf, 0.3, 1], 1.0),
        ([1.0, 2.0], [[1, 0], [0, 1], [0, 0]], [-np.inf, 0.3, 1], 1.0),
        ([1.0, 2.0], [[1e30, 1e30], [0, 1], [1e-30, 0]], [1e29, 0.3, -1], 1.0),
        ([1e20, 2.0], [[1, 0], [0, 1], [1, 1]], [0.5, 0.3, 5.0], 1.0),
        ([1.0, 2.0], [[1, 0], [0, 1], [1, 1]], [0.5, -0.3, 5.0], 0.0),
        ([f32.max, -f32.max], [[1, 0], [-1, 0], [0, 1]], [-0.5, -0.5, 0.0], 2.0),
    ]
    for r, G, h, R in cases:
        s = _solve32(r, np.array(G, float), np.array(h, float), R)
        assert np.all(np.isfinite(s.u)) and not np.isnan(s.violation), (r, G, h)
        assert np.linalg.norm(s.u) <= R * (1 + 1e-5)


def test_infeasible_slab_returns_closest_least_violating_input():
    # x >= 0.5 and x <= -0.5: the least max violation is 0.5, attained on the
    # segment x = 0, |y| <= R; the closest point of it to r is (0, clip(r_y)).
    G = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, 2.0]])
    h = np.array([-0.5, -0.5, 10.0])
    for r, expect in (([2.0, 0.3], [0.0, 0.3]), ([-1.0, 5.0], [0.0, 1.0])):
        s = _solve32(r, G, h, 1.0)
        assert not s.feasible
        assert abs(s.violation - 0.5) < 1e-4
        np.testing.assert_allclose(s.u, expect, atol=1e-5)
    # A triangle with no interior point: value from the reference.
    G = np.array([[1.0, 0.0], [-0.5, 0.866], [-0.5, -0.866]])
    h = np.array([-0.2, -0.2, -0.2])
    s = _solve32([0.3, 0.1], G, h, 2.0)
    t, _, ok = ref_least_violation(*ref_rows(G[None], h[None])[:2], np.array([2.0]))
    assert ok[0] and not s.feasible
    assert abs(s.violation - t[0]) < 1e-5 and abs(t[0] - 0.2) < 1e-3


def test_only_planar_inputs():
    """m != 2 is refused at trace time with a message naming the shape."""
    for m in (1, 3):
        with pytest.raises(ValueError, match=r"m = 2"):
            solve(np.zeros(m), np.ones((2, m)), np.ones(2), 1.0)
    with pytest.raises(ValueError, match="do not match"):
        solve(np.zeros(2), np.ones((2, 3)), np.ones(2), 1.0)


# ----------------------------------------------------------------------------
# Transformations: jit does not recompile, vmap equals a loop.
# ----------------------------------------------------------------------------


def test_jit_does_not_recompile():
    traces = []

    @jax.jit
    def f(r, G, h, R):
        traces.append(1)
        return solve(r, G, h, R)

    rng = np.random.default_rng(0)
    for _ in range(3):
        args = rng.normal(size=2), rng.normal(size=(5, 2)), rng.uniform(size=5), rng.uniform(0.5, 2)
        jax.block_until_ready(f(*(jnp.asarray(x, jnp.float32) for x in args)))
    assert len(traces) == 1


def test_vmap_equals_loop():
    rng = np.random.default_rng(1)
    N, M = 16, 4
    r, G = rng.normal(size=(N, 2)), rng.normal(size=(N, M, 2))
    h, R = rng.uniform(-0.3, 1, (N, M)), rng.uniform(0.5, 2, N)
    r, G, h, R = (jnp.asarray(x, jnp.float32) for x in (r, G, h, R))
    out = batched()(r, G, h, R)
    assert 0 < out.feasible.sum() < N  # both branches are exercised
    for n in range(N):
        s = single()(r[n], G[n], h[n], R[n])
        for name in QPSolution._fields:
            np.testing.assert_allclose(np.asarray(getattr(out, name)[n]), np.asarray(getattr(s, name)), atol=1e-6)


def test_float64_agrees_with_float32(random_results):
    _, (r, G, h, R), ref, sol32 = random_results[-1]
    with jax.enable_x64(True):
        sol64 = run_jax(r, G, h, R, jnp.float64)
    assert sol64.u.dtype == np.float64
    f = ref["feasible"] & ref["qp_ok"]
    err64 = np.linalg.norm(sol64.u - ref["u"], axis=1)[f]
    err32 = np.linalg.norm(sol64.u - sol32.u, axis=1)[f]
    scale = np.maximum(1.0, np.linalg.norm(r[f], axis=1))
    assert np.max(err64 / scale) <= 1e-7 and np.median(err64) <= 1e-12
    assert np.max(err32 / scale) <= 1e-4


# ----------------------------------------------------------------------------
# PIQP backend: the polygon error bound.
# ----------------------------------------------------------------------------


def test_piqp_backend_within_polygon_error():
    """D = P ∩ polygon ⊆ C = P ∩ ball. If p ∈ C with |p| < R, every c in C is
    within delta = d0 (R + |p|) / (R - |p|) of D, d0 = R (1 - cos(pi/n)); then
    |proj_C r - proj_D r| <= sqrt(2 delta dist(r, C) + delta^2). If proj_C r
    already lies in D (inside the inradius), the two projections coincide."""
    rng = np.random.default_rng(11)
    n_poly = 64
    checked = inside = 0
    for M in (0, 1, 3, 6):
        r, G, h, R = make_instances(rng, 40, M)
        ref = reference(r, G, h, R)
        a, b, _ = ref_rows(G, h)
        p, p_ok = ref_qp(np.zeros_like(r), a, b, R)  # the point of C nearest 0
        for n in np.flatnonzero(ref["feasible"] & ref["qp_ok"] & p_ok):
            pn = np.linalg.norm(p[n])
            if pn > 0.9 * R[n]:
                continue
            s = solve_piqp(r[n], G[n], h[n], R[n], n_poly=n_poly)
            u = ref["u"][n]
            d0 = R[n] * (1 - np.cos(np.pi / n_poly))
            delta = d0 * (R[n] + pn) / (R[n] - pn)
            bound = np.sqrt(2 * delta * np.linalg.norm(r[n] - u) + delta**2)
            err = np.linalg.norm(s.u - u)
            assert s.feasible and err <= bound + 1e-6, (n, err, bound)
            if np.linalg.norm(u) <= R[n] * np.cos(np.pi / n_poly) - 1e-6:
                assert err <= 1e-6 * max(1.0, np.linalg.norm(r[n]))
                inside += 1
            checked += 1
    print(f"\npiqp: {checked} checked, {inside} inside the inradius")
    assert checked >= 60 and inside >= 20
    # The polygon itself: the rows are the inscribed n-gon's edges.
    Pa, Pb = polygon_rows(2.0, 8)
    verts = 2.0 * np.stack([np.cos(np.arange(8) * np.pi / 4), np.sin(np.arange(8) * np.pi / 4)], 1)
    assert np.allclose(np.max(verts @ Pa.T - Pb, axis=1), 0.0)


def test_piqp_infeasible():
    G = np.array([[-1.0, 0.0], [1.0, 0.0]])
    s = solve_piqp([2.0, 0.3], G, [-0.5, -0.5], 1.0)
    assert not s.feasible and abs(s.violation - 0.5) < 1e-5
    np.testing.assert_allclose(s.u, [0.0, 0.3], atol=1e-4)
