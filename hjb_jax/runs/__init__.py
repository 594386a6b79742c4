"""One training run end to end (``pipeline``) and its train-state checkpoints.

Layer 9: imports the library and ``config``.
"""
