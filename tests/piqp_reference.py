"""An independent solver of Eq. (12) of MATH.md for the tests: PIQP on a polygon.

Used by ``tests/test_qcqp.py`` and ``tests/test_qcqp_properties.py`` (and by
``experiments/bench_qcqp.py``) to check :func:`hjb_jax.qcqp.solve` against an
interior-point QP solver, a code path that shares nothing with its candidate
enumeration. The ball ``|u| <= u_max`` is replaced by a regular polygon, so the
answer is within the polygon's gap of the exact one (see
``test_piqp_backend_within_polygon_error``). NumPy, float64, one problem per
call; not jittable.
"""

from __future__ import annotations

import numpy as np

from hjb_jax.qcqp import QPSolution


def polygon_rows(u_max: float, n_poly: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows (n_poly, 2) and offsets (n_poly,) of the regular n_poly-gon inscribed
    in the circle of radius u_max (vertices on the circle). Its inradius is
    ``u_max cos(pi / n_poly)``."""
    theta = 2 * np.pi * (np.arange(n_poly) + 0.5) / n_poly
    return np.stack([np.cos(theta), np.sin(theta)], 1), np.full(n_poly, u_max * np.cos(np.pi / n_poly))


def _piqp_qp(P, c, Gq, hq, eps):
    """min 1/2 z'Pz + c'z s.t. Gq z <= hq with PIQP's dense solver: (status, z)."""
    import piqp

    solver = piqp.DenseSolver()
    solver.settings.verbose = False
    solver.settings.eps_abs = eps
    solver.settings.eps_rel = eps
    solver.setup(P=np.asfortranarray(P), c=c, G=np.asfortranarray(Gq), h_u=hq)
    status = solver.solve()
    return status, np.array(solver.result.x)


def solve_piqp(u_ref, G, h, u_max, n_poly: int = 64, eps: float = 1e-9) -> QPSolution:
    """Eq. (12) through PIQP's dense solver, with the ball |u| <= u_max replaced
    by the inscribed regular ``n_poly``-gon (see ``polygon_rows``). m = 2 only.

    Same conventions as ``hjb_jax.qcqp.solve`` (normalised rows, zero rows,
    least-violating answer when infeasible, computed here as a phase-1 LP then a
    relaxed QP), in float64 NumPy.

    Args:
        u_ref: (2,). G: (M, 2). h: (M,). u_max: scalar.

    Returns:
        QPSolution of NumPy values (``converged`` is PIQP's status).
    """
    import piqp

    r = np.asarray(u_ref, np.float64)
    G = np.asarray(G, np.float64).reshape(-1, r.size)
    h = np.asarray(h, np.float64).reshape(-1)
    if r.size != 2:
        raise ValueError("solve_piqp handles m == 2 only")
    R = max(float(u_max), 0.0)
    scale = np.max(np.abs(G), axis=1, initial=0.0)
    zero = scale <= np.sqrt(np.finfo(np.float64).tiny)
    s = np.where(zero, 1.0, scale)
    Gs, hs = G / s[:, None], h / s
    n = np.where(zero, 1.0, np.linalg.norm(Gs, axis=1))
    a, b = Gs / n[:, None], hs / n
    Pa, Pb = polygon_rows(R, n_poly)
    an, bn = a[~zero], b[~zero]
    Gq = np.concatenate([an, Pa])
    status, u = _piqp_qp(2 * np.eye(2), -2 * r, Gq, np.concatenate([bn, Pb]), eps)
    solved = status == piqp.PIQP_SOLVED
    if not solved:
        # Phase 1: min t s.t. a u - t <= b, polygon; then project onto b + t*.
        Gt = np.block([[an, -np.ones((len(an), 1))], [Pa, np.zeros((n_poly, 1))]])
        P1 = np.diag([1e-9, 1e-9, 0.0])
        st1, z = _piqp_qp(P1, np.array([0.0, 0.0, 1.0]), Gt, np.concatenate([bn, Pb]), eps)
        t = z[2]
        status, u = _piqp_qp(2 * np.eye(2), -2 * r, Gq, np.concatenate([bn + t + 1e-7 * (1 + R), Pb]), eps)
        if status != piqp.PIQP_SOLVED:
            u = z[:2]
        solved = st1 == piqp.PIQP_SOLVED
    res = a @ u - b
    v_rows = np.max(np.where(zero, -np.inf, res), initial=-np.inf)
    v_zero = np.max(np.where(zero, -h, -np.inf), initial=-np.inf)
    tol = 1e-6 * (R + np.linalg.norm(r))
    return QPSolution(
        u=u,
        feasible=np.bool_((v_rows <= tol) and np.all(h[zero] >= 0)),
        violation=np.float64(max(0.0, v_rows, v_zero)),
        converged=np.bool_(solved),
        active=~zero & (res >= max(v_rows, 0.0) - tol),
    )
