"""Continual learning: add a new batch of transitions to a fitted maximal subsolution (issue 16).

A Kalman filter would carry the mean as recursive least squares on the residual, and that mean
picks wrong branches (MATH.md section 2). Here the mean stays the **maximal subsolution of the
union** of the data, re-solved on a sufficient summary of the old batches; only the information
matrix of the posterior (MATH.md section 10) updates as a Kalman filter does.

:class:`Memory` is that summary of everything a model has been fitted on so far:

- **Objective.** The sum of the feature rows over the visited states and their count. The merged
  objective ``(sum_old + sum_new) / (N_old + N_new)`` is the union's mean feature row, exactly.
- **Subsolution rows.** By default every old row ``A_critic >= 0``, as its transition
  ``(x, xdot, C)``: five numbers a transition (16 MB at 400,000 in float64), so the merged QP is
  the union's QP exactly and its solution is the batch maximal subsolution on the union to the
  interior-point tolerance. A row that is slack at the union's optimum could be dropped (a convex
  QP: the optimum over the kept rows is feasible for the union, hence its optimum), but which rows
  those are is known only after the solve. Measured on the default B-spline car (6,536 weights,
  50,000 + 50,000 transitions): 0.4% of the old rows have unit slack < 1e-4 at the old mean, yet
  the rows that bind at the union's optimum rank up to 4.5% of the rows by that slack (those with
  slack < 1e-3 there: up to 27%). With ``capacity = K`` the memory keeps the ``K`` rows of
  smallest slack at the current mean (unit rows: the slack is the distance of the mean to the
  row's hyperplane) and a lower bound ``sigma_p`` on the slack of every row it dropped, per cell
  ``p`` of the stencil. A unit row of cell ``p`` moves by at most ``|dz[p + stencil]|`` when the
  mean moves by ``dz``, so after a merge every dropped row is still satisfied if
  ``sigma_p - |dz[p + stencil]| > 0`` for every ``p``: the merge reports that certificate
  (``certified``). It is sufficient, not necessary, and rarely holds after a merge that moves V
  (the worst case over a stencil is loose); a pruned memory is an approximation otherwise. A
  dense basis keeps one bound, ``|dz|``.
- **Contact and positivity rows.** All of them, as states (at most ``max_contacts`` and
  ``n_positivity``, the budgets of :func:`hjb_jax.learn.subsolution.critic_qp`). The budgets
  are the union's: the contacts are the first ``max_contacts`` terminated transitions of the
  batches in order, the positivity rows the first ``n_positivity`` states.
- **Actor** (``trainer.subsolution.actor=linear``). The target of
  :func:`hjb_jax.learn.subsolution.actor_linear` is ``t_i = c0_i + h_i . mu_V`` with
  ``c0 = C - 1/2 u^T R u`` and ``h_i`` the critic row of ``A_critic``: linear in the critic head.
  So its normal equations are carried exactly: the Gram ``Jr^T Jr`` of the actor rows (per cell
  of the stencil, on and above the diagonal: ``n K (K + 1) / 2`` numbers, ``K = k (m + 1)``),
  ``Jr^T c0``, and the cross term ``Jr^T H`` (per cell, ``n k^2 (m + 1)`` numbers); dense for a
  dense basis. At 6,536 weights (k = 16, m = 2) they are 61 and 40 MB in float64, whatever the
  number of transitions: most of the memory. Each batch contributes its first
  ``max(12000, 12 n)`` transitions (``actor_linear``'s own cap), so the merged actor is
  ``actor_linear`` on the union of those points with the merged critic, exactly. The
  Levenberg-Marquardt actor (``actor=lm``) has no finite summary and is refused.
- **Posterior information** (optional, :func:`add_information`): ``Lambda_V`` and ``eta`` of
  ``hjb_jax.learn.posterior``, one ``information_update`` per batch with that batch's row noise
  and measurement fixed: equal to the batch information on the union.

Everything runs in float64 inside a scoped ``jax.enable_x64`` (as the critic QP does); the
memory's arrays are float64. The entry points check their inputs on the host (basis, stencil,
dtype, finiteness, settings) and then call one jitted program.
"""

from __future__ import annotations

