"""Learning a primitive: the HJB terms (Eq. (6)), solvers, update rules and the training program.

Layer 3: imports ``element`` and ``models`` (and layer 0).
"""
