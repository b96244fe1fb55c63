"""Bad input to identify, evaluate, export and report is one line and exit 2, never a traceback; every
reader either returns data or raises BadInputError on malformed CSV, recordings, MAT and HDF5 files."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rtloop.errors import BadInputError
from rtloop.hysteresis import HysteresisModel, RateDependentPI
from rtloop.identify.fit import FitOptions, identify
from rtloop.identify.modelfile import load_model, save_model
from rtloop.telemetry.readers import read_file, read_trace
from rtloop.telemetry.recording import RecordingWriter, read_recording
from rtloop.telemetry.tables import Trace
from tests.conftest import CONFIGS, REAL_CSV, run_cli


def _one_line(r: object) -> str:
    err = r.stderr  # type: ignore[attr-defined]
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return str(lines[0])


# ------------------------------------------------------------------------------------------ identify
def test_open_ended_window_gives_a_finite_json_model_file(tmp_path: Path) -> None:
    out = tmp_path / "m.json"
    r = run_cli("identify", str(REAL_CSV), "--window", "7:", "--out", str(out), "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(out.read_text(), parse_constant=lambda c: pytest.fail(f"{c} in the model file"))
    assert doc["fit"]["window_s"][0] == 7.0 and doc["fit"]["window_s"][1] >= 10.0
    t = read_trace(REAL_CSV).t_s
    assert doc["fit"]["data"][0]["window_s"][1] == t[-1]  # the open end reaches the last sample
    assert doc["fit"]["data"][0]["n_samples"] == int(np.sum(t >= 7.0))
    assert load_model(out).n_operators == 24
    r = run_cli("identify", str(REAL_CSV), "--window", ":5", "--model", "pi", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert json.loads(out.read_text())["fit"]["window_s"][0] == 0.0


def test_output_in_a_missing_folder_is_refused_before_the_fit(tmp_path: Path) -> None:
    out = tmp_path / "no" / "such" / "m.json"
    r = run_cli("identify", str(REAL_CSV), "--out", str(out))
    assert r.returncode == 2
    line = _one_line(r)
    assert str(out) in line and "does not exist" in line
    r = run_cli("identify", str(REAL_CSV), "--out", str(tmp_path))
    assert r.returncode == 2 and "is a folder" in _one_line(r)


@pytest.mark.parametrize(
    ("window", "needle"),
    [
        ("4:4.001", "--window: 4:4.001 s holds 6 samples; expected at least 158"),
        ("0:0.4", "--window: u spans 0 V in 0:0.4 s; expected an excitation of at least 3 V"),
    ],
)
def test_too_short_or_unexcited_windows_are_refused(tmp_path: Path, window: str, needle: str) -> None:
    out = tmp_path / "m.json"
    r = run_cli("identify", str(REAL_CSV), "--window", window, "--out", str(out))
    assert r.returncode == 2
    line = _one_line(r)
    assert needle in line and str(REAL_CSV) in line
    assert not out.exists()


def test_a_constant_response_is_refused() -> None:
    t = np.arange(2000) * 1e-3
    u = 50 + 40 * np.sin(2 * np.pi * 2 * t)
    tr = Trace(t, u, np.full_like(t, 3.0), source="dead-sensor.csv")
    with pytest.raises(BadInputError, match=r"dead-sensor\.csv: x is constant in the data"):
        identify([tr], None, FitOptions(kind="pi", n_operators=6, deadzones=0))


@pytest.mark.parametrize(
    ("args", "option"),
    [
        (["--rate-tau-s", "nan"], "--rate-tau-s"),
        (["--rate-tau-s", "-1"], "--rate-tau-s"),
        (["--hidden", "-2"], "--hidden"),
        (["--deadzones", "-1"], "--deadzones"),
        (["--operators", "5000"], "--operators"),
        (["--columns", "t=t_s,x"], "--columns"),
        (["--scale", "x=0"], "--scale"),
    ],
)
def test_bad_fit_options_name_the_option(tmp_path: Path, args: list[str], option: str) -> None:
    r = run_cli("identify", str(REAL_CSV), *args, "--out", str(tmp_path / "m.json"))
    assert r.returncode == 2 and option in _one_line(r)


def test_model_files_are_written_atomically(tmp_path: Path) -> None:
    out = tmp_path / "m.json"
    r = thresholds_model()
    save_model(out, r, {"note": "first"})
    before = out.read_text()
    with pytest.raises(BadInputError, match="cannot be written as JSON"):
        save_model(out, r, {"window_s": [4.0, float("inf")]})
    assert out.read_text() == before  # the old file is intact
    with pytest.raises(BadInputError):
        save_model(tmp_path / "new.json", r, {"bad": float("nan")})
    assert not (tmp_path / "new.json").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json"]  # no temporary file left behind


def thresholds_model() -> HysteresisModel:
    r = np.array([0.0, 10.0, 20.0])
    return HysteresisModel(
        "pi", RateDependentPI(r, [0.3, 0.1, 0.05], [0.0, 0.0, 0.0], 0.0, 5e-4, (-1.0, 1.0))
    )


def test_progress_is_reported_to_the_end() -> None:
    t = np.arange(4000) * 2e-4
    u = 50 + 40 * np.sin(2 * np.pi * 3 * t)
    tr = Trace(t, u, 0.2 * u + 0.01 * np.sin(7 * t), source="s")
    seen: list[tuple[str, int, int]] = []
    identify([tr], None, FitOptions(n_operators=6, deadzones=2), progress=lambda *a: seen.append(a))
    assert seen[-1][0] == "score" and seen[-2][0] in ("fit pi", "fit rdpi")
    assert seen[0][0].startswith("choosing")  # no kind given: pi and rdpi are fitted and compared first
    done = [d for _, d, _ in seen]
    assert done == sorted(done) and done[-1] == seen[-1][2]


def test_evaluate_with_an_open_window_and_other_column_names(tmp_path: Path) -> None:
    model = tmp_path / "m.json"
    assert run_cli("identify", str(REAL_CSV), "--window", "4:7", "--out", str(model)).returncode == 0
    lab = tmp_path / "lab.csv"
    text = REAL_CSV.read_text().splitlines()
    lab.write_text("time;V_in;disp_nm\n" + "\n".join(";".join(line.split(",")) for line in text[1:]) + "\n")
    a = run_cli("evaluate", str(model), str(REAL_CSV), "--window", "7:", "--json")
    b = run_cli(
        "evaluate", str(model), str(lab), "--window", "7:", "--columns", "t=time,u=V_in,x=disp_nm", "--json"
    )
    assert a.returncode == 0 and b.returncode == 0, a.stderr + b.stderr
    assert json.loads(a.stdout)["rmse_um"] == json.loads(b.stdout)["rmse_um"]


# ------------------------------------------------------------------------------------------ report, export
def test_report_on_a_simulate_recording_plots_what_is_there(tmp_path: Path) -> None:
    rec = tmp_path / "sim.rtrec"
    r = run_cli(
        "simulate", str(CONFIGS / "sim.toml"), "--excitation", "sine", "--duration", "0.2", "--out", str(rec)
    )
    assert r.returncode == 0, r.stderr
    out = tmp_path / "rep"
    r = run_cli("report", str(rec), "--out", str(out), "--json")
    assert r.returncode == 0, r.stderr
    files = {Path(f).name for f in json.loads(r.stdout)["files"]}
    assert {"tracking.png", "voltage.png", "hysteresis.png", "index.html"} <= files
    assert "error.png" not in files and "latency.png" not in files  # no reference, no loop timing
    page = (out / "index.html").read_text()
    assert 'src="error.png"' not in page and "rtloop simulate" in page


def test_a_model_file_given_as_data_and_an_unwritable_output_are_one_line(tmp_path: Path) -> None:
    model = tmp_path / "m.json"
    save_model(model, thresholds_model())
    r = run_cli("evaluate", str(model), str(model))
    assert r.returncode == 2 and "a JSON file (a model file?)" in _one_line(r)
    r = run_cli("export", str(REAL_CSV), "--mat", "/proc/rtloop-test.mat")
    assert r.returncode == 2 and "/proc/rtloop-test.mat" in _one_line(r)


def test_report_on_a_file_without_anything_to_plot_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "odd.csv"
    p.write_text("t_s,temperature\n0,20\n1,21\n")
    r = run_cli("report", str(p), "--out", str(tmp_path / "rep"))
    assert r.returncode == 2 and "none of x_um, u_v" in _one_line(r)


# ------------------------------------------------------------------------------------ fuzzing the readers
def _check_reader(path: Path) -> None:
    """Every reader on ``path``: data or one line of BadInputError, nothing else."""
    for read in (read_file, read_trace):
        try:
            read(path)
        except BadInputError as exc:
            assert "\n" not in str(exc) and str(exc).startswith(str(path)), str(exc)


_cells = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-5, 5).map(str),
    st.sampled_from(["", " ", "abc", "1,5", "1e", "nan", "-", '"', '"a,b"', "t_s", "u_v", "x_um", "f_n"]),
)
_lines = st.one_of(
    st.lists(_cells, min_size=0, max_size=5).flatmap(
        lambda cells: st.sampled_from([",", ";", "\t", " "]).map(lambda d: d.join(cells))
    ),
    st.sampled_from(["# comment", "%", "//", "", "t_s,u_v,x_um", "t_s;u_v;x_um;f_n", "\x00\x01", "\ufeff"]),
    st.text(max_size=20),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(lines=st.lists(_lines, max_size=12), encode=st.sampled_from(["utf-8", "utf-16", "latin-1"]))
def test_malformed_csv_is_data_or_one_line_of_bad_input(
    tmp_path: Path, lines: list[str], encode: str
) -> None:
    p = tmp_path / "fuzz.csv"
    p.write_bytes("\n".join(lines).encode(encode, "replace"))
    _check_reader(p)


@pytest.fixture(scope="module")
def good_recording(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    p = tmp_path_factory.mktemp("rec") / "good.rtrec"
    t = np.arange(300) * 1e-3
    with RecordingWriter(
        p, {"t_s": "<f8", "u_v": "<f8", "x_um": "<f8", "flags": "<i4"}, {"period_s": 1e-3}
    ) as w:
        for a in range(0, 300, 100):
            tt = t[a : a + 100]
            w.write_block({"t_s": tt, "u_v": 10 * tt, "x_um": tt, "flags": np.zeros(100, dtype=np.int32)})
        w.write_summary({"ticks": 300})
    return p.read_bytes()


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_malformed_recordings_are_data_or_one_line_of_bad_input(
    tmp_path: Path, good_recording: bytes, data: st.DataObject
) -> None:
    raw = bytearray(good_recording)
    for _ in range(data.draw(st.integers(1, 4))):
        op = data.draw(st.sampled_from(["cut", "flip", "insert", "zero"]))
        at = data.draw(st.integers(0, max(0, len(raw) - 1)))
        if op == "cut":
            del raw[at:]
        elif op == "flip" and raw:
            raw[at] ^= data.draw(st.integers(1, 255))
        elif op == "insert":
            raw[at:at] = data.draw(st.binary(min_size=1, max_size=16))
        elif op == "zero":
            raw[at : at + 8] = b"\x00" * len(raw[at : at + 8])
    p = tmp_path / "fuzz.rtrec"
    p.write_bytes(bytes(raw))
    _check_reader(p)
    try:
        read_recording(p)
    except BadInputError as exc:
        assert "\n" not in str(exc)


@pytest.fixture(scope="module")
def good_lab_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    import h5py
    import scipy.io

    d = tmp_path_factory.mktemp("lab")
    t = np.arange(200) * 1e-3
    scipy.io.savemat(d / "a.mat", {"t_s": t, "u_v": t * 5, "x_um": t, "s": {"v": t}}, do_compression=True)
    with h5py.File(d / "a.h5", "w") as f:
        f["t_s"], f["u_v"], f["x_um"] = t, 5 * t, t
        f["x_um"].attrs["units"] = "µm"
    buf = io.BytesIO()
    np.savez(buf, t_s=t, u_v=t, x_um=t, header_json=np.array("{}"))
    return {".mat": (d / "a.mat").read_bytes(), ".h5": (d / "a.h5").read_bytes(), ".npz": buf.getvalue()}


def test_an_hdf5_file_that_crashes_the_hdf5_library_is_one_line_of_bad_input(
    tmp_path: Path, good_lab_files: dict[str, bytes], monkeypatch: pytest.MonkeyPatch
) -> None:
    # libhdf5 segfaulted on a fuzzed attribute in CI: the parse runs in a child, here killed by SIGSEGV
    import os
    import signal
    import threading

    from rtloop.telemetry import labfiles

    p = tmp_path / "a.h5"
    p.write_bytes(good_lab_files[".h5"])
    forked = labfiles.read_hdf5(p)  # the child's table crosses intact
    assert forked.columns["x_um"].size == 200 and forked.units["x_um"] == "µm"
    busy = threading.Event()  # with another thread running, the child is a fresh interpreter instead
    other = threading.Thread(target=busy.wait, daemon=True)
    other.start()
    try:
        fresh = labfiles.read_hdf5(p)
    finally:
        busy.set()
        other.join()
    assert fresh.units == forked.units
    assert all(np.array_equal(fresh.columns[k], v) for k, v in forked.columns.items())
    monkeypatch.setattr(labfiles, "_parse_hdf5", lambda src, fmt: os.kill(os.getpid(), signal.SIGSEGV))
    with pytest.raises(BadInputError) as err:
        read_file(p)
    assert str(err.value) == f"{p}: not a readable HDF5 file (the HDF5 library failed on it: signal 11)"


def test_an_hdf5_dataset_name_that_is_not_utf8_is_read_with_a_replacement_character(
    tmp_path: Path, good_lab_files: dict[str, bytes]
) -> None:
    # found by the fuzz below: h5py hands such a name over as bytes, and naming the columns found crashed
    raw = bytearray(good_lab_files[".h5"])
    at = raw.find(b"t_s\x00")
    raw[at + 1] = 0xDF  # "t\xdfs": not UTF-8
    p = tmp_path / "a.h5"
    p.write_bytes(bytes(raw))
    assert "t\ufffds" in read_file(p).columns
    with pytest.raises(BadInputError) as err:
        read_trace(p)
    assert "missing column 't_s' (found: t\ufffds, u_v, x_um)" in str(err.value)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_malformed_mat_hdf5_and_npz_are_data_or_one_line_of_bad_input(
    tmp_path: Path, good_lab_files: dict[str, bytes], data: st.DataObject
) -> None:
    suffix = data.draw(st.sampled_from(sorted(good_lab_files)))
    raw = bytearray(good_lab_files[suffix])
    for _ in range(data.draw(st.integers(1, 3))):
        at = data.draw(st.integers(0, len(raw) - 1)) if raw else 0
        if data.draw(st.booleans()):
            del raw[at:]
        elif raw:
            raw[at] ^= data.draw(st.integers(1, 255))
    p = tmp_path / f"fuzz{suffix}"
    p.write_bytes(bytes(raw))
    _check_reader(p)
