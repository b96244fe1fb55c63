"""Issue 14's time target: one 20 s self-test recording at 5 kHz diagnosed with the default ``local:2``
workers (``rtloop.app.diagnose.diagnose_traces`` on ``make_case(truth, seed)`` of
``rtloop.diagnose.selftest``), for a single effect and a pair, against a baseline checkout in the same run.

    python benchmarks/bench_diagnose_time.py --cases creep,creep+sensor_delay --rounds 3 \\
        --first-seed 3000 --python /work/base-14/.venv/bin/python

Each timing is a fresh process of each interpreter (``--python``, repeatable; this one first), the
interpreters alternating within a round so that both see the same load; a short warm-up case per
interpreter compiles the numba kernels into its cache first. It prints every run (wall time, and the CPU
time of the process and its workers) with the verdict (effects, shrink, unexplained share) and the load
average, then the medians per case and interpreter.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

CHILD = r"""
import json, sys, time
from rtloop.app.diagnose import diagnose_traces
from rtloop.diagnose.run import Options
from rtloop.diagnose.selftest import make_case, selftest_twin
truth, seed, duration = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
case, traces = make_case(truth, seed, duration)
t0 = time.perf_counter()
d = diagnose_traces(traces, Options(twin=selftest_twin(), progress=False))
dt = time.perf_counter() - t0
v = d.result["verdict"]
print(json.dumps({"seconds": dt, "effects": v["effects"], "shrink_pct": v["shrink_pct"],
                  "unexplained_pct": v["unexplained_pct"]}))
"""


def run_one(python: str, truth: str, seed: int, duration_s: float) -> dict[str, Any]:
    """One diagnosis in a fresh process of ``python``: its time, the CPU time of it and its workers
    (case generation included; far less sensitive to other jobs' load than the wall time) and verdict."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    out = subprocess.run(
        [python, "-c", CHILD, truth, str(seed), str(duration_s)],
        check=True,
        capture_output=True,
        text=True,
    )
    res: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    res["cpu_s"] = after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime
    res["load"] = os.getloadavg()[0]
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default="creep,creep+sensor_delay", help="truths, comma-separated")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--first-seed", type=int, default=3000)
    ap.add_argument("--seeds", type=int, default=1, help="seeds per case (first-seed on)")
    ap.add_argument("--python", action="append", default=[], help="a further interpreter (a baseline)")
    ap.add_argument("--no-self", action="store_true", help="time only the --python interpreters")
    ap.add_argument("--no-warmup", action="store_true")
    ap.add_argument("--out", type=Path, default=None, help="write every run as JSON here")
    a = ap.parse_args()
    pythons = ([] if a.no_self else [sys.executable]) + a.python
    cases = [(t, a.first_seed + i) for t in a.cases.split(",") for i in range(a.seeds)]
    if not a.no_warmup:
        for py in pythons:
            run_one(py, cases[0][0], cases[0][1], 1.0)
    runs: list[dict[str, Any]] = []
    for rnd in range(a.rounds):
        for truth, seed in cases:
            order = pythons if rnd % 2 == 0 else pythons[::-1]
            for py in order:
                r = run_one(py, truth, seed, 20.0)
                r.update(python=py, truth=truth, seed=seed, round=rnd)
                runs.append(r)
                print(
                    f"round {rnd} {truth}:{seed} {py}: {r['seconds']:.1f} s (CPU {r['cpu_s']:.0f} s)  "
                    f"load {r['load']:.2f}  "
                    f"{'+'.join(r['effects']) or '-'} shrink {r['shrink_pct']:.3f} "
                    f"unexplained {r['unexplained_pct']:.3f}",
                    flush=True,
                )
    print("\nmedians (s):")
    for truth, seed in cases:
        for py in pythons:
            mine = [r for r in runs if r["python"] == py and r["truth"] == truth and r["seed"] == seed]
            ts = [r["seconds"] for r in mine]
            cpu = [r["cpu_s"] for r in mine]
            loads = [r["load"] for r in mine]
            print(
                f"  {truth}:{seed}  {py}: median {statistics.median(ts):.1f}  runs "
                f"{', '.join(f'{t:.1f}' for t in ts)}  CPU median {statistics.median(cpu):.0f}  "
                f"load {min(loads):.1f}-{max(loads):.1f}"
            )
    if a.out is not None:
        a.out.write_text(json.dumps(runs, indent=1))


if __name__ == "__main__":
    main()
