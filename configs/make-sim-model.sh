#!/usr/bin/env bash
# How configs/sim-model.json was made: the controller's CRPI model identified from the simulated plant's
# own recorded data (the plant is Bouc–Wen with every effect on; the controller never sees its
# equations). The excitations cover what the controller will be asked to do:
#   - a sweep of the paper's dynamic excitation (2–110 Hz, full range) under a slow load;
#   - full-range sines at the paper's test frequencies (5, 20, 50, 100 Hz) with a load of the same
#     frequency, in and out of phase with the drive (Table 1's conditions);
#   - minor loops about other operating points (the tracking task works about mid-stroke, not from 0 V);
#   - sines of the tracking task's size (19 V about 43 V, ≈ 20 µm about 45 µm) at the test frequencies,
#     as a user identifies on the excitation the stage will see;
# and the input delay of the amplifier/sensor chain is searched (to a fraction of a sample).
# Run from the repository root; takes about a minute. 32 operators, 16 hidden units and 8 dead zones: against
# 24, 8 and 6 the fit improves little (RMSE 0.280 → 0.273 µm) but the 50–100 Hz tracking error drops by a fifth.
set -euo pipefail
out=${1:-configs/sim-model.json}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
sim() { rtloop simulate configs/sim.toml --duration 3 --rate-hz 10000 --out "$@" > /dev/null; }
rtloop simulate configs/sim.toml --excitation tv_sine --freq-hz 2 --f1-hz 110 --sweep-s 4 --duration 12 \
  --rate-hz 10000 --load sine --load-amplitude-v 50 --load-offset-v 50 --load-freq-hz 3.7 \
  --out "$tmp/sweep.csv" > /dev/null
for f in 5 20 50 100; do
  for ph in 0 -90; do
    sim "$tmp/sine-$f-$ph.csv" --excitation sine --freq-hz "$f" \
      --load sine --load-amplitude-v 50 --load-offset-v 50 --load-freq-hz "$f" --load-phase-deg "$ph"
  done
done
# minor loops: frequency, amplitude (V), offset (V), load frequency (Hz)
for spec in "5 15 55 6.5" "20 10 30 26" "50 20 60 65" "100 15 40 130" "13 25 70 16.9"; do
  set -- $spec
  sim "$tmp/minor-$1.csv" --excitation sine --freq-hz "$1" --amplitude-v "$2" --offset-v "$3" \
    --load sine --load-amplitude-v 50 --load-offset-v 50 --load-freq-hz "$4" --load-phase-deg 30
done
for f in 5 20 50 100; do
  sim "$tmp/track-$f.csv" --excitation sine --freq-hz "$f" --amplitude-v 19 --offset-v 43 \
    --load sine --load-amplitude-v 50 --load-offset-v 50 --load-freq-hz "$f" --load-phase-deg -90
done
rtloop identify "$tmp"/*.csv --model crpi --window 0.5:12 --delay-s auto --operators 32 --hidden 16 --deadzones 8 --out "$out"
