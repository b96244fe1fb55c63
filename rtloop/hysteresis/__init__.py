"""Hysteresis models of the paper's section II: play operator (1), PI (2), rate-dependent PI (3)–(4),
load branch (8), coupling network (9), CRPI (10), and the inverse (27)–(29). Pure numerics: depends on
nothing else of rtloop."""
