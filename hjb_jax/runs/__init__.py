"""One training run end to end (``pipeline``) and its train-state checkpoints.

Layer 10: imports the library, ``config`` and ``baselines``.
"""
