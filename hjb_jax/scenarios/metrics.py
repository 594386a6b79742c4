"""Scores of a batch of episodes: success, collisions, CBF violations (what ``hjb-compose`` reports)."""

from __future__ import annotations

from typing import Any

import numpy as np

from hjb_jax.scenarios.rollout import Episode
from hjb_jax.scenarios.street import COLLISION, RUNNING, SUCCESS

__all__ = ["cbf_violations", "episode_metrics"]


def cbf_violations(ep: Episode, c: np.ndarray, dt: float, tol: float) -> np.ndarray:
    """Per step, whether the discrete CBF condition failed; (B, T-1) bool.

    Step ``k`` (with step ``k+1`` also taken) fails when some obstacle ``j``
    active at both ``k`` and ``k+1`` has ``h_{k+1} < (1 - c_j dt) h_k - tol``: the
    forward-Euler form of ``hdot >= -c h``, on the controller's own ``h``.
    """
    h, a, alive = np.asarray(ep.h), np.asarray(ep.active), np.asarray(ep.alive)
    both = a[:, :-1] & a[:, 1:] & alive[:, 1:, None]
    bad = h[:, 1:] < (1.0 - np.asarray(c) * dt) * h[:, :-1] - tol
    return np.any(both & bad, axis=-1) & alive[:, 1:]


def episode_metrics(ep: Episode, c, dt: float, cbf_tol: float = 1e-2) -> dict[str, Any]:
    """Success / collision / timeout rates and safety statistics of a batch of episodes.

    Keys: episodes, success_rate, collision_rate, timeout_rate, min_clearance
    (smallest agent-car gap over all episodes and steps), mean_min_clearance
    (mean over episodes of each episode's smallest gap), mean_steps_to_goal
    (successful episodes; None if none), cbf_violation_rate (see
    :func:`cbf_violations`; over steps whose successor was taken), cbf_tol,
    infeasible_rate (QP reported infeasible, over steps taken), and the deadlock rule's
    counts (``deadlock=tangent``): deadlock_steps (steps it fired), deadlock_episodes
    (episodes where it fired) and deadlock_resolved (of those, the ones that reached the goal);
    and the risk rows' relaxation (``risk.kappa > 0``, ``ComposeInfo.risk_scale``):
    risk_relaxed_rate (steps taken whose tightening had to be relaxed, share < 1),
    risk_scale_mean (the share kept, over steps taken) and risk_relaxed_episodes.
    """
    status = np.asarray(ep.status)
    B = status.shape[0]
    alive = np.asarray(ep.alive)
    # clearance index k+1 belongs to step k; index 0 is the start
    clear = np.asarray(ep.clearance)
    mask = np.concatenate([np.ones((B, 1), bool), alive], axis=1)
    cl = np.where(mask, clear, np.inf)
    per_ep = cl.min(axis=1)
    succ = status == SUCCESS
    viol = cbf_violations(ep, c, dt, cbf_tol)
    n_pairs = int(alive[:, 1:].sum())
    feas = np.asarray(ep.feasible)
    steps = np.asarray(ep.steps)
    return {
        "episodes": int(B),
        "success_rate": float(succ.mean()),
        "collision_rate": float((status == COLLISION).mean()),
        "timeout_rate": float((status == RUNNING).mean()),
        "min_clearance": float(per_ep.min()),
        "mean_min_clearance": float(per_ep.mean()),
        "mean_steps_to_goal": float(steps[succ].mean()) if succ.any() else None,
        "cbf_violation_rate": float(viol.sum() / max(n_pairs, 1)),
        "cbf_tol": float(cbf_tol),
        "infeasible_rate": float((~feas & alive).sum() / max(int(alive.sum()), 1)),
        **_deadlocks(ep, succ),
        **_risk(ep),
    }


def _risk(ep: Episode) -> dict[str, Any]:
    if ep.risk_scale is None:
        return {}
    t, alive = np.asarray(ep.risk_scale), np.asarray(ep.alive)
    relaxed = (t < 1.0) & alive
    n = max(int(alive.sum()), 1)
    return {"risk_relaxed_rate": float(relaxed.sum() / n), "risk_scale_mean": float(np.where(alive, t, 0.0).sum() / n),
            "risk_relaxed_episodes": int(relaxed.any(axis=1).sum())}


def _deadlocks(ep: Episode, succ: np.ndarray) -> dict[str, int]:
    if ep.deadlock is None:
        return {}
    fired = np.asarray(ep.deadlock).any(axis=1)
    return {"deadlock_steps": int(np.asarray(ep.deadlock).sum()), "deadlock_episodes": int(fired.sum()),
            "deadlock_resolved": int((fired & succ).sum())}
