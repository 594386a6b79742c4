"""A posterior around the maximal subsolution: error bars on V and u* (MATH.md section 10).

The mean stays the maximal subsolution of ``hjb_jax.learn.subsolution`` (least squares on the
residual would pick a wrong branch, MATH.md section 2). The covariance is that of the
linear-Gaussian model *around* that solution, in information form:

    critic:  Lambda_V = I / s0^2 + sum_i h_i h_i^T / n_i + sum_c J_c J_c^T / n_c
    actor:   Lambda_u = I / a0^2 + sum_i g_i g_i^T / n_i

- ``h_i = dJ(x_i) . xdot_i - lambda J(x_i)``: the row of ``A_critic`` in the critic head, whose
  Eq. (6) residual ``A_critic - A_actor`` is the measurement error of transition ``i``;
- ``J_c``: the feature rows at the contact states, where ``V = 0``;
- ``g_i``: the row of ``A_actor`` in the actor head at the fitted ``u*`` (its Gauss-Newton row);
- ``I / s0^2``: a weak prior on every weight at the value scale ``s0`` (the largest V on the
  data; ``a0`` the largest ``|u*|``), so that a weight no data touch keeps a wide posterior;
- ``n_i = tau s^2(x_i)``: the noise of row ``i``. ``s^2(x)`` is the local mean square of the
  Eq. (6) residual on *held-out* transitions (binned on a coarse grid of positions and shrunk
  toward the global mean), so that error bars widen where the basis cannot follow the PDE (at
  the kink of a moving element's V); ``tau`` is the integrated autocorrelation time of the
  normalised held-out residual along its exploration episodes: consecutive rows of one episode
  see nearly the same misfit, so ``N`` rows carry about ``N / tau`` independent measurements.

The std of V adds a second term, the **branch gap** ``delta(x) = V(x) - V_LS(x)``: the distance
between the maximal subsolution and the linear-Gaussian mean ``V_LS`` of the same information
(the actor held at the fitted ``u*``, so the least-squares solve cannot switch branch). The two
estimators weigh the same rows differently (the maximal subsolution rides its binding rows and
lifts V where rows are sparse; ``V_LS`` averages every row), so their gap is a model-free
measure of how much the fit depends on that choice, and it dominates where data are thin:

    sigma_V(x)^2 = J(x) Sigma_V J(x)^T + delta(x)^2   (+ the prior scale past the training disc).

The branch gap does not rank the error at the default budget (rank correlation -0.02 to 0.17)
and its scale swings with the seed. With ``trainer.posterior.error_field`` (the default) the
model-error term is instead the **simulated gap field**: the primitive's own policy rolled out
from fresh starts, ``|V - V^pi|`` fitted on a B-spline, scaled by ``beta c`` (``c`` its 68%
quantile ratio on those starts, ``beta = error_scale`` for the policy's own suboptimality, which
no rollout sees; ``hjb_jax.learn.policy_eval.error_field``):

    sigma_V(x)^2 = J(x) Sigma_V J(x)^T + (beta c e(x))^2   (+ the prior scale past the disc).

Nothing here reads an exact reference: the noise comes from held-out transitions and rollouts
only. The calibration measured against the exact references is in ``docs/uncertainty.md``.

A local basis on a grid makes both information matrices block tridiagonal; their factors and
:meth:`~hjb_jax.models.banded.BlockTridiagCholesky.selected_inverse` run in one batched sweep,
and the posterior keeps, cell by cell, the ``k x k`` covariance block that a state's stencil
reads (:class:`CellCovariance`: ``n k^2`` numbers, 20 MB at 20,000 weights in float32 for the
critic), so ``sigma_V(x)^2`` costs one contiguous gather and ``k^2`` multiply-adds. A dense
basis (the GP) keeps the dense covariance.

Sequential updates (:func:`information_update`) add a batch's rows to the information matrix:
the Kalman filter's information form, equal to the batch posterior on the union of the data
(tested against a covariance-form Kalman filter).
"""

from __future__ import annotations

