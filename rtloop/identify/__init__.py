"""Identification: thresholds (11), bounded least squares for the weights (12), coupling-network training."""
