"""Baselines the composed primitives are compared with (MATH.md section 7)."""


def train_baseline(cfg, shape, progress: bool = True):
    """``trainer.rule = ppo`` (brax) or ``sb3_ppo``: ``(PPOModel, history)`` for ``pipeline.run``."""
    import equinox as eqx
    import jax.numpy as jnp

    from hjb_jax.config import schema as C

    env_params = C.build_env(cfg, shape, exploring=False)  # actions bounded by u_max ...
    bound = cfg.trainer.ppo.action_bound
    if bound is not None:  # ... or by trainer.ppo.action_bound
        env_params = eqx.tree_at(lambda e: e.u_bound, env_params, jnp.float32(bound))
    if cfg.trainer.rule == "ppo":
        from hjb_jax.baselines.ppo import train_ppo

        return train_ppo(cfg, env_params, shape, progress=progress)
    from hjb_jax.baselines.sb3 import train_sb3

    return train_sb3(cfg, env_params, shape, progress=progress)
