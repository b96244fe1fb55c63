#!/usr/bin/env bash
# How configs/sim-model.json was made: the controller's CRPI model identified from the simulated plant's
# own recorded data (the plant is Bouc–Wen with every effect on; the controller never sees its
# equations). A sweep of the paper's dynamic excitation (2–110 Hz) with a slow load, and steady sines at
# the paper's test frequencies (5, 20, 50, 100 Hz) with a load of the same frequency; the input delay of
# the amplifier/sensor chain is searched. Run from the repository root; takes about half a minute.
set -euo pipefail
out=${1:-configs/sim-model.json}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
rtloop simulate configs/sim.toml --excitation tv_sine --freq-hz 2 --f1-hz 110 --sweep-s 4 --duration 12 \
  --load sine --load-amplitude-v 50 --load-offset-v 50 --load-freq-hz 3.7 --out "$tmp/sweep.csv"
for f in 5 20 50 100; do
  rtloop simulate configs/sim.toml --excitation sine --freq-hz "$f" --duration 3 \
    --load sine --load-amplitude-v 50 --load-offset-v 50 --load-freq-hz "$f" --load-phase-deg 0 \
    --out "$tmp/sine-$f.csv"
done
rtloop identify "$tmp"/sweep.csv "$tmp"/sine-*.csv --model crpi --window 0.5:12 --delay-s auto --out "$out"
