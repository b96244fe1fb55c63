"""Runtime: clocks, the fixed-rate loop, the jitter monitor, the safety supervisor and the daemon."""
