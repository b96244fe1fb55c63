"""Rig files: valid ones load, bad ones give one line naming the file and the field, exit 2."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rtloop.config import load_rig
from rtloop.errors import BadInputError
from tests.conftest import CONFIGS, run_cli


def test_default_rig_loads() -> None:
    rig = load_rig(CONFIGS / "sim.toml")
    assert rig.config.driver.kind == "sim"
    assert rig.config.loop.duration_s is not None  # the quickstart must return by itself


def test_override_sets_nested_key() -> None:
    rig = load_rig(CONFIGS / "sim.toml", ["loop.period_s=0.0005", 'reference.kind="triangle"'])
    assert rig.config.loop.period_s == 0.0005
    assert rig.config.reference.kind == "triangle"


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("[loop]\nperiod_s = -0.001\n", "loop.period_s"),
        ("[loop]\nperiod_s = 'fast'\n", "loop.period_s"),
        ("[loop]\nperoid_s = 0.001\n", "loop.peroid_s"),
        ("[safety]\nu_min_v = 10\nu_max_v = 5\n", "safety"),
        ("[driver]\nkind = 'warp'\n", "driver.kind"),
        ("[driver]\nkind = 'sim'\nbogus = 1\n", "driver.bogus"),
        ("[reference]\nkind = 'sine'\nfreq_hz = 0\n", "reference.freq_hz"),
        ("[loop\nperiod_s = 1\n", "TOML syntax"),
    ],
)
def test_bad_rig_names_file_and_field(tmp_path: Path, text: str, field: str) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(BadInputError) as ei:
        load_rig(p)
    msg = str(ei.value)
    assert str(p) in msg and field in msg
    assert "\n" not in msg


def test_cli_bad_rig_exit_2_one_line(tmp_path: Path) -> None:
    p = tmp_path / "bad.toml"
    p.write_text("[loop]\nperiod_s = -1\n")
    r = run_cli("config", "check", str(p))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "loop.period_s" in lines[0] and str(p) in lines[0]
    assert "Traceback" not in r.stderr


def test_cli_missing_file_exit_2() -> None:
    r = run_cli("config", "check", "no/such/rig.toml")
    assert r.returncode == 2 and "no/such/rig.toml" in r.stderr


def test_schema_is_json() -> None:
    r = run_cli("config", "schema", "--json")
    assert r.returncode == 0
    schema = json.loads(r.stdout)
    assert "loop" in schema["properties"]
