"""The sim-to-real gap: where the twin and the data disagree, which unmodelled effect explains it, and how
much of the gap it closes on held-out data (DESIGN, Vocabulary of unmodelled effects)."""
