#!/usr/bin/env bash
# How configs/sim-model.json was made: `rtloop commission` on this rig. Its identification excitation is
# designed from the rig's limits and band (rtloop.app.design) and holds none of the signals that score the
# model and the controller (`rtloop bench paper`: fixed-frequency sines with the load locked to them):
#   - from rest to the reference's operating point (41 ± 18 V), a log sweep 3.75 → 150 Hz and a
#     multisine of the reference's size about it (the memory the controller's inverse starts from);
#   - an amplitude ladder about mid-range (3.75 Hz, rungs 0.1 … 1 … 0.15 of ±57 V), minor loops below and
#     above mid-range, a pseudo-random staircase of band-limited steps, a ±46 V log sweep to 150 Hz and a
#     10-component multisine over the band (no component within 4 % of 5, 20, 50, 100 Hz or multiples);
#   - the load stack on its own multisine over the band, never locked to the drive;
# played into the simulated plant (seed 0; every effect on); the CRPI family identified on the whole record
# (pi, rdpi, crpi: 32 operators, 8 dead zones, 8 hidden units, the input delay searched up to 1 ms); the
# member the MRAC runs chosen by tracking on the tune sweep (pi: 0.107 µm against rdpi 0.43, crpi 0.46).
# The same run chose the gains written into sim.toml (`rtloop tune configs/sim.toml --criterion tracking`
# repeats that search alone). With the delay compensation (2026-12-16) the gains, delay_lag_s and
# delay_filter_s in sim.toml are that `rtloop tune` line's on the shipped model: this script's commissioning
# now identifies a model a little off the shipped one (thresholds and breakpoints within 0.4 V), which was
# kept; its own search (before delay_filter_s existed) picked the same k = 4000, s = 480, delay_lag_s =
# -9e-5. Run from the repository root; 1–4 minutes on 2 cores.
set -euo pipefail
out=${1:-configs/sim-model.json}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
rtloop commission configs/sim.toml --out "$tmp/commission" > "$tmp/summary.txt"
cp "$tmp/commission/model.json" "$out"
cat "$tmp/summary.txt"
