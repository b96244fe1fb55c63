"""Shared test fixtures."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parent / "data"
REAL_CSV = DATA / "piezo_150v_1hz.csv"
CONFIGS = ROOT / "configs"


def run_cli(*args: str, timeout: float = 120.0, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    """``rtloop ARGS`` in a subprocess (``python -m rtloop``, so it works installed or from the tree)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run(
        [sys.executable, "-m", "rtloop", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd or ROOT,
        env=env,
    )


@pytest.fixture
def cli() -> object:
    return run_cli


@pytest.fixture(scope="session")
def fake_comedi(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The fake ``libcomedi.so.0`` (``tests/fake_comedi_lib.py``), built once; skips without ``cc``."""
    from tests.fake_comedi_lib import build_or_skip  # imported here: conftest needs nothing of it up front

    return build_or_skip(tmp_path_factory.mktemp("fake_comedi"))
