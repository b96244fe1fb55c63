"""Start-up of a 1 s run of the default rig (issue 16): ``rtloop run --duration 1 --json``, wall time from
spawn to exit, for this tree and for baseline trees run alternately in the same session (this machine is
shared: only same-run ratios mean anything). Warm by default; ``--cold`` gives each run an empty numba
cache, as a fresh clone has (what it compiles is then most of the time).

    python benchmarks/bench_startup.py --rounds 7 --baseline /path/to/a/checkout-of-an-older-commit
    python benchmarks/bench_startup.py --cold --rounds 3 --baseline /path/to/it

Each tree runs from its own source folder (``PYTHONPATH``) with this interpreter and its packages; the
first run of each tree fills numba's cache (a folder per source state, ``rtloop.jitcache``) and is not
counted. ``PYTHONDONTWRITEBYTECODE`` is left as the environment has it (this VM sets it, so every module
of an editable checkout is compiled at each start); ``--pyc`` unsets it.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def one_start(tree: Path, env: dict[str, str], cold: bool = False) -> float:
    """Wall seconds of one ``rtloop run --duration 1 --json`` from ``tree`` (``cold``: with an empty numba
    cache of its own, removed afterwards); raises when the run fails."""
    with tempfile.TemporaryDirectory(prefix="rtloop-cold-") as empty:
        run_env = dict(env, PYTHONPATH=str(tree))
        if cold:
            run_env.pop("RTLOOP_JITCACHE_DIR", None)
            run_env["NUMBA_CACHE_DIR"] = empty
        t0 = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-m", "rtloop", "run", "--duration", "1", "--json"],
            env=run_env,
            cwd=tree,
            capture_output=True,
            text=True,
        )
        wall = time.perf_counter() - t0
    if proc.returncode != 0 or json.loads(proc.stdout).get("outcome") != "ok":
        raise SystemExit(f"{tree}: the run failed (exit {proc.returncode}): {proc.stderr.strip()[-300:]}")
    return wall


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5, help="timed runs per tree (default 5)")
    ap.add_argument("--baseline", type=Path, action="append", default=[], help="another source tree")
    ap.add_argument("--pyc", action="store_true", help="let Python write .pyc files (unset the VM's ban)")
    ap.add_argument("--cold", action="store_true", help="each run from an empty numba cache (a fresh clone)")
    ap.add_argument("--json", action="store_true", help="one JSON object on stdout")
    args = ap.parse_args()
    env = dict(os.environ)
    if args.pyc:
        env.pop("PYTHONDONTWRITEBYTECODE", None)
    trees = [ROOT, *[b.resolve() for b in args.baseline]]
    if not args.cold:
        for tree in trees:
            one_start(tree, env)  # fills numba's cache of this source state
    walls: dict[str, list[float]] = {str(t): [] for t in trees}
    loads = [os.getloadavg()[0]]
    for _ in range(args.rounds):
        for tree in trees:
            walls[str(tree)].append(one_start(tree, env, args.cold))
        loads.append(os.getloadavg()[0])
    out = {
        "rounds": args.rounds,
        "cold": args.cold,
        "load_1min": [min(loads), max(loads)],
        "trees": {t: {"median_s": statistics.median(w), "runs_s": w} for t, w in walls.items()},
    }
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    base = statistics.median(walls[str(ROOT)])
    kind = "cold (empty numba cache)" if args.cold else "warm"
    print(f"{kind} start of a 1 s run, {args.rounds} rounds, load {min(loads):.1f}-{max(loads):.1f}")
    for t, w in walls.items():
        med = statistics.median(w)
        runs = ", ".join(f"{x:.2f}" for x in w)
        print(f"  {t}: median {med:.2f} s ({med / base:.2f}x this tree) [{runs}]")
    return 0


if __name__ == "__main__":
    sys.exit(main())
