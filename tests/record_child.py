"""A recording run in a child process, for the SIGKILL test: the fake stage on the real clock, run until
killed. Usage: python tests/record_child.py RIG.toml RECORDING STATUS_FILE"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rtloop.config import load_rig
from rtloop.runtime.clock import RealtimeClock
from rtloop.runtime.daemon import Daemon
from tests.fakes import FakeStage, Proportional


def main() -> int:
    rig_path, rec, status = sys.argv[1:4]
    rig = load_rig(rig_path)
    clock = RealtimeClock(rig.config.loop.spin_s)
    from drivers.base import DriverContext

    driver = FakeStage(context=DriverContext(now=clock.now_s))
    _summary, code = Daemon(
        rig, driver, Proportional(), clock, record_path=Path(rec), status_file=Path(status)
    ).run()
    return code


if __name__ == "__main__":
    sys.exit(main())