from dataclasses import astuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from hjb_jax.learn.ipm import add_identity, cast_floats, spd_solver, trace
from hjb_jax.learn.posterior import information_update
from hjb_jax.learn.rules import SubsolutionSettings
from hjb_jax.learn.subsolution import critic_qp_rows, midpoints, solve_critic_qp
from hjb_jax.models.banded import BlockTridiag
from hjb_jax.models.base import LinearHeads
from hjb_jax.models.rows import SparseRows, combine, concat_rows

CHUNK = 2048  # rows per step of the actor's cross-term scan


class Memory(eqx.Module):
    """A sufficient summary of the data a maximal-subsolution model was fitted on (module docstring).

    Attributes:
        critic: (n,) the critic head at which the slacks were measured (the current mean).
        feature_sum: (n,) ``sum_i J(x_i)`` over every visited state.
        count: () number of visited states ``N``.
        kept_x, kept_xdot: (K, d) transitions of the kept subsolution rows; ``kept_cost`` (K,).
        kept_valid: (K,) False on padding.
        dropped_slack: (n,) on a grid stencil, else (1,): a lower bound on the unit-row slack at
            ``critic`` of every subsolution row not kept, per cell (``inf``: none dropped there).
        contact_x: (max_contacts, d) contact states (``x_next`` of terminated transitions);
            ``contact_valid`` (max_contacts,).
        positivity_x: (n_positivity, d) the first visited states; ``positivity_valid``.
        actor_gram: ``Jr^T Jr`` over the actor's points: on a grid its per-cell sums on and above the
            diagonal (n, K (K + 1) / 2), ``K = k (m + 1)``; dense ``(m + 1) n`` square otherwise.
        actor_rhs0: ((m + 1) n,) ``Jr^T c0``.
        actor_cross: (n, k, k, m + 1) per-cell ``sum h_b B_a g_c`` on a grid, else ((m + 1) n, n).
        actor_count: () points in the actor's statistics.
        discount: () lambda, and ``R`` (m, m): the task the rows were built with.
        information, eta: the posterior's ``Lambda_V`` and ``eta`` (None until
            :func:`add_information`).
        n_basis: static number of critic weights; ``stencil``: static stencil of the rows (None: dense).
        midpoint: static, whether the stored transitions were moved to their midpoints.
    """

    critic: Float[Array, " n"]
    feature_sum: Float[Array, " n"]
    count: Float[Array, ""]
    kept_x: Float[Array, "K d"]
    kept_xdot: Float[Array, "K d"]
    kept_cost: Float[Array, " K"]
    kept_valid: Bool[Array, " K"]
    dropped_slack: Float[Array, " c"]
    contact_x: Float[Array, "C d"]
    contact_valid: Bool[Array, " C"]
    positivity_x: Float[Array, "P d"]
    positivity_valid: Bool[Array, " P"]
    actor_gram: Float[Array, "n t"] | Float[Array, "na na"]
    actor_rhs0: Float[Array, " na"]
    actor_cross: Float[Array, "..."]
    actor_count: Float[Array, ""]
    discount: Float[Array, ""]
    R: Float[Array, "m m"]
    information: BlockTridiag | Float[Array, "n n"] | None
    eta: Float[Array, " n"] | None
    n_basis: int = eqx.field(static=True)
    stencil: tuple[int, ...] | None = eqx.field(static=True)
    midpoint: bool = eqx.field(static=True)

    @property
    def capacity(self) -> int:
        return self.kept_x.shape[0]

    def nbytes(self) -> int:
        """Bytes of the memory's arrays (what a primitive would store for ``resume_from``)."""
        return int(sum(a.size * a.dtype.itemsize for a in jax.tree.leaves(self) if eqx.is_array(a)))


# --- pieces ------------------------------------------------------------------------------------


def _stencil(rows) -> tuple[int, ...] | None:
    return rows.stencil if isinstance(rows, SparseRows) else None


def _subsolution_rows(model, x, xdot, cost, valid, discount):
    """Rows ``-(dJ . xdot - lambda J) mu <= C`` (M, n) and ``b`` (M,); padding ``0 mu <= 1`` where not valid."""
    A = combine(model.critic_directional_rows(x, xdot), model.critic_rows(x), -1.0, discount)
    return A.scale(valid.astype(cost.dtype)), jnp.where(valid, cost, 1.0)


