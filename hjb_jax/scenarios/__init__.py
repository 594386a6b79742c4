"""Scenes for the composed navigator: the street crossing, closed-loop rollouts, metrics.

Layer 6: imports ``element`` and ``compose``.
"""
