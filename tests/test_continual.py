"""Continual learning (issue 16 items 1 and 5; hjb_jax.learn.continual).

The test holds the old data, so every claim is checked against the batch fit on the union:
- the merged critic is the batch maximal subsolution on the union (the exact memory, solved by
  constraint generation warm-started at the old mean); a pruned memory agrees where the rows it
  dropped stay slack at the batch solution, and never certifies itself where they do not;
- the merged actor is ``actor_linear`` on the union with the merged critic;
- the sequential posterior information is the batch information on the union;
- bad input is refused with a ValueError that names the field.
"""

from __future__ import annotations

from dataclasses import replace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_jax import config as C
from hjb_jax.element import env as envlib
from hjb_jax.learn import continual as CL
from hjb_jax.learn.posterior import _critic_information
from hjb_jax.learn.rules import SubsolutionSettings, Task
from hjb_jax.learn.subsolution import actor_linear, critic_qp, critic_qp_rows
from hjb_jax.models.bspline import BSplineModel

TOL = 1e-9  # interior-point tolerance of both solves (see test_resume_from.TOL)
RIDGE = 0.1  # the QP is nearly an LP: a firmer ridge than the fit's 1e-3 pins its optimum down closer


def _f64(t):
    return jax.tree.map(lambda a: a.astype(jnp.float64) if eqx.is_inexact_array(a) else a, t)


def _cat(a, b):
    return jax.tree.map(lambda u, v: jnp.concatenate([u, v]), a, b)


def _fit(model, tr, task, s, actor=True):
    """The batch fit (critic_qp, then actor_linear on every point), float64."""

    @eqx.filter_jit
    def fit(m, tr, task):
        z, res, _ = critic_qp(m, tr, task, s.ridge, s.qp_iters, s.n_positivity, s.max_contacts, tol=TOL)
        m = m.with_heads(critic_head=z)
        if actor:
            m = m.with_heads(actor_head=actor_linear(m, tr, task, s.actor_cg_iters, max_points=tr.x.shape[0])[0])
        return m, res.converged

    with jax.enable_x64(True):
        m, ok = fit(_f64(model), _f64(tr), _f64(task))
    assert bool(ok)
    return m


@eqx.filter_jit
def _slack64(m, tr, discount, w):
    A, b = CL._subsolution_rows(m, tr.x, tr.xdot, tr.cost, jnp.ones(tr.x.shape[0], bool), discount)
    return CL._unit_slack(A, b, w)


def _unit_slack(model, tr, task, w_v):
    """Each transition's subsolution-row slack at ``w_v``, in unit-row scaling (numpy, float64)."""
    with jax.enable_x64(True):
        return np.asarray(_slack64(_f64(model), _f64(tr), jnp.float64(task.discount), jnp.asarray(w_v, jnp.float64)))


@pytest.fixture(scope="module")
def case():
    cfg = C.TrainConfig()
    cfg.env.domain_radius, cfg.env.eval_radius = 4.0, 3.5
    cfg.element.width, cfg.element.height = 2.0, 1.0
    env = C.build_env(C.validate(cfg))
    old = envlib.flatten(envlib.rollout_explore(env, jax.random.PRNGKey(0), 40, 40))
    new = envlib.flatten(envlib.rollout_explore(env, jax.random.PRNGKey(1), 40, 30))
    task = Task(env.cost, jnp.float32(0.1))
    model0 = BSplineModel.on_disc(4.0, 0.8, smoothness=1e-3)
    s = SubsolutionSettings(ridge=RIDGE, n_positivity=300, max_contacts=300, actor="linear")
    fitted = _fit(model0, old, task, s, actor=False)  # the merge refits the actor from its statistics
    batch = _fit(model0, _cat(old, new), task, s)
    return dict(old=old, new=new, task=task, model0=model0, s=s, fitted=fitted, batch=batch)


@eqx.filter_jit
def _qp64(m, tr, task, w, ridge, n_positivity, max_contacts):
    A, b, _, J = critic_qp_rows(m, tr, task, n_positivity, max_contacts)
    mean = J.rmatvec(jnp.full(J.m, 1.0 / J.m))
    mw = jnp.mean(jnp.abs(mean))
    P = m.qp_penalty(ridge * mw, mw)
    return -mean @ w + 0.5 * w @ (P @ w), -jnp.min(CL._unit_slack(A, b, w))


def _qp_value(model, tr, task, s, w_v):
    """``(objective, largest violation)`` of the batch maximal-subsolution QP on ``tr`` at ``w_v``:
    ``-mean J . w + 1/2 w^T P w`` and ``max (A w - b) / |a|`` over every row (float64)."""
    with jax.enable_x64(True):
        f, v = _qp64(_f64(model), _f64(tr), _f64(task), jnp.asarray(w_v, jnp.float64), s.ridge, s.n_positivity,
                     s.max_contacts)
        return float(f), float(v)


