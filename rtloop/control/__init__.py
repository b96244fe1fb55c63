"""Control: the reference model (35), the MRAC law (18)–(26) with inverse-CRPI feedforward, baselines.

``rtloop.control.mrac`` (MRAC and the feedforward baseline), ``rtloop.control.pid`` (PID baseline),
``rtloop.control.reference`` (reference models), ``rtloop.control.build`` (from a rig file),
``rtloop.control.tune`` (the paper's gain search). Nothing is imported here, so that loading a rig file
does not compile the controller's kernels.
"""
