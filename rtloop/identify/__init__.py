"""Identification: thresholds (11), bounded least squares for the weights (12), coupling-network training."""

TRAIN_METHODS: tuple[str, ...] = ("lbfgs", "sdbp")
"""Coupling-network trainers (:mod:`rtloop.identify.network`): quasi-Newton (default) and the paper's SDBP."""