def _unit_slack(A, b, z) -> Float[Array, " M"]:
    """``(b - a_i z) / |a_i|``: the distance of ``z`` to each row's hyperplane; ``inf`` for a zero row
    (padding, or a row ``z`` cannot move)."""
    nrm = A.norms()
    return jnp.where(nrm > 1e-12, (b - A.matvec(z)) / jnp.maximum(nrm, 1e-12), jnp.inf)


def _cells(A) -> jax.Array:
    """Each row's cell: its first column minus the stencil's first offset (0 for dense rows)."""
    st = _stencil(A)
    return A.idx[:, 0] - st[0] if st is not None else jnp.zeros(A.m, jnp.int32)


def _move(dz, stencil) -> Float[Array, " c"]:
    """``|dz[p + stencil]|`` per cell ``p`` (n,), or ``|dz|`` (1,) without a stencil: the most a unit
    row of that cell moves when the weights move by ``dz``."""
    if stencil is None:
        return jnp.linalg.norm(dz)[None]
    o = np.asarray(stencil) - stencil[0]
    n = dz.shape[0]
    cols = np.arange(n)[:, None] + o[None]
    dzp = jnp.concatenate([dz, jnp.zeros(int(o.max()), dz.dtype)])
    return jnp.sqrt(jnp.sum(dzp[cols] ** 2, -1))


def _prune(slack, cells, capacity: int, n_cells: int):
    """The ``capacity`` rows of smallest slack, and the smallest slack of the others per cell."""
    keep = jax.lax.top_k(-slack, capacity)[1]
    dropped = jnp.ones(slack.shape[0], bool).at[keep].set(False)
    low = jnp.full(n_cells, jnp.inf, slack.dtype).at[cells].min(jnp.where(dropped, slack, jnp.inf))
    return keep, low


def _compact(x, valid, size: int):
    """The valid entries of ``x`` first, in order, cut to ``size``."""
    order = jnp.argsort(~valid, stable=True)[:size]
    return x[order], valid[order]


def _actor_cap(model) -> int:
    return max(12000, 12 * model.actor_weights().shape[0])  # actor_linear's default max_points


def _actor_rows(model, tr, task):
    """``(Jr, c0, H, B, g)`` of ``actor_linear``: its rows ``Jr = B kron g``, the critic-free part of
    its target ``c0 = C - 1/2 u^T R u`` and the critic rows ``H = dJ . xdot - lambda J``."""
    R = task.cost.R
    g = jnp.concatenate([-(tr.u @ R.T), jnp.ones_like(tr.cost)[:, None]], 1)  # (N, m + 1)
    B = model.actor_rows(tr.x)
    H = combine(model.critic_directional_rows(tr.x, tr.xdot), model.critic_rows(tr.x), 1.0, -task.discount)
    c0 = tr.cost - 0.5 * jnp.einsum("ni,ij,nj->n", tr.u, R, tr.u)
    return B.outer(g), c0, H, B, g


def _cross(B, H, g, n_critic: int):
    """``Jr^T H`` as per-cell sums ``C[p, b, a, c] = sum_{i in p} H_ib B_ia g_ic`` (n, k, k, m + 1)
    when both rows lie on one stencil (same cells), else dense ((m + 1) n_a, n_critic)."""
    if _stencil(B) is None or _stencil(B) != _stencil(H):
        Bd, Hd = B.dense(), H.dense()
        return jnp.einsum("ia,ic,ib->acb", Bd, g, Hd).reshape(-1, n_critic)
    M, k = B.val.shape
    m1 = g.shape[1]
    Cs = min(CHUNK, M)
    pad = -M % Cs
    chunks = (jnp.pad(B.val, ((0, pad), (0, 0))).reshape(-1, Cs, k),
              jnp.pad(H.val, ((0, pad), (0, 0))).reshape(-1, Cs, k),
              jnp.pad(g, ((0, pad), (0, 0))).reshape(-1, Cs, m1),  # padding rows: g = 0, no weight
              jnp.pad(_cells(B), (0, pad)).reshape(-1, Cs))

    def add(acc, xs):
        b_c, h_c, g_c, p_c = xs
        return acc.at[p_c].add(jnp.einsum("ib,ia,ic->ibac", h_c, b_c, g_c)), None

    return jax.lax.scan(add, jnp.zeros((B.n, k, k, m1), B.val.dtype), chunks)[0]


