"""The element task: shapes, the agent's dynamics relative to the element, the cost, the env.

Layer 1: imports only layer 0 (``hjb_jax.checks``).
"""
