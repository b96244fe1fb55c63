"""Control: the reference model (35), the MRAC law (18)–(26) with inverse-CRPI feedforward, baselines."""