def _assert_same_optimum(merged, case, union, v_tol=1e-4):
    """The merged critic solves the union's batch QP: feasible on every row, the batch's objective,
    and V within ``v_tol`` of the batch's (the QP is nearly an LP: flat near its optimum, so the
    interior point's 1e-7 tolerance fixes the objective to ~1e-8 but V only to ~1e-5)."""
    f_b, viol_b = _qp_value(case["model0"], union, case["task"], case["s"], case["batch"].w_v)
    f_m, viol_m = _qp_value(case["model0"], union, case["task"], case["s"], merged.w_v)
    assert viol_m < 1e-6 and viol_b < 1e-6, (viol_m, viol_b)
    assert abs(f_m - f_b) < 1e-7 * abs(f_b), (f_m, f_b)
    err, vmax = _vrel(merged, case["batch"], union.x)
    assert vmax > 1.0 and err < v_tol, err
    return err


def _vrel(a, b, x):
    with jax.enable_x64(True):
        va, vb = np.asarray(_f64(a).value(_f64(x))), np.asarray(_f64(b).value(_f64(x)))
    return np.max(np.abs(va - vb)) / np.max(np.abs(vb)), np.max(np.abs(vb))


def test_merged_critic_is_the_batch_maximal_subsolution_on_the_union(case):
    old, new, task, s = case["old"], case["new"], case["task"], case["s"]
    mem = CL.memory_from_fit(case["fitted"], old, task, s)
    merged, mem2, info = CL.merge(mem, case["fitted"], new, task, s, working_set=600, tol=TOL)
    assert bool(info["qp_converged"]) and bool(info["certified"])
    assert int(info["qp_rounds"]) >= 1 and float(info["rows"]) == old.x.shape[0] + new.x.shape[0]
    union = _cat(old, new)
    _assert_same_optimum(merged, case, union)
    # the new data moved the solution (the comparison has power): the old fit is far off
    assert _vrel(case["fitted"], case["batch"], union.x)[0] > 1e-2
    # the memory carries the union's objective and counts exactly
    assert float(mem2.count) == union.x.shape[0]
    assert int(jnp.sum(mem2.contact_valid)) == int(jnp.sum(union.terminated))


@pytest.mark.parametrize("frac,binds", [(0.6, False), (0.1, True)])
def test_pruned_memory_agrees_where_its_dropped_rows_stay_slack_and_never_certifies_a_wrong_answer(case, frac, binds):
    """Keep the ``frac`` of the old rows nearest to binding. At 0.6 every dropped row stays slack at
    the union's optimum (checked with the old data): KKT says the merge is the batch solution. At
    0.1 some bind: the merge is then wrong, and its certificate must say so."""
    old, new, task, s = case["old"], case["new"], case["task"], case["s"]
    slack_old = _unit_slack(case["model0"], old, task, case["fitted"].w_v)
    slack_batch = _unit_slack(case["model0"], old, task, case["batch"].w_v)
    union = _cat(old, new)
    K = int(frac * old.x.shape[0])
    mem = CL.memory_from_fit(case["fitted"], old, task, s, capacity=K)
    assert mem.capacity == K and int(jnp.sum(mem.kept_valid)) == K
    kept = np.zeros(old.x.shape[0], bool)
    kept[np.argsort(slack_old, kind="stable")[:K]] = True
    # the memory's bound on the dropped rows' slack holds at the old mean
    assert np.min(slack_old[~kept]) >= np.min(np.asarray(mem.dropped_slack)) - 1e-9
    merged, _, info = CL.merge(mem, case["fitted"], new, task, s, tol=TOL)
    assert bool(np.min(slack_batch[~kept]) <= 1e-6) == binds  # the case is the one named
    if not binds:  # KKT: the dropped rows do not bind at the union's optimum
        _assert_same_optimum(merged, case, union)
    else:  # they bind: the merge is wrong, and must not say it is exact
        err, _ = _vrel(merged, case["batch"], union.x)
        assert err > 1e-3 and not bool(info["certified"]), err
    if bool(info["certified"]):
        _assert_same_optimum(merged, case, union)