from dataclasses import astuple, dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from hjb_jax.learn.ipm import cast_floats
from hjb_jax.models.banded import BlockTridiag
from hjb_jax.models.base import LinearHeads
from hjb_jax.models.bspline import BSplineModel
from hjb_jax.models.rows import SparseRows, combine


@dataclass
class PosteriorSettings:
    """How the posterior is built (``trainer.posterior``).

    Attributes:
        enabled: build it after training (stored in the primitive; ``prim.value_std``).
        noise_cell: side in metres of the position bins of the local noise ``s^2(x)``.
        noise_shrink: pseudo-count that pulls a bin's mean square toward the global one (a bin
            with few residuals keeps about the global noise).
        max_lag: longest lag of the autocorrelation time ``tau``.
        outside_ramp: metres past the training disc over which ``sigma_V`` rises to the prior
            scale ``s0`` (and stays there).
        error_field: replace the branch gap in ``sigma_V`` by the simulated gap field
            (:func:`hjb_jax.learn.policy_eval.error_field`: the primitive's own policy rolled
            out from ``error_starts`` fresh starts at step ``error_dt`` for at most
            ``error_horizon`` seconds, ``|V - V^pi|`` fitted on a B-spline of ``error_spacing``
            and scaled by ``error_scale`` times its 68% quantile ratio). 2-D states only.
        error_scale: ``beta``, the factor over the gap for the policy's own suboptimality
            ``V^pi - V* >= 0``, which no rollout sees (measured, docs/uncertainty.md).
        error_unreached: ``bound`` (default: the lower bound ``max(J - V, 0)`` of the gap) or
            ``skip``: what the field reads at the starts whose rollout does not reach the element
            (``error_field``'s ``unreached``).
    """

    enabled: bool = True
    noise_cell: float = 0.5
    noise_shrink: float = 20.0
    max_lag: int = 25
    outside_ramp: float = 1.0
    error_field: bool = True
    error_starts: int = 5000
    error_dt: float = 0.02
    error_horizon: float = 16.0
    error_spacing: float = 0.3
    error_scale: float = 1.5
    error_unreached: str = "bound"


class CellCovariance(eqx.Module):
    """The covariance entries one grid stencil reads, cell by cell: ``blocks[c] = Sigma[c + o, c + o]``
    for the stencil offsets ``o`` (k,). A row on the stencil with base column ``c`` reads its
    ``k x k`` block in one contiguous gather (the composer's per-step cost), ``n k^2`` numbers.

    Attributes:
        blocks: (n, k, k).
        stencil: static offsets ``o``.
    """

    blocks: Float[Array, "n k k"]
    stencil: tuple[int, ...] = eqx.field(static=True)

    @staticmethod
    def from_banded(S: BlockTridiag, stencil: tuple[int, ...]) -> CellCovariance:
        o = jnp.asarray(stencil, jnp.int32)
        cols = jnp.clip(jnp.arange(S.n, dtype=jnp.int32)[:, None] + (o - o[0])[None], 0, S.n - 1)
        return CellCovariance(S.entries(cols[:, :, None], cols[:, None, :]), tuple(int(v) for v in stencil))

    def quad(self, rows: SparseRows) -> Float[Array, " N"]:
        if rows.stencil != self.stencil:
            raise ValueError(f"CellCovariance: rows on stencil {rows.stencil}, covariance on {self.stencil}")
        E = self.blocks[rows.idx[:, 0] - self.stencil[0]]
        return jnp.einsum("nk,nkl,nl->n", rows.val, E, rows.val)


