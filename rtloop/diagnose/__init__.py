"""The sim-to-real gap: where it lies, which unmodelled effect causes it, how far adding it shrinks it."""
