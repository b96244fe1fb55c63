"""Telemetry: recordings of runs (native msgpack, CSV, NPZ) and the measured traces read back from them."""