class Posterior(eqx.Module):
    """Gaussian error bars of a linear-heads model (see the module docstring).

    Attributes:
        critic: the critic weights' covariance: for a local basis on a grid the entries its
            stencil reads (:class:`CellCovariance`, from the selected inverse), dense (n, n)
            otherwise.
        actor: one covariance per input ``c`` over the actor head's column ``c`` (same storage).
        gap: (n,) the maximal subsolution's critic head minus the linear-Gaussian mean's: the
            branch gap ``delta(x) = J(x) gap``, a variance term of its own.
        value_scale: () ``s0``: the prior std of V, reached far outside the training disc.
        policy_scale: () ``a0``: the prior std of each input of u*, reached there too.
        domain_radius: () radius of the training disc.
        outside_ramp: () metres over which the std rises to the prior scale past the disc.
        noise_rms: () root-mean-square held-out Eq. (6) residual (diagnostic).
        tau: () the residuals' autocorrelation time in steps (diagnostic).
        error_field: the fitted field of ``|V - V^pi|`` (one head on the training disc), or None
            (``trainer.posterior.error_field=false``, or a primitive written before it existed).
        error_scale: () ``beta c``, the field's factor in ``sigma_V`` (None with no field).
    """

    critic: CellCovariance | Float[Array, "n n"]
    actor: tuple
    gap: Float[Array, " n"]
    value_scale: Float[Array, ""]
    policy_scale: Float[Array, ""]
    domain_radius: Float[Array, ""]
    outside_ramp: Float[Array, ""]
    noise_rms: Float[Array, ""]
    tau: Float[Array, ""]
    error_field: BSplineModel | None = None
    error_scale: Float[Array, ""] | None = None

    def _inside(self, x):
        """``x`` with its position pulled back onto the training disc, and the outside ramp in
        [0, 1] (0 inside the disc, 1 from ``outside_ramp`` past it on)."""
        x = jnp.asarray(x)
        r = jnp.sqrt(jnp.sum(x[..., :2] ** 2, -1))
        f = jnp.minimum(1.0, self.domain_radius / jnp.maximum(r, 1e-12))
        xin = x.at[..., :2].multiply(f[..., None])
        return xin, jnp.clip((r - self.domain_radius) / self.outside_ramp, 0.0, 1.0)

    def value_var(self, model: LinearHeads, x: Float[Array, "N d"]) -> Float[Array, " N"]:
        """``sigma_V(x)^2``: (N, d) -> (N,). The Laplace term ``J Sigma J^T`` plus the model-error
        term, read at the position pulled back onto the training disc, plus the prior scale on a
        ramp past the disc. The model-error term is ``(beta c e(x))^2`` for the simulated gap
        field ``e`` when the posterior has one, else the branch gap squared."""
        xin, ramp = self._inside(x)
        rows = model.critic_rows(xin)
        if self.error_field is None:
            model_err = rows.matvec(self.gap) ** 2
        else:
            model_err = (self.error_scale * jnp.maximum(self.error_field.value(xin[..., :2]), 0.0)) ** 2
        q = jnp.maximum(_quad(self.critic, rows), 0.0) + model_err
        return q + ramp * self.value_scale**2

    def value_std(self, model: LinearHeads, x: Float[Array, "N d"]) -> Float[Array, " N"]:
        """``sigma_V(x)``: (N, d) -> (N,), > 0 and finite at every finite state."""
        return jnp.sqrt(self.value_var(model, x))

    def policy_std(self, model: LinearHeads, x: Float[Array, "N d"]) -> Float[Array, "N m"]:
        """Per-input std of ``u*(x)`` (the Laplace term, with the prior scale past the disc): (N, d) -> (N, m)."""
        xin, ramp = self._inside(x)
        rows = model.actor_rows(xin)
        out = jnp.stack([_quad(cov, rows) for cov in self.actor], -1)
        return jnp.sqrt(jnp.maximum(out, 0.0) + ramp[:, None] * self.policy_scale**2)


def _quad(cov, rows) -> Float[Array, " N"]:
    """``r_i^T Sigma r_i`` for each row ``r_i``: a :class:`CellCovariance` with rows on its stencil,
    or a dense ``Sigma`` with dense rows."""
    if isinstance(cov, CellCovariance):
        return cov.quad(rows)
    a = rows.dense()
    return jnp.einsum("ni,ij,nj->n", a, cov, a)


