"""The element task: shapes, the agent's dynamics relative to the element, the cost, the env.

Layer 1: imports nothing of hjb_jax above it.
"""