def test_merged_actor_is_the_batch_actor_on_the_union(case):
    old, new, task, s = case["old"], case["new"], case["task"], case["s"]
    mem = CL.memory_from_fit(case["fitted"], old, task, s)
    # the actor's statistics alone: with the batch critic, the merged normal equations give the batch actor
    @eqx.filter_jit
    def actor(mem, m64, new, t64, cg_iters):
        gram, rhs0, cross, _ = CL._actor_stats(m64, new, t64, mem.n_basis)
        gram, rhs0, cross = mem.actor_gram + gram, mem.actor_rhs0 + rhs0, mem.actor_cross + cross
        return CL._actor_fit(m64, gram, rhs0, cross, mem.stencil, m64.w_v, new, t64, cg_iters)[0]

    with jax.enable_x64(True):
        m64, t64 = _f64(case["batch"]), _f64(task)
        mu_u = actor(mem, m64, _f64(new), t64, s.actor_cg_iters)
    ref = np.asarray(case["batch"].w_u)
    np.testing.assert_allclose(np.asarray(mu_u), ref, atol=1e-9 * np.max(np.abs(ref)))
    # and end to end: the merged actor is the union's actor of the merged critic (to round-off), so it
    # agrees with the batch actor as far as the two critics agree at the QP's tolerance (the actor's
    # target is linear in the critic head; measured up to 1.1e-4 of max |w_u| where V agreed to 1e-4)
    merged, _, _ = CL.merge(mem, case["fitted"], new, task, s, working_set=600, tol=TOL)
    with jax.enable_x64(True):
        of_merged = actor(mem, _f64(merged), _f64(new), t64, s.actor_cg_iters)
    np.testing.assert_allclose(np.asarray(merged.w_u), np.asarray(of_merged), atol=1e-6 * np.max(np.abs(ref)))
    np.testing.assert_allclose(np.asarray(merged.w_u), ref, atol=3e-4 * np.max(np.abs(ref)))
    # the conjugate-gradient solve (the B-spline default) runs the batch's own iteration
    with jax.enable_x64(True):
        ref_cg = eqx.filter_jit(lambda m, tr, t: actor_linear(m, tr, t, 30, max_points=10**6)[0])(
            m64, _f64(_cat(old, new)), t64)
        mu_cg = actor(mem, m64, _f64(new), t64, 30)
    np.testing.assert_allclose(np.asarray(mu_cg), np.asarray(ref_cg), atol=1e-8 * float(jnp.max(jnp.abs(ref_cg))))


def test_sequential_information_is_the_batch_information_on_the_union(case):
    old, new, task, s = case["old"], case["new"], case["task"], case["s"]
    model = case["fitted"]
    rng = np.random.default_rng(0)
    n_old, n_new = 0.5 + rng.random(old.x.shape[0]), 0.5 + rng.random(new.x.shape[0])
    mem = CL.memory_from_fit(model, old, task, s)
    mem = CL.add_information(mem, model, old, task, n_old, 0.01, s0=2.0)
    mem = CL.add_information(mem, model, new, task, n_new, 0.01)
    with jax.enable_x64(True):
        m64 = _f64(model)
        union = _f64(_cat(old, new))
        info, eta, _ = eqx.filter_jit(_critic_information)(m64, union, m64.policy(union.x), _f64(task),
                                                            jnp.asarray(np.concatenate([n_old, n_new])),
                                                            jnp.float64(0.01), jnp.float64(2.0))
        d_seq, d_batch = np.asarray(mem.information.dense()), np.asarray(info.dense())
    np.testing.assert_allclose(d_seq, d_batch, rtol=1e-10, atol=1e-10 * np.max(np.abs(d_batch)))
    np.testing.assert_allclose(np.asarray(mem.eta), np.asarray(eta), atol=1e-10 * float(jnp.max(jnp.abs(eta))))
    # one batch only is not the union's (the test can tell them apart)
    assert np.max(np.abs(d_seq - np.asarray(CL.add_information(
        CL.memory_from_fit(model, old, task, s), model, old, task, n_old, 0.01, s0=2.0).information.dense()))) > 1.0


def test_bad_input_is_refused_naming_the_field(case):
    old, new, task, s = case["old"], case["new"], case["task"], case["s"]
    mem = CL.memory_from_fit(case["fitted"], old, task, s)
    other = BSplineModel.on_disc(4.0, 0.5, smoothness=1e-3)
    with pytest.raises(ValueError, match="n_basis"):
        CL.merge(mem, other, new, task, s)
    same_n = BSplineModel(case["model0"].lo, case["model0"].spacing, case["model0"].shape, degree=2)
    with pytest.raises(ValueError, match="stencil"):
        CL.merge(mem, same_n, new, task, s)
    with pytest.raises(ValueError, match="field xdot has 3 non-finite"):
        CL.merge(mem, case["fitted"], new._replace(xdot=new.xdot.at[:3, 0].set(jnp.nan)), task, s)
    with pytest.raises(ValueError, match="field cost has dtype int32"):
        CL.merge(mem, case["fitted"], new._replace(cost=new.cost.astype(jnp.int32)), task, s)
    with pytest.raises(ValueError, match="memory's dtype is float32"):
        CL.merge(jax.tree.map(lambda a: a.astype(jnp.float32) if eqx.is_inexact_array(a) else a, mem),
                 case["fitted"], new, task, s)
    with pytest.raises(ValueError, match="discount"):
        CL.merge(mem, case["fitted"], new, Task(task.cost, jnp.float32(0.2)), s)
    with pytest.raises(ValueError, match="max_contacts"):
        CL.merge(mem, case["fitted"], new, task, replace(s, max_contacts=100))
    with pytest.raises(ValueError, match="actor"):
        CL.memory_from_fit(case["fitted"], old, task, replace(s, actor="lm"))
    with pytest.raises(ValueError, match="noise"):
        CL.add_information(mem, case["fitted"], new, task, np.zeros(new.x.shape[0]), 0.01, s0=2.0)