def _cross_apply(cross, w, stencil, n_actor: int):
    """``Jr^T H w``: ((m + 1) n_actor,)."""
    if cross.ndim == 2:
        return cross @ w
    o = np.asarray(stencil) - stencil[0]
    cols = np.arange(n_actor)[:, None] + o[None]  # (n, k)
    wp = jnp.concatenate([w, jnp.zeros(int(o.max()), w.dtype)])
    hw = jnp.einsum("pbac,pb->pac", cross, wp[cols])  # (n, k, m + 1)
    out = jnp.zeros((n_actor + int(o.max()), cross.shape[-1]), w.dtype).at[cols].add(hw)
    return out[:n_actor].reshape(-1)


def _actor_solve(H, rhs, cg_iters: int, damping: float):
    """``actor_linear``'s solve of ``(H + lam I) theta = rhs`` from its normal equations."""
    na = rhs.shape[0]
    if cg_iters <= 0:
        lam = damping * trace(H) / na
        return spd_solver(add_identity(H, lam))(rhs)
    if isinstance(H, BlockTridiag):
        diag = jnp.diagonal(H.diag, axis1=1, axis2=2).reshape(-1)[:na]
    else:
        diag = jnp.diagonal(H)
    lam = damping * jnp.sum(diag) / na
    dinv = 1.0 / (diag + lam)
    theta, _ = jax.scipy.sparse.linalg.cg(lambda v: H @ v + lam * v, rhs, maxiter=cg_iters, M=lambda v: dinv * v)
    return theta


def _actor_stats(model, tr, task, n_critic):
    """``(gram, Jr^T c0, cross, count)`` of ``actor_linear`` on ``tr``. On a grid stencil the Gram is kept
    as its per-cell sums on and above the diagonal, (n, K (K + 1) / 2) for ``K = k (m + 1)`` (what
    :meth:`BlockTridiag.scatter_cells` takes: 61 MB at n = 6,536 in float64, against 220 MB as a
    block-tridiagonal matrix in blocks of the band); dense otherwise."""
    Jr, c0, H, B, g = _actor_rows(model, tr, task)
    w = jnp.ones_like(c0)
    if _stencil(Jr) is None:
        gram = Jr.gram(w)
    else:
        gram = Jr._cell_tri(w)[:: g.shape[1]]  # a row's first column is its cell times m + 1
    return gram, Jr.rmatvec(c0), _cross(B, H, g, n_critic), jnp.asarray(c0.shape[0], c0.dtype)


def _actor_gram(gram, stencil, n_actor: int, m1: int):
    """The actor's Gram ``Jr^T Jr`` as the solve takes it: a :class:`BlockTridiag` in blocks of the
    actor rows' band (``SparseRows.outer``'s stencil) rebuilt from the per-cell sums, or the dense
    matrix (``stencil`` None)."""
    if stencil is None:
        return gram
    st = tuple(int(o) * m1 + c for o in stencil for c in range(m1))
    n = n_actor * m1
    full = jnp.zeros((n, gram.shape[1]), gram.dtype).at[::m1].set(gram)
    return BlockTridiag.scatter_cells(n, max(max(st) - min(st), 1), st, full)


def _actor_fit(model, mem_gram, mem_rhs0, mem_cross, stencil, w_v, tr_eval, task, cg_iters: int):
    """The actor head (n, m) from the merged normal equations, and the RMS residual on ``tr_eval``."""
    n = model.actor_weights().shape[0]
    m = model.actor_weights().shape[1]
    rhs = mem_rhs0 + _cross_apply(mem_cross, w_v, stencil, n)
    theta = _actor_solve(_actor_gram(mem_gram, stencil, n, m + 1), rhs, cg_iters, 1e-3)
    Jr, c0, H, _, _ = _actor_rows(model, tr_eval, task)
    r = Jr.matvec(theta) - (c0 + H.matvec(w_v))
    return theta.reshape(n, m + 1)[:, :m], jnp.sqrt(jnp.mean(r**2))


# --- entry points ------------------------------------------------------------------------------


def _settings(s) -> SubsolutionSettings:
    return SubsolutionSettings(*s) if isinstance(s, tuple) else s