def information_update(info, rows, noise_var):
    """``info + rows^T diag(1 / noise_var) rows``: one batch of a sequential (Kalman,
    information-form) update. ``info`` is a :class:`BlockTridiag` or a dense matrix matching
    ``rows.normal``; returns the same kind."""
    if isinstance(info, BlockTridiag):
        if _band(rows) is None:
            raise TypeError("information_update: banded information needs rows on a grid stencil")
        return info + rows.gram_banded(1.0 / noise_var, info.b)
    return info + rows.normal(1.0 / noise_var)


def _prior_information(n: int, scale, b: int | None):
    """``I / scale^2``, block tridiagonal in blocks of ``b`` (a stencil's band), or dense (``b`` None)."""
    if b is not None:
        return BlockTridiag.zeros(n, b, scale.dtype).add_identity(1.0 / scale**2)
    return jnp.eye(n, dtype=scale.dtype) / scale**2


def covariance(info) -> BlockTridiag | Float[Array, "n n"]:
    """The covariance that an information matrix stands for: its selected inverse when block
    tridiagonal, the dense inverse otherwise."""
    if isinstance(info, BlockTridiag):
        return info.cholesky().selected_inverse()
    L = jnp.linalg.cholesky(info)
    Li = jax.scipy.linalg.solve_triangular(L, jnp.eye(info.shape[0], dtype=info.dtype), lower=True)
    return Li.T @ Li


def _band(rows) -> int | None:
    return rows.band if isinstance(rows, SparseRows) and rows.stencil is not None else None


def _bins(x, radius, cell):
    """Flat index of each position's square bin on ``[-radius, radius]^2`` (clipped), and the bin count."""
    nb = max(int(2 * float(radius) / cell) + 1, 1)
    ij = jnp.clip(jnp.floor((x[..., :2] + radius) / cell).astype(jnp.int32), 0, nb - 1)
    return ij[..., 0] * nb + ij[..., 1], nb * nb


def noise_table(x_held, r2, radius: float, cell: float, shrink: float):
    """The local noise ``s^2``: a function of states (N, d) -> (N,) giving the mean square ``r2``
    of the held-out residuals in each state's position bin, shrunk toward the global mean by
    ``shrink`` pseudo-counts (the bin table is summed once)."""
    bh, nbins = _bins(x_held, radius, cell)
    sums = jnp.zeros(nbins, r2.dtype).at[bh].add(r2)
    counts = jnp.zeros(nbins, r2.dtype).at[bh].add(1.0)
    per_bin = (sums + shrink * jnp.mean(r2)) / (counts + shrink)
    return lambda x: per_bin[_bins(x, radius, cell)[0]]


def autocorrelation_time(z: Float[Array, "T E"], valid: Float[Array, "T E"], max_lag: int) -> Float[Array, ""]:
    """``1 + 2 sum_k rho_k`` of a residual series along axis 0 (T steps of E episodes), summed
    while ``rho_k > 0`` (the initial positive sequence), lags up to ``max_lag``. ``valid[t]`` is 0
    where step ``t`` starts a new episode: a pair ``(t - k, t)`` counts only if no step in
    ``(t - k, t]`` does. All lags at once (one vmapped product, not one program per lag)."""
    T = z.shape[0]
    K = min(max_lag, T - 1)
    if K < 1:
        return jnp.asarray(1.0, z.dtype)
    n_valid = jnp.maximum(jnp.sum(valid), 1.0)
    z = (z - jnp.sum(z * valid) / n_valid) * valid
    var = jnp.maximum(jnp.sum(z * z) / n_valid, 1e-30)
    # run[t] = steps since the last episode start (a pair at lag k is valid iff run[t] >= k)
    def seg(a, b):  # (reset inside the segment, steps since its last reset)
        return a[0] | b[0], jnp.where(b[0], b[1], a[1] + b[1])

    v = valid > 0
    run = jax.lax.associative_scan(seg, (~v, v.astype(jnp.int32)), axis=0)[1]
    t = jnp.arange(T)[:, None]

    def rho(k):
        zk = jnp.roll(z, k, axis=0)
        w = ((run >= k) & (t >= k)).astype(z.dtype)
        return jnp.sum(z * zk * w) / jnp.maximum(jnp.sum(w), 1.0) / var

    r = jax.vmap(rho)(jnp.arange(1, K + 1))
    keep = jnp.cumprod(r > 0.0)
    return 1.0 + 2.0 * jnp.sum(r * keep)


