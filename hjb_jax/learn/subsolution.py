"""The maximal-subsolution fit of a model linear in its heads (MATH.md section 2).

The critic is the *maximal subsolution* over the observed transitions: maximise
the mean of ``V`` over the visited states subject to ``A_critic >= 0`` on every
transition, ``V <= 0`` at every contact state and ``V >= 0`` on the visited
states. For a model linear in its critic head (``hjb_jax.models.LinearHeads``)
this is a convex QP (an LP plus a tiny ridge), solved exactly by the dense
interior-point method of ``hjb_jax.learn.ipm``; unlike least squares on Eq. (6)
it does not drift to the lower a.e. solutions when the element moves. The actor
is then fitted to Eq. (6) with the critic fixed, by Levenberg-Marquardt (the
residual is quadratic in the actor head).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hjb_jax.learn.hjb import critic_advantage
from hjb_jax.learn.ipm import add_identity, cast_floats, solve_qp, solve_qp_working_set, spd_solver, trace
from hjb_jax.models.base import LinearHeads
from hjb_jax.models.rows import DenseRows, combine, concat_rows

THIN_ROWS = 10  # fewer visited states than this in a basis function's support: reported as thin


def _unit_rows(A, b):
    n = A.norms()
    s = jnp.where(n > 1e-12, 1.0 / jnp.maximum(n, 1e-12), 1.0)
    return A.scale(s), b * s


def critic_qp(model: LinearHeads, tr, task, reg: float, iters: int, n_positivity: int, max_contacts: int,
              working_set: int = 0, rounds: int = 8, dual_start: float = 1.0, tol: float = 1e-5):
    """The maximal-subsolution QP for ``mu_V`` (see module docstring).

    Rows (all ``<=``), one set per transition i:
        subsolution: ``-(dJ(x_i).xdot_i - lambda J(x_i)) mu_V <= C(x_i, u_i)``;
        contact (terminated i) ``J(x_next_i) mu_V <= 0``;
    and positivity ``-J(x_i) mu_V <= 0`` on the first ``n_positivity`` states
    (positivity rarely binds; a subset keeps the QP small).
    Objective: minimise ``-mean_i J(x_i) mu_V + reg/2 * mean|w| |mu_V|^2``.

    ``working_set > 0`` solves it by constraint generation on that many rows
    (:func:`hjb_jax.learn.ipm.solve_qp_working_set`, at most ``rounds`` rounds): the first
    working set holds every contact row and an even spread of the others. Same solution to
    the interior-point tolerance; each iteration then costs ``working_set`` rows, not all.
    ``dual_start``: the interior-point method's starting multipliers (``ipm.solve_qp``); ``tol`` its
    tolerance.

    The QP is assembled and solved in float64 inside a scoped ``jax.enable_x64``
    (the rest of the program stays float32): in float32 the interior-point
    iteration stalls from round-off near the end of the central path (measured on
    the static rectangle: not converged, V rel. RMSE 0.6 instead of 0.03).

    Returns:
        ``(mu_v (n,) in the model's dtype, IPMResult, counts (n,))``: ``counts`` is how many visited
        states each basis function's feature row touches (the thin-data check).
    """
    out_dtype = model.critic_weights().dtype
    with jax.enable_x64(True):
        model64, tr64, task64 = cast_floats((model, tr, task), jnp.float64)
        z, res, counts = _critic_qp64(model64, tr64, task64, reg, iters, n_positivity, max_contacts,
                                      model.qp_whiten, working_set, rounds, dual_start, tol)
    return z.astype(out_dtype), res, counts


def critic_qp_rows(model, tr, task, n_positivity: int, max_contacts: int):
    """The rows of the maximal-subsolution QP on ``tr`` (see :func:`critic_qp`), before unit scaling.

    Returns ``(A (M', n) rows, b (M',), kind (M',), J)``: the ``M`` subsolution rows, then
    ``max_contacts`` contact rows (padding ``0 mu <= 1`` where fewer transitions terminated), then
    ``min(n_positivity, M)`` positivity rows; ``kind`` is 0 on subsolution and positivity rows, 2 on
    a contact row and -2 on contact padding (the first working set's priority); ``J`` the (M, n)
    feature rows at the visited states."""
    J = model.critic_rows(tr.x)
    D = model.critic_directional_rows(tr.x, tr.xdot)
    A1 = combine(D, J, -1.0, task.discount)
    b1 = tr.cost
    # Contact rows: inactive padding (0 mu <= 1) where the transition did not terminate.
    # The first ``max_contacts`` terminated transitions (static shape); padding rows
    # ``0 mu <= 1`` fill the rest.
    idx = jnp.argsort(~tr.terminated, stable=True)[:max_contacts]
    term = tr.terminated[idx]
    A2 = model.critic_rows(tr.x_next[idx]).scale(term.astype(b1.dtype))
    b2 = jnp.where(term, 0.0, 1.0)
    n_pos = min(n_positivity, J.m)
    A3 = J.take(jnp.arange(n_pos)).scale(-jnp.ones(n_pos, b1.dtype))
    b3 = jnp.zeros(n_pos, b1.dtype)
    A = concat_rows([A1, A2, A3])
    b = jnp.concatenate([b1, b2, b3])
    kind = jnp.concatenate([jnp.zeros(b1.shape[0]), jnp.where(term, 2.0, -2.0), jnp.zeros(n_pos)])
    return A, b, kind, J


def solve_critic_qp(model, A, b, w, kind, reg, iters, working_set, rounds, dual_start, priority=None, tol=1e-5):
    """Solve ``min -w.mu + 1/2 mu^T P mu`` s.t. ``A mu <= b`` with ``P = model.qp_penalty(reg mean|w|,
    mean|w|)`` (the maximal-subsolution QP of :func:`critic_qp`, un-whitened coordinates).

    ``A`` (M, n) rows and ``b`` (M,) as :func:`critic_qp_rows` gives them (they are scaled to unit
    norm here), ``w`` (n,) the objective's mean feature row, ``kind`` (M,) the rows' first-working-set
    priority class; ``priority`` (M,), when given, replaces the first working set's default order (a
    warm start: ``hjb_jax.learn.continual`` ranks the rows by their slack at the previous mean);
    ``tol`` the interior-point tolerance. Returns the :class:`~hjb_jax.learn.ipm.IPMResult` (its
    ``y`` in the order of the rows given)."""
    mw = jnp.mean(jnp.abs(w))
    P = model.qp_penalty(reg * mw, mw)
    A, b = _unit_rows(A, b)
    # First working set (working_set > 0): every contact row (they anchor V <= 0), then the other
    # rows in a low-discrepancy order (an even spread over the batch), padding rows last.
    if priority is None:
        spread = jnp.mod(jnp.arange(b.shape[0], dtype=b.dtype) * 0.6180339887498949, 1.0)
        priority = kind.astype(b.dtype) + spread
    order = None
    if A.band is not None:
        # Rows on a grid stencil, sorted by their cell: the QP is the same (its rows are a set), and
        # each Newton matrix's per-cell sums then hit one cell after another instead of jumping
        # around the (n, k^2) accumulator (measured 116 -> 78 ms at 400,000 rows, n = 6,536).
        order = jnp.argsort(A.idx[:, 0])
        A, b, priority = A.take(order), b[order], priority[order]
    if 0 < working_set < b.shape[0]:
        res = solve_qp_working_set(P, -w, A, b, working_set, rounds, iters=iters, priority=priority,
                                   dual_start=dual_start, tol=tol)
    else:
        res = solve_qp(P, -w, A, b, iters=iters, dual_start=dual_start, tol=tol)
    if order is not None:
        res = res._replace(y=jnp.zeros_like(res.y).at[order].set(res.y))
    return res


def _critic_qp64(model, tr, task, reg, iters, n_positivity, max_contacts, whiten, working_set, rounds, dual_start,
                 tol=1e-5):
    A, b, kind, J = critic_qp_rows(model, tr, task, n_positivity, max_contacts)
    w = J.rmatvec(jnp.full(J.m, 1.0 / J.m, b.dtype))
    if not whiten:
        res = solve_critic_qp(model, A, b, w, kind, reg, iters, working_set, rounds, dual_start, tol=tol)
        return res.z, res, J.column_counts()
    # Solve in coordinates where the features on the data are orthonormal
    # (head = T z), dropping directions the data cannot see. MLP features are
    # nearly collinear (condition ~1e8 at init) and the Newton matrix would be
    # singular even in float64.
    _, S, Vt = jnp.linalg.svd(J.dense(), full_matrices=False)
    keep = S > 1e-7 * S[0]
    T = jnp.where(keep[None, :], Vt.T / jnp.where(keep, S, 1.0)[None, :], 0.0)
    A, w = DenseRows(A.dense() @ T), w @ T
    P = reg * jnp.mean(jnp.abs(w)) * jnp.eye(w.shape[0], dtype=w.dtype)
    A, b = _unit_rows(A, b)
    spread = jnp.mod(jnp.arange(b.shape[0], dtype=b.dtype) * 0.6180339887498949, 1.0)
    priority = kind.astype(b.dtype) + spread
    if 0 < working_set < b.shape[0]:
        res = solve_qp_working_set(P, -w, A, b, working_set, rounds, iters=iters, priority=priority,
                                   dual_start=dual_start, tol=tol)
    else:
        res = solve_qp(P, -w, A, b, iters=iters, dual_start=dual_start, tol=tol)
    return T @ res.z, res, J.column_counts()


def actor_lm(model: LinearHeads, tr, task, iters: int, damping: float = 1e-3,
             max_points: int | None = None):
    """Fit ``mu_u`` to the Eq. (6) residual with the critic fixed (Levenberg-Marquardt).

    ``r_i = 1/2 (u_i - J_i mu_u)^T R (u_i - J_i mu_u) - A_critic_i``.
    Uses the first ``max_points`` transitions, by default ``max(12000, 8 n)`` for ``n`` actor
    basis functions (``2 n`` parameters). For the GP's few hundred functions more points cost
    time and buy no accuracy; a local basis needs points in every function's support (12,000
    points for the 13,000 actor weights of a refined B-spline grid left the policy cosine at
    0.96). Returns ``(mu_u (n, 2), final RMS residual)``.
    """
    if max_points is None:
        max_points = max(12000, 8 * model.actor_weights().shape[0])
    tr = jax.tree.map(lambda a: a[:max_points], tr)
    R = task.cost.R
    a_critic, _ = critic_advantage(model, tr, task.discount)
    J = model.actor_rows(tr.x)
    n = model.actor_weights().shape[0]

    def resid(mu_u):
        us = J.matmat(mu_u)
        du = tr.u - us
        return 0.5 * jnp.einsum("ni,ij,nj->n", du, R, du) - a_critic, us

    def body(_, mu_u):
        r, us = resid(mu_u)
        g = (us - tr.u) @ R.T  # dr/du*, (N, 2)
        Jr = J.outer(g)  # rows of dr/d mu_u, over the 2n entries of mu_u
        # A local basis on a grid: the Gauss-Newton matrix is block tridiagonal (O(n b^2), not (2n)^3).
        # (Conjugate gradients preconditioned by the per-input blocks, 12 iterations, gave the same
        # policy and no speed-up at 6,536 weights: measured 17.1 against 17.7 s, loaded CPU.)
        H = Jr.normal(jnp.ones_like(r))
        lam = damping * trace(H) / (2 * n)
        step = spd_solver(add_identity(H, lam))(Jr.rmatvec(r))
        return mu_u - step.reshape(n, 2)

    mu_u = jax.lax.fori_loop(0, iters, body, model.actor_weights())
    r, _ = resid(mu_u)
    return mu_u, jnp.sqrt(jnp.mean(r**2))


def actor_linear(model: LinearHeads, tr, task, cg_iters: int = 0, damping: float = 1e-3,
                 max_points: int | None = None):
    """Fit ``mu_u`` by one linear least-squares solve (no Levenberg-Marquardt loop).

    ``A_critic`` is exactly quadratic in ``u`` at a fixed ``x`` (Eq. (6)):
    ``A_critic(x, u) = 1/2 u^T R u - u^T R u*(x) + c(x)``, with ``c = 1/2 u*^T R u* + e`` and ``e``
    the HJB residual of the critic at ``x``. Giving ``c`` a head of its own on the actor's basis
    makes the fit linear in ``(mu_u, mu_c)``:

        A_critic_i - 1/2 u_i^T R u_i  =  -(R u_i)^T J_i mu_u + J_i mu_c,

    one solve with ``(m + 1) n`` unknowns instead of ``actor_iters`` solves with ``m n``, and the
    critic's residual ``e`` is absorbed by ``c`` instead of bending ``u*``. ``cg_iters = 0`` solves
    the normal equations directly (block tridiagonal on a grid); ``cg_iters > 0`` runs that many
    Jacobi-preconditioned conjugate-gradient steps instead, matrix-free (``O(M k)`` per step,
    no band: for a 3-D or 4-D grid whose band makes the factor costly). Uses the first
    ``max_points`` transitions, by default ``max(12000, 12 n)``. Returns ``(mu_u (n, m), RMS
    residual)``.
    """
    n = model.actor_weights().shape[0]
    if max_points is None:
        max_points = max(12000, 12 * n)
    tr = jax.tree.map(lambda a: a[:max_points], tr)
    R = task.cost.R
    m = tr.u.shape[1]
    a_critic, _ = critic_advantage(model, tr, task.discount)
    t = a_critic - 0.5 * jnp.einsum("ni,ij,nj->n", tr.u, R, tr.u)
    g = jnp.concatenate([-(tr.u @ R.T), jnp.ones_like(t)[:, None]], 1)  # (N, m + 1)
    Jr = model.actor_rows(tr.x).outer(g)  # columns j (m + 1) + c: mu_u[j, c] for c < m, mu_c[j] last
    rhs = Jr.rmatvec(t)
    if cg_iters <= 0:
        H = Jr.normal(jnp.ones_like(t))
        lam = damping * trace(H) / ((m + 1) * n)
        theta = spd_solver(add_identity(H, lam))(rhs)
    else:
        diag = jnp.zeros(Jr.n, t.dtype).at[Jr.idx].add(Jr.val**2)
        lam = damping * jnp.sum(diag) / Jr.n
        dinv = 1.0 / (diag + lam)

        def op(v):
            return Jr.rmatvec(Jr.matvec(v)) + lam * v

        theta, _ = jax.scipy.sparse.linalg.cg(op, rhs, maxiter=cg_iters, M=lambda v: dinv * v)
    theta = theta.reshape(n, m + 1)
    r = Jr.matvec(theta.reshape(-1)) - t
    return theta[:, :m], jnp.sqrt(jnp.mean(r**2))


def midpoints(tr):
    """``tr`` with each state moved to the middle of its step, ``x + (x_next - x) / 2``.

    The rows read ``grad V . xdot`` with ``xdot`` the finite difference over the step: exact at any
    point for the single integrator (its velocity is constant over a step), but for a robot whose
    velocity turns within the step (a unicycle at ``omega``) the difference quotient is the velocity
    at the step's middle, rotated by ``omega dt / 2`` from the one at its start (0.15 rad at
    ``omega = 3``, ``dt = 0.1``). Read at the midpoint the row is second-order accurate. A
    coordinate that jumps by more than pi in one step has wrapped (a heading crossing +-pi): its
    difference is taken modulo 2 pi. The midpoint of a heading near the seam may lie up to half a
    step past +-pi, where the periodic basis still holds it."""
    d = tr.x_next - tr.x
    d = jnp.where(jnp.abs(d) > jnp.pi, d - 2 * jnp.pi * jnp.round(d / (2 * jnp.pi)), d)
    return tr._replace(x=tr.x + 0.5 * d)


def _actor(model, tr, task, s):
    if s.actor == "linear":
        return actor_linear(model, tr, task, s.actor_cg_iters)
    return actor_lm(model, tr, task, s.actor_iters)


def subsolution_fit(model: LinearHeads, tr, task, s):
    """Critic by the maximal-subsolution QP, then actor by LM, with settings ``s`` (``SubsolutionSettings``).

    Returns ``(model, info)``: the model with both heads replaced, and the QP diagnostics.
    """
    if s.midpoint:
        tr = midpoints(tr)
    # counts: visited states per basis function, from the QP's own feature rows
    mu_v, res, counts = critic_qp(model, tr, task, s.ridge, s.qp_iters, s.n_positivity, s.max_contacts,
                                  s.working_set, s.working_rounds, s.qp_dual_start)
    model = model.with_heads(critic_head=mu_v)
    mu_u, r_rms = _actor(model, tr, task, s)
    model = model.with_heads(actor_head=mu_u)
    info = {"loss": 0.5 * r_rms**2, "qp_gap": res.gap, "qp_primal": res.primal_residual,
            "qp_dual": res.dual_residual, "qp_converged": res.converged.astype(jnp.float32),
            "qp_iterations": res.iterations, "qp_rounds": res.rounds,
            # basis functions that the data touch, but fewer than THIN_ROWS times: the maximising
            # objective lifts V there (a local basis; a dense one touches every function everywhere)
            "thin_basis": jnp.sum((counts > 0) & (counts < THIN_ROWS)).astype(jnp.float32),
            "touched_basis": jnp.sum(counts > 0).astype(jnp.float32)}
    return model, info