@eqx.filter_jit
def _from_fit64(model, tr, task, s: tuple, capacity: int | None):
    # cast inside the compiled program (eagerly: one dispatch per leaf)
    model, tr, task = cast_floats((model, tr, task), jnp.float64)
    s = _settings(s)
    A, b, _, J = critic_qp_rows(model, tr, task, s.n_positivity, s.max_contacts)
    N = tr.x.shape[0]
    z = model.critic_weights()
    st = _stencil(J)
    # candidate rows, padded to at least ``capacity`` (padding: zero rows, slack inf)
    capacity = N if capacity is None else capacity
    pad = max(capacity - N, 0)
    x = jnp.pad(tr.x, ((0, pad), (0, 0)))
    xdot = jnp.pad(tr.xdot, ((0, pad), (0, 0)))
    cost = jnp.pad(tr.cost, (0, pad))
    valid = jnp.arange(N + pad) < N
    A1, b1 = _subsolution_rows(model, x, xdot, cost, valid, task.discount)
    keep, low = _prune(_unit_slack(A1, b1, z), _cells(A1), capacity, z.shape[0] if st else 1)
    idx = jnp.argsort(~tr.terminated, stable=True)[:s.max_contacts]
    cx, cv = tr.x_next[idx], tr.terminated[idx]
    n_pos = min(s.n_positivity, N)
    px = jnp.pad(tr.x[:n_pos], ((0, s.n_positivity - n_pos), (0, 0)))
    pv = jnp.arange(s.n_positivity) < n_pos
    if cx.shape[0] < s.max_contacts:
        cx = jnp.pad(cx, ((0, s.max_contacts - cx.shape[0]), (0, 0)))
        cv = jnp.pad(cv, (0, s.max_contacts - cv.shape[0]))
    cap = _actor_cap(model)
    gram, rhs0, cross, na = _actor_stats(model, jax.tree.map(lambda a: a[:cap], tr), task, z.shape[0])
    return Memory(critic=z, feature_sum=J.rmatvec(jnp.ones(N, z.dtype)), count=jnp.asarray(N, z.dtype),
                  kept_x=x[keep], kept_xdot=xdot[keep], kept_cost=cost[keep], kept_valid=valid[keep],
                  dropped_slack=low, contact_x=cx, contact_valid=cv, positivity_x=px, positivity_valid=pv,
                  actor_gram=gram, actor_rhs0=rhs0, actor_cross=cross, actor_count=na,
                  discount=jnp.asarray(task.discount, z.dtype), R=task.cost.R, information=None, eta=None,
                  n_basis=z.shape[0], stencil=st, midpoint=bool(s.midpoint))


def memory_from_fit(model: LinearHeads, tr, task, s: SubsolutionSettings, capacity: int | None = None) -> Memory:
    """The :class:`Memory` of ``model`` fitted by ``subsolution_fit(model, tr, task, s)``.

    Args:
        model: the fitted model (its critic head is the maximal subsolution on ``tr``).
        tr: the flat transitions it was fitted on (N, ...), before ``midpoints``.
        task: cost and discount (``hjb_jax.learn.rules.Task``).
        s: the fit's settings (``actor`` must be ``linear``).
        capacity: static number of subsolution rows kept (``K``); ``None`` keeps every row (the
            exact memory: five numbers per transition).

    Returns a float64 :class:`Memory`."""
    _check_settings(model, s)
    _check_transitions(tr, model_dim=None)
    _check_rows(model, tr.x)
    if s.midpoint:
        tr = midpoints(tr)
    with jax.enable_x64(True):
        return _from_fit64(model, tr, task, astuple(s), None if capacity is None else int(capacity))


