"""Baselines the composed primitives are compared with (MATH.md section 7): brax and SB3 PPO,
and the element task's brax and gymnasium faces.

Layer 9: imports the library and ``config`` (the gymnasium face validates its keyword arguments there).
"""


def train_baseline(cfg, built, progress: bool = True):
    """``trainer.rule = ppo`` (brax) or ``sb3_ppo``: ``(PPOModel, history)`` for ``runs.pipeline.run``.

    ``built`` is ``hjb_jax.config.build(cfg)``: its reference (the one rule every learner is
    measured by) gives the checkpoint metrics.
    """
    import equinox as eqx
    import jax.numpy as jnp

    from hjb_jax.config import build_env

    env_params = build_env(cfg, built.shape, exploring=False)  # actions bounded by u_max ...
    bound = cfg.trainer.ppo.action_bound
    if bound is not None:  # ... or by trainer.ppo.action_bound
        env_params = eqx.tree_at(lambda e: e.u_bound, env_params, jnp.float32(bound))
    refgrid = None if built.reference is None else built.reference.on_grid(built.shape, built.eval_radius)
    if cfg.trainer.rule == "ppo":
        from hjb_jax.baselines.ppo import train_ppo

        return train_ppo(cfg.trainer.ppo, env_params, cfg.discount, cfg.seed, refgrid, progress=progress)
    from hjb_jax.baselines.sb3 import train_sb3

    return train_sb3(cfg.trainer.ppo, env_params, cfg.discount, cfg.seed, refgrid, progress=progress)
