"""Baselines the composed primitives are compared with (MATH.md section 7)."""