@eqx.filter_jit
def _merge64(mem: Memory, model, tr, task, s: tuple, capacity: int | None, working_set: int, tol: float):
    model, tr, task = cast_floats((model, tr, task), jnp.float64)
    s = _settings(s)
    N = tr.x.shape[0]
    lam = task.discount
    st = mem.stencil
    # subsolution rows: the kept old ones, then every new one
    xs = jnp.concatenate([mem.kept_x, tr.x])
    xds = jnp.concatenate([mem.kept_xdot, tr.xdot])
    cs = jnp.concatenate([mem.kept_cost, tr.cost])
    vs = jnp.concatenate([mem.kept_valid, jnp.ones(N, bool)])
    A1, b1 = _subsolution_rows(model, xs, xds, cs, vs, lam)
    # contacts: the old ones, then the new within the union's budget
    C = mem.contact_x.shape[0]
    idx = jnp.argsort(~tr.terminated, stable=True)[:C]
    c_old = jnp.sum(mem.contact_valid)
    cv = jnp.concatenate([mem.contact_valid, tr.terminated[idx] & (jnp.arange(idx.shape[0]) < C - c_old)])
    cx = jnp.concatenate([mem.contact_x, tr.x_next[idx]])
    A2 = model.critic_rows(cx).scale(cv.astype(b1.dtype))
    b2 = jnp.where(cv, 0.0, 1.0)
    # positivity: the union's first n_positivity states
    P = mem.positivity_x.shape[0]
    n_new = min(P, N)
    pv = jnp.concatenate([mem.positivity_valid, jnp.arange(n_new) < P - mem.count])
    px = jnp.concatenate([mem.positivity_x, tr.x[:n_new]])
    A3 = model.critic_rows(px).scale(-pv.astype(b1.dtype))
    b3 = jnp.where(pv, 0.0, 1.0)
    A = concat_rows([A1, A2, A3])
    b = jnp.concatenate([b1, b2, b3])
    kind = jnp.concatenate([jnp.zeros(b1.shape[0]), jnp.where(cv, 2.0, -2.0), jnp.zeros(b3.shape[0])])
    J = model.critic_rows(tr.x)
    count = mem.count + N
    feature_sum = mem.feature_sum + J.rmatvec(jnp.ones(N, b1.dtype))
    # warm start: the first working set holds the contacts, then the rows by their slack at the old
    # mean (violated first, then the tight ones)
    priority = jnp.where(kind > 1.0, jnp.inf, jnp.where(kind < -1.0, -jnp.inf, -_unit_slack(A, b, mem.critic)))
    res = solve_critic_qp(model, A, b, feature_sum / count, kind, s.ridge, s.qp_iters, working_set,
                          s.working_rounds, s.qp_dual_start, priority=priority, tol=tol)
    z = res.z
    # the new memory: prune the subsolution rows at the new mean; the old dropped rows' bound moves
    carried = mem.dropped_slack - _move(z - mem.critic, st)
    if capacity is None:
        keep, dropped = jnp.arange(xs.shape[0]), carried
    else:
        keep, low = _prune(_unit_slack(A1, b1, z), _cells(A1), capacity, mem.dropped_slack.shape[0])
        dropped = jnp.minimum(carried, low)
    model = model.with_heads(critic_head=z)
    cap = _actor_cap(model)
    tr_a = jax.tree.map(lambda a: a[:cap], tr)
    gram, rhs0, cross, na = _actor_stats(model, tr_a, task, z.shape[0])
    gram, rhs0, cross = mem.actor_gram + gram, mem.actor_rhs0 + rhs0, mem.actor_cross + cross
    mu_u, r_rms = _actor_fit(model, gram, rhs0, cross, st, z, tr_a, task, s.actor_cg_iters)
    model = model.with_heads(actor_head=mu_u)
    cx, cv = _compact(cx, cv, C)
    px, pv = _compact(px, pv, P)
    new = eqx.tree_at(
        lambda t: (t.critic, t.feature_sum, t.count, t.kept_x, t.kept_xdot, t.kept_cost, t.kept_valid,
                   t.dropped_slack, t.contact_x, t.contact_valid, t.positivity_x, t.positivity_valid,
                   t.actor_gram, t.actor_rhs0, t.actor_cross, t.actor_count),
        mem, (z, feature_sum, count, xs[keep], xds[keep], cs[keep], vs[keep], dropped, cx, cv, px, pv,
              gram, rhs0, cross, mem.actor_count + na))
    info = {"certified": jnp.min(carried) > 0.0, "carried_slack_min": jnp.min(carried),
            "dropped_slack_min": jnp.min(dropped), "kept_rows": jnp.sum(vs[keep]),
            "rows": count, "qp_rounds": res.rounds, "qp_converged": res.converged, "qp_iterations": res.iterations,
            "qp_gap": res.gap, "qp_primal": res.primal_residual, "actor_rms": r_rms}
    return model, new, info


