"""Driver round-trip latency, the highest loop rate each driver sustains, and the GCS virtual device's
request/response rate — the same run as ``rtloop bench drivers``.

    python benchmarks/bench_drivers.py [--quick] [--json]
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rtloop.bench.drivers import main

if __name__ == "__main__":
    raise SystemExit(main())
