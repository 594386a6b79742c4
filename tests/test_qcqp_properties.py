"""Property tests (hypothesis) for ``hjb_jax.qcqp.exact.solve``, Eq. (12) of MATH.md.

Every example is padded to ``M_MAX`` rows with zero rows ``0 u <= 1`` (which hold
for every ``u``), so the jitted solver compiles once for the whole file.

The optimality reference is PIQP (an interior-point QP solver, a code path that
shares nothing with ``solve``'s candidate enumeration), used twice to sandwich the
exact optimum of the ball problem:

* ball replaced by the *inscribed* regular n-gon (inside the ball): a feasible
  point of Eq. (12), so its objective is an upper bound on the optimum;
* ball replaced by the *circumscribed* n-gon (contains the ball): a relaxation, so
  its objective is a lower bound, and if it is infeasible, so is Eq. (12).

Tolerances (float32 solve, float64 reference): rows hold within ``ROW_TOL u_max``
(the solver promises ``feas_tol u_max`` = 64 eps u_max ~ 7.6e-6 u_max); objectives
within ``OBJ_TOL (u_max + |u_ref|)^2``.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from piqp_reference import solve_piqp

from hjb_jax.qcqp import solve

M_MAX = 20
N_POLY = 512
ROW_TOL = 2e-5
OBJ_TOL = 2e-5
SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow])


@functools.cache
def jsolve():
    return jax.jit(solve)


def pad(G, h, M=M_MAX):
    G, h = np.asarray(G, float).reshape(-1, 2), np.asarray(h, float).reshape(-1)
    k = M - G.shape[0]
    return np.vstack([G, np.zeros((k, 2))]), np.concatenate([h, np.ones(k)])


def run(r, G, h, R):
    G, h = pad(G, h)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    s = jsolve()(f32(r), f32(G), f32(h), f32(R))
    return jax.tree.map(np.asarray, s)


def unit_rows(G, h):
    n = np.linalg.norm(G, axis=1)
    return G / n[:, None], h / n


# ----------------------------------------------------------------------------- strategies
finite = dict(allow_nan=False, allow_infinity=False)


@st.composite
def problems(draw, M_lo=0, M_hi=M_MAX):
    """Rows a_i . u <= b_i with unit a_i at a random angle, offsets b_i in [-1.2, 1.5] u_max,
    each row scaled by 10^k, k in [-6, 6] (the solver normalises rows); a target anywhere
    up to 10 u_max; u_max in [1e-2, 1e2]. Some rows are repeated (parallel duplicates)."""
    R = draw(st.floats(1e-2, 1e2, **finite))
    M = draw(st.integers(M_lo, M_hi))
    th = np.array(draw(st.lists(st.floats(0, 2 * math.pi, **finite), min_size=M, max_size=M)))
    b = R * np.array(draw(st.lists(st.floats(-1.2, 1.5, **finite), min_size=M, max_size=M)))
    k = np.array(draw(st.lists(st.integers(-6, 6), min_size=M, max_size=M)), float)
    G = np.stack([np.cos(th), np.sin(th)], 1) * 10.0 ** k[:, None]
    h = b * 10.0**k
    if M >= 2 and draw(st.booleans()):  # a parallel copy of row 0, shifted
        G[1], h[1] = 3.0 * G[0], 3.0 * h[0] + R * draw(st.floats(-0.5, 0.5, **finite))
    rho = draw(st.floats(0, 10, **finite)) * R
    phi = draw(st.floats(0, 2 * math.pi, **finite))
    return np.array([rho * math.cos(phi), rho * math.sin(phi)]), G, h, R


def piqp_sandwich(r, G, h, R):
    """(lower, upper) bounds on the optimal |u - r|^2 of Eq. (12); upper is None when the
    inscribed polygon leaves no feasible point, lower is None when even the
    circumscribed polygon does (then Eq. (12) is infeasible)."""
    c = math.cos(math.pi / N_POLY)
    inner = solve_piqp(r, G, h, R, n_poly=N_POLY)
    outer = solve_piqp(r, G, h, R / c, n_poly=N_POLY)
    strict = 1e-8 * R  # PIQP's own flag allows 1e-6 (R + |r|); keep only clear cases
    up = float(np.sum((inner.u - r) ** 2)) if inner.converged and inner.violation <= strict else None
    lo = float(np.sum((outer.u - r) ** 2)) if outer.feasible and outer.converged else None
    return lo, up


# ----------------------------------------------------------------------------- properties
@settings(max_examples=60, **SETTINGS)
@given(problems())
def test_feasible_output_satisfies_constraints_and_is_optimal(prob):
    """Flagged feasible => rows hold within ROW_TOL u_max and |u| <= u_max; its objective
    lies between PIQP's relaxed and restricted optima; a relaxation that is infeasible
    forces the flag down; when even the inscribed polygon is feasible the flag is up."""
    r, G, h, R = prob
    s = run(r, G, h, R)
    assert np.all(np.isfinite(s.u)) and np.isfinite(s.violation)
    assert np.linalg.norm(s.u) <= R * (1 + 1e-6)
    a, b = unit_rows(G, h)
    lo, up = piqp_sandwich(r, G, h, R)
    if s.feasible:
        assert np.max(a @ s.u - b, initial=-np.inf) <= ROW_TOL * R
        f = float(np.sum((s.u - r) ** 2))
        tol = OBJ_TOL * (R + np.linalg.norm(r)) ** 2
        assert lo is not None, "solve says feasible, but the relaxation is infeasible"
        assert f >= lo - tol, (f, lo)
        if up is not None:
            assert f <= up + tol, (f, up)
    if up is not None:
        assert s.feasible, "the inscribed polygon has a feasible point, but solve says infeasible"


@settings(max_examples=60, **SETTINGS)
@given(problems(M_hi=M_MAX - 2), st.floats(0.0, 2.0, **finite), st.floats(0, 2 * math.pi, **finite),
       st.booleans())
def test_provably_infeasible_is_flagged_with_the_least_violation(prob, gap, phi, slab):
    """Add rows whose feasible set misses the disc: either one half-plane a.u <= -(1 + gap) R
    (the disc's nearest point violates it by gap R), or an empty slab a.u <= -d, -a.u <= -d
    with d = gap R / 2 + 1e-3 R (every u violates one row by >= d). The flag is down and
    the reported violation is at least that bound (and at most the bound of the lone
    half-plane alone plus what the other rows can add: it stays finite)."""
    r, G, h, R = prob
    a0 = np.array([math.cos(phi), math.sin(phi)])
    if slab:
        d = 0.5 * gap * R + 1e-3 * R
        G2, h2 = np.vstack([G, a0, -a0]), np.concatenate([h, [-d, -d]])
        bound = d
    else:
        G2, h2 = np.vstack([G, 7.0 * a0]), np.concatenate([h, [-7.0 * ((1 + gap) * R + 1e-3 * R)]])
        bound = gap * R + 1e-3 * R
    s = run(r, G2, h2, R)
    assert not s.feasible
    assert np.all(np.isfinite(s.u)) and np.linalg.norm(s.u) <= R * (1 + 1e-6)
    assert s.violation >= bound * (1 - 1e-4) - 1e-6 * R, (s.violation, bound)
    # least-violating: no worse than the PIQP phase-1 optimum (+ tolerance: the polygon's
    # 1e-3-ish slack, and float32 rounding of violations that reach 1e4 u_max)
    ref = solve_piqp(r, G2, h2, R, n_poly=N_POLY)
    assert s.violation <= ref.violation * (1 + 1e-5) + ROW_TOL * R + 1e-3 * R, (s.violation, ref.violation)


# Degenerate entries: zero rows with any sign of h, huge and tiny rows, exact
# duplicates, +-inf and NaN offsets, NaN/inf normals, huge targets.
_entry = st.one_of(st.floats(-1e30, 1e30, **finite), st.sampled_from([0.0, 1e-30, -1e-30, 1e-20, 1e20]),
                   st.floats(-2, 2, **finite))
_odd = st.sampled_from([0.0, np.inf, -np.inf, np.nan, 1e38, -1e38])


@st.composite
def degenerate(draw):
    M = draw(st.integers(1, M_MAX))
    G = np.array(draw(st.lists(st.tuples(_entry, _entry), min_size=M, max_size=M)))
    h = np.array(draw(st.lists(_entry, min_size=M, max_size=M)))
    for _ in range(draw(st.integers(0, 3))):  # odd values at random places
        i = draw(st.integers(0, M - 1))
        where = draw(st.sampled_from(["G0", "G1", "h", "zero", "dup"]))
        if where == "h":
            h[i] = draw(_odd)
        elif where == "zero":
            G[i] = 0.0
        elif where == "dup" and M >= 2:
            G[i], h[i] = G[(i + 1) % M], h[(i + 1) % M]
        elif where in ("G0", "G1"):
            G[i, int(where[1])] = draw(_odd)
    r = np.array(draw(st.tuples(st.one_of(_entry, _odd), st.one_of(_entry, _odd))), float)
    R = draw(st.one_of(st.floats(0, 1e6, **finite), st.sampled_from([0.0, 1e-30, 1.0])))
    return r, G, h, R


@settings(max_examples=120, **SETTINGS)
@given(degenerate())
def test_never_nan_and_flags_bad_input(prob):
    """Whatever the input (m = 2, M = 1..20), no output is NaN, |u| <= u_max, and a row
    with a NaN/inf normal or a NaN offset forces ``feasible`` False, a NaN target
    forces ``converged`` False."""
    r, G, h, R = prob
    with np.errstate(all="ignore"):
        s = run(r, G, h, R)
    for name in ("u", "violation"):
        assert not np.any(np.isnan(getattr(s, name))), (name, s)
    assert np.all(np.isfinite(s.u))
    assert np.linalg.norm(s.u) <= max(R, 0.0) * (1 + 1e-5) + 1e-30
    bad_row = ~np.all(np.isfinite(G), axis=1) | np.isnan(h)
    if bad_row.any():
        assert not s.feasible
    if np.any(np.isnan(r)):
        assert not s.converged
    if s.feasible:  # over the rows that can be checked
        G32, h32 = G.astype(np.float32).astype(float), h.astype(np.float32).astype(float)
        with np.errstate(all="ignore"):
            scale = np.max(np.abs(G32), axis=1)
            nz = scale > 1.1e-19
            a = G32[nz] / scale[nz, None]
            n = np.linalg.norm(a, axis=1)
            res = (a @ s.u - h32[nz] / scale[nz]) / n
        # the documented tolerance feas_tol u_max, doubled for re-evaluation in float64 of the
        # float32 rows
        assert np.all(res[np.isfinite(res)] <= 2 * 64 * np.finfo(np.float32).eps * R + 1e-30), res
