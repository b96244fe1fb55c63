"""``rtloop bench paper --json``: the keys issue 5 names, rows beside the paper's figures
(no speed asserts)."""

from __future__ import annotations

import json
import math

from tests.conftest import run_cli


def test_bench_paper_quick_has_the_contract_keys() -> None:
    r = run_cli("bench", "paper", "--quick", "--json", timeout=600)
    assert r.returncode == 0, r.stderr
    obj = json.loads(r.stdout)
    for key in ("table1", "table2", "dynamic_sine", "triangle", "baselines", "paper"):
        assert key in obj
    assert set(obj["baselines"]) == {"feedforward", "pid"}
    for row in obj["table1"] + obj["table2"] + obj["baselines"]["pid"] + obj["baselines"]["feedforward"]:
        assert {"freq_hz", "mean_abs_um", "rmse_um"} <= set(row)
        assert math.isfinite(row["rmse_um"]) and row["mean_abs_um"] <= row["rmse_um"] + 1e-12
    assert [r["freq_hz"] for r in obj["paper"]["table2"]] == [5.0, 20.0, 50.0, 100.0]
    # the closed loop tracks: the MRAC beats the open-loop feedforward it is built on
    for mrac, ff in zip(obj["table2"], obj["baselines"]["feedforward"], strict=True):
        assert mrac["rmse_um"] < ff["rmse_um"]


def test_bench_paper_scores_between_the_published_frequencies_and_says_which_signals_do_what() -> None:
    r = run_cli("bench", "paper", "--quick", "--json", timeout=900)
    assert r.returncode == 0, r.stderr
    obj = json.loads(r.stdout)
    between = obj["table2_between"]
    assert between and not {row["freq_hz"] for row in between} & {5.0, 20.0, 50.0, 100.0}
    for row in between:
        assert row["paper_rmse_interpolated_um"] > 0 and isinstance(row["at_most_half"], bool)
    assert obj["signals"]["identify"]["excitation"]  # the model file names its identification excitation
    assert obj["pid_gains"]["chosen_on"].startswith("tracking sweep")


def test_bench_paper_on_a_rig_without_a_model_is_one_line() -> None:
    from tests.conftest import CONFIGS

    r = run_cli("bench", "paper", "--rig", str(CONFIGS / "rig-pci1716.toml"), "--json")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "controller.model" in r.stderr


def test_bench_paper_set_scores_the_paper_law_alone_and_refuses_elsewhere() -> None:
    """``--set`` reaches every scored run: the default rig with its delay compensation switched off is the
    paper's law; another bench takes no overrides (one line, exit 2)."""
    from rtloop.bench.paper import bench_rig

    off = ("controller.delay_compensation='none'", "controller.k=3000.0", "controller.s=90.0")
    brig = bench_rig(None, off)
    ctl = brig.load(["controller.kind='mrac'"]).config.controller
    assert (ctl.delay_compensation, ctl.k, ctl.s) == ("none", 3000.0, 90.0)
    assert bench_rig(None).load([]).config.controller.delay_compensation == "smith"
    r = run_cli("bench", "plant", "--set", "controller.k=1.0", "--json")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--set" in r.stderr