def _episode_valid(terminated, truncated):
    """(T, E) 1 where step t belongs to the same episode as step t - 1 (no reset in between)."""
    done = (terminated | truncated).astype(jnp.float32)
    prev_done = jnp.concatenate([jnp.ones_like(done[:1]), done[:-1]])
    return 1.0 - prev_done


def fit_posterior(model: LinearHeads, tr, held, task, s: PosteriorSettings, domain_radius) -> Posterior:
    """The posterior of a fitted ``model`` (see the module docstring).

    Args:
        model: the trained linear-heads model (its heads are the posterior mean).
        tr: the training transitions, flat (N, ...).
        held: held-out exploration transitions with leading shape ``(T, E)`` (steps, episodes).
        task: cost and discount.
        s: settings.
        domain_radius: radius of the training disc.

    Runs in float64 inside a scoped ``jax.enable_x64`` (the information matrices of 400,000 rows
    lose the small eigenvalues in float32) and returns float32 arrays."""
    with jax.enable_x64(True):  # the casts run inside the one compiled program (eagerly: one dispatch per leaf)
        return _fit_jit(model, tr, held, task, astuple(s), float(domain_radius))


def residual(model, tr, task):
    """The Eq. (6) residual ``A_critic - A_actor`` per transition: (N,) (the row's error in ``Vdot``,
    :func:`hjb_jax.learn.row_residual.transition_residual`)."""
    from hjb_jax.learn.row_residual import transition_residual

    return transition_residual(model, tr, task.cost, task.discount)


@eqx.filter_jit
def _fit_jit(model, tr, held, task, settings: tuple, radius: float):
    post = _fit64(*cast_floats((model, tr, held, task), jnp.float64), PosteriorSettings(*settings), radius)
    return cast_floats(post, jnp.float32)


def _critic_information(model, tr, us, task, noise, contact_noise, s0):
    """``(Lambda_V, eta, J)`` of transitions ``tr`` (flat): the prior, the ``A_critic`` rows with
    noise ``noise`` (N,), the contact rows with ``contact_noise``; ``eta = H^T N^-1 y`` with
    ``y = A_actor - C`` at the fitted ``u* = us`` (the measurement of ``h . w``); ``J`` the
    feature rows."""
    J = model.critic_rows(tr.x)
    Hc = combine(model.critic_directional_rows(tr.x, tr.xdot), J, 1.0, -task.discount)
    n = model.critic_weights().shape[0]
    info = information_update(_prior_information(n, s0, _band(Hc)), Hc, noise)
    Jc = model.critic_rows(tr.x_next).scale(tr.terminated.astype(noise.dtype))
    info = information_update(info, Jc, contact_noise * jnp.ones(Jc.m, noise.dtype))
    y = task.cost.quad(tr.u, us) - tr.cost
    return info, Hc.rmatvec(y / noise), J


