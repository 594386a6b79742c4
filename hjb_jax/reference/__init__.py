"""Reference solutions of the element HJB (MATH.md section 4): exact, semi-analytic and grid.

Layer 2: imports ``element`` only.
"""
