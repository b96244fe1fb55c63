"""The fixed-rate read/write loop the driver tests run against a virtual device (absolute deadlines on the
wall clock, as the daemon's real-time clock keeps them)."""

from __future__ import annotations

import math
import time

from drivers.base import Driver


def square_wave_loop(
    driver: Driver, ticks: int, period_s: float = 1e-3, high_v: float = 80.0, low_v: float = 10.0
) -> list[tuple[float, float, float, float]]:
    """``high_v`` and ``low_v`` alternating every 100 ticks; at the end of each half period, when the
    stage has settled: (commanded V, x µm, F N, the device's own voltage reading V or nan)."""
    settled = []
    deadline = time.monotonic()
    u = 0.0
    for k in range(ticks):
        m = driver.read()
        if k % 100 == 99:
            settled.append((u, m.x_um, m.f_n, float(getattr(driver, "u_measured_v", math.nan))))
        u = high_v if (k // 100) % 2 == 0 else low_v
        driver.write(u)
        deadline += period_s
        delay = deadline - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    return settled