def merge(memory: Memory, model: LinearHeads, new_tr, task, s: SubsolutionSettings, capacity: int | None = None,
          working_set: int | None = None, tol: float = 1e-5):
    """Add the transitions ``new_tr`` to a fitted model by re-solving on its memory.

    Args:
        memory: the summary of the data ``model`` was fitted on (:func:`memory_from_fit` or a
            previous merge).
        model: the model that the memory summarises (only its basis is read; the heads come out).
        new_tr: flat transitions (N, ...) of a new run, before ``midpoints``.
        task: cost and discount, the same as the memory's.
        s: the subsolution settings of the fit (``actor=linear``; the same budgets).
        capacity: subsolution rows the new memory keeps; ``None`` keeps every one (exact).
        working_set: rows per interior-point solve (constraint generation over every row the QP
            holds, warm-started at the rows violated or tight at the old mean); ``None`` takes
            ``s.working_set``; 0 solves on every row at once.
        tol: the interior-point tolerance (``hjb_jax.learn.ipm.solve_qp``; the fit's is 1e-5).

    Returns:
        ``(model, memory, info)``: the model with the maximal-subsolution critic on the union and
        ``actor_linear``'s actor on the union of the batches' actor points; the updated memory
        (``information`` is left as it was: :func:`add_information` adds the batch's rows); and
        diagnostics: ``certified`` (every row dropped so far is still satisfied: the critic is the
        union's batch solution to tolerance), ``carried_slack_min`` (the smallest bound on a
        dropped row's slack, > 0 when certified), ``kept_rows``, ``qp_converged`` and the rest.
        Heads in the model's dtype.
    """
    with jax.enable_x64(True):
        _check(memory, model, new_tr, task, s)
    if s.midpoint:
        new_tr = midpoints(new_tr)
    dt = model.critic_weights().dtype
    with jax.enable_x64(True):
        ws = s.working_set if working_set is None else int(working_set)
        m64, mem, info = _merge64(memory, model, new_tr, task, astuple(s),
                                  None if capacity is None else int(capacity), ws, float(tol))
        heads = (m64.critic_weights().astype(dt), m64.actor_weights().astype(dt))
    return model.with_heads(*heads), mem, info


@eqx.filter_jit
def _information64(mem, model, tr, task, noise, contact_noise, s0):
    model, tr, task = cast_floats((model, tr, task), jnp.float64)
    J = model.critic_rows(tr.x)
    H = combine(model.critic_directional_rows(tr.x, tr.xdot), J, 1.0, -task.discount)
    info = mem.information
    if info is None:
        n = mem.n_basis
        band = H.band if isinstance(H, SparseRows) and H.stencil is not None else None
        info = (BlockTridiag.zeros(n, band, noise.dtype).add_identity(1.0 / s0**2) if band is not None
                else jnp.eye(n, dtype=noise.dtype) / s0**2)
    info = information_update(info, H, noise)
    Jc = model.critic_rows(tr.x_next).scale(tr.terminated.astype(noise.dtype))
    info = information_update(info, Jc, contact_noise * jnp.ones(Jc.m, noise.dtype))
    y = task.cost.quad(tr.u, model.policy(tr.x)) - tr.cost
    eta = H.rmatvec(y / noise) + (0.0 if mem.eta is None else mem.eta)
    return eqx.tree_at(lambda t: (t.information, t.eta), mem, (info, eta), is_leaf=lambda v: v is None)


def add_information(memory: Memory, model: LinearHeads, tr, task, noise: Float[Array, " N"],
                    contact_noise, s0=None) -> Memory:
    """One sequential (information-form Kalman) update of the posterior's critic information:

        Lambda_V += sum_i h_i h_i^T / noise_i + sum_c J_c J_c^T / contact_noise,
        eta      += sum_i h_i y_i / noise_i,   y_i = A_actor(x_i, u_i) - C_i at ``model``'s u*,

    the batch of ``hjb_jax.learn.posterior`` (``_critic_information``) for the rows of ``tr``, each
    row's noise and measurement fixed at what they are now: after every batch, ``Lambda_V`` and
    ``eta`` equal the batch information on the union. ``s0``: the prior scale, added with the first
    batch (``I / s0^2``); ignored once the memory holds information. ``tr``: flat (N, ...),
    ``noise`` (N,) > 0, ``contact_noise`` () > 0."""
    with jax.enable_x64(True):
        _check(memory, model, tr, task, None)
    if memory.information is None and s0 is None:
        raise ValueError("add_information: the first batch needs the prior scale s0")
    noise = np.asarray(noise)
    if noise.shape != (tr.x.shape[0],) or not np.all(np.isfinite(noise)) or np.any(noise <= 0):
        raise ValueError(f"add_information: noise must be ({tr.x.shape[0]},) finite and > 0 (got shape "
                         f"{noise.shape})")
    if memory.midpoint:
        tr = midpoints(tr)
    with jax.enable_x64(True):
        return _information64(memory, model, tr, task, jnp.asarray(noise, jnp.float64),
                              jnp.asarray(contact_noise, jnp.float64),
                              jnp.asarray(1.0 if s0 is None else s0, jnp.float64))


