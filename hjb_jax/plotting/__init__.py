"""Figures: a primitive's value and policy (``primitive``).

Layer 7: imports ``primitive`` and ``scenarios``; matplotlib loads on first use.
"""