def _fit64(model, tr, held, task, s, radius):
    T, E = held.x.shape[:2]
    flat = jax.tree.map(lambda a: a.reshape((T * E,) + a.shape[2:]), held)
    r_held = residual(model, flat, task)
    r2 = r_held**2
    s2 = noise_table(flat.x, r2, radius, s.noise_cell, s.noise_shrink)
    z = (r_held / jnp.sqrt(s2(flat.x))).reshape(T, E)
    tau = jnp.maximum(autocorrelation_time(z, _episode_valid(held.terminated, held.truncated), s.max_lag), 1.0)
    # contact noise: V at held-out contact states (0 for the true V), floored at 1% of the scale
    Vc = model.value(flat.x_next)
    term = flat.terminated.astype(r2.dtype)
    s0 = jnp.maximum(jnp.max(jnp.abs(model.value(tr.x))), 1e-3)
    sc2 = jnp.maximum(jnp.sum(term * Vc**2) / jnp.maximum(jnp.sum(term), 1.0), (1e-2 * s0) ** 2)
    noise = tau * s2(tr.x)

    # critic: information, its factor, the selected inverse and the linear-Gaussian mean; actor: the
    # Gauss-Newton rows of A_actor in each input's column of the head (the cross-input blocks are
    # dropped: their weights g_0 g_1 average out over uniform exploration inputs)
    us = model.policy(tr.x)
    info, eta, J = _critic_information(model, tr, us, task, noise, tau * sc2, s0)
    g = (us - tr.u) @ task.cost.R.T  # d A_actor / d u*
    A = model.actor_rows(tr.x)
    na = model.actor_weights().shape[0]
    a0 = jnp.maximum(jnp.max(jnp.abs(us)), 1e-3)
    W = (g**2 / noise[:, None]).T  # (m, N): each input's row weights
    if isinstance(info, BlockTridiag):
        if _band(A) is None or A.n != info.n or A.band > info.b:
            raise ValueError("fit_posterior: a banded critic needs actor rows on the same stencil")
        # one batched factor and selected inverse for the critic and every input: a single
        # compiled sweep instead of m + 1
        prior_a = _prior_information(na, a0, info.b)
        actor_info = jax.vmap(lambda w: prior_a + A.gram_banded(w, info.b))(W)
        stack = jax.tree.map(lambda c, a: jnp.concatenate([c[None], a]), info, actor_info)
        chols = jax.vmap(lambda H: H.cholesky())(stack)
        covs = jax.vmap(lambda L: CellCovariance.from_banded(L.selected_inverse(), J.stencil))(chols)
        mu_ls = jax.tree.map(lambda a: a[0], chols).solve(eta)
        critic_cov = jax.tree.map(lambda a: a[0], covs)
        actor = tuple(jax.tree.map(lambda a, c=c: a[c + 1], covs) for c in range(W.shape[0]))
    else:
        critic_cov, mu_ls = covariance(info), jnp.linalg.solve(info, eta)
        prior_a = _prior_information(na, a0, None)
        actor = tuple(covariance(prior_a + A.gram(w)) for w in W)
    return Posterior(critic=critic_cov, actor=actor, gap=model.critic_weights() - mu_ls, value_scale=s0,
                     policy_scale=a0, domain_radius=jnp.asarray(radius), outside_ramp=jnp.asarray(s.outside_ramp),
                     noise_rms=jnp.sqrt(jnp.mean(r2)), tau=tau)


def _ranks(v):
    return jnp.argsort(jnp.argsort(v)).astype(jnp.float32)


def spearman(a: Float[Array, " N"], b: Float[Array, " N"]) -> Float[Array, ""]:
    """Spearman's rank correlation of two samples (ties broken by position)."""
    ra, rb = _ranks(a), _ranks(b)
    ra, rb = ra - jnp.mean(ra), rb - jnp.mean(rb)
    return jnp.sum(ra * rb) / jnp.sqrt(jnp.sum(ra * ra) * jnp.sum(rb * rb))


def calibration(v_err, v_std, u_err=None, u_std=None) -> dict:
    """``value_coverage_k`` (k = 1, 2, 3: the fraction with ``|err| <= k sigma``; a Gaussian gives
    0.683, 0.954, 0.997), ``value_std_spearman`` (rank correlation of sigma with |err|), and the same
    ``policy_*`` figures per input when given. Errors and stds: (N,) or (N, m)."""
    out = {f"value_coverage_{k}": jnp.mean(v_err <= k * v_std) for k in (1, 2, 3)}
    out["value_std_spearman"] = spearman(v_std, v_err)
    out["value_std_median"] = jnp.median(v_std)
    if u_err is not None:
        out.update({f"policy_coverage_{k}": jnp.mean(u_err <= k * u_std) for k in (1, 2, 3)})
        out["policy_std_spearman"] = spearman(u_std.reshape(-1), u_err.reshape(-1))
    return out


__all__ = ["CellCovariance", "Posterior", "PosteriorSettings", "autocorrelation_time", "calibration", "covariance",
           "fit_posterior", "information_update", "noise_table", "residual", "spearman"]