# --- input checks (host side) ------------------------------------------------------------------

_FLOAT_FIELDS = ("x", "u", "xdot", "x_next", "cost")


def _check_rows(model, x1):
    """The actor rows must share the critic rows' stencil (the cross term is summed per cell)."""
    x1 = jnp.asarray(np.asarray(x1)[:1], jnp.float32)
    sc, sa = _stencil(model.critic_rows(x1)), _stencil(model.actor_rows(x1))
    if sc != sa:
        raise ValueError(f"continual: the actor rows are on stencil {sa}, the critic rows on {sc} (stencil)")
    return sc


def _check_settings(model, s):
    if getattr(model, "qp_whiten", False):
        raise ValueError(f"continual: {type(model).__name__} solves its QP whitened by the data's own SVD, "
                         "which a summary cannot carry; a model with a fixed basis is needed (qp_whiten)")
    if s.actor != "linear":
        raise ValueError(f"continual: trainer.subsolution.actor must be 'linear' (got {s.actor!r}): the "
                         "Levenberg-Marquardt actor has no finite summary (actor)")


def _check_transitions(tr, model_dim):
    for f in _FLOAT_FIELDS:
        a = getattr(tr, f)
        if not jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating):
            raise ValueError(f"continual: transitions field {f} has dtype {jnp.asarray(a).dtype}, needs a float dtype")
        bad = int(np.sum(~np.isfinite(np.asarray(a))))
        if bad:
            raise ValueError(f"continual: transitions field {f} has {bad} non-finite values")
    if jnp.asarray(tr.terminated).dtype != jnp.bool_:
        raise ValueError(f"continual: transitions field terminated has dtype {jnp.asarray(tr.terminated).dtype}, "
                         "needs bool")
    if model_dim is not None and tr.x.shape[-1] != model_dim:
        raise ValueError(f"continual: transitions field x has state dimension {tr.x.shape[-1]}, the memory "
                         f"{model_dim}")


def _check(mem: Memory, model, tr, task, s):
    if mem.feature_sum.dtype != jnp.float64:
        raise ValueError(f"continual: the memory's dtype is {mem.feature_sum.dtype}; it must be float64 "
                         "(build it with memory_from_fit)")
    n = model.critic_weights().shape[0]
    if n != mem.n_basis:
        raise ValueError(f"continual: the model's basis has {n} critic weights, the memory's {mem.n_basis} "
                         "(n_basis)")
    st = _check_rows(model, mem.kept_x)
    if st != mem.stencil:
        raise ValueError(f"continual: the model's rows are on stencil {st}, the memory's on {mem.stencil} (stencil)")
    _check_transitions(tr, mem.kept_x.shape[1])
    if not np.isclose(float(task.discount), float(mem.discount), rtol=1e-6, atol=0.0):
        raise ValueError(f"continual: the task's discount {float(task.discount)} differs from the memory's "
                         f"{float(mem.discount)} (discount)")
    if not np.allclose(np.asarray(task.cost.R), np.asarray(mem.R), rtol=1e-6):
        raise ValueError("continual: the task's cost.R differs from the memory's (R)")
    if s is None:
        return
    _check_settings(model, s)
    if s.midpoint != mem.midpoint:
        raise ValueError(f"continual: settings midpoint={s.midpoint}, the memory's {mem.midpoint} (midpoint)")
    if s.max_contacts != mem.contact_x.shape[0] or s.n_positivity != mem.positivity_x.shape[0]:
        raise ValueError(f"continual: settings max_contacts={s.max_contacts}, n_positivity={s.n_positivity}; the "
                         f"memory's {mem.contact_x.shape[0]}, {mem.positivity_x.shape[0]} (max_contacts, n_positivity)")


__all__ = ["Memory", "add_information", "memory_from_fit", "merge"]
