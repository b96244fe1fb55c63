"""Native recordings to CSV and NPZ (``rtloop export``).

CSV: a header row of the recording's columns (DESIGN's ``t_s``, ``u_v``, ``x_um``, ``f_n`` among them, so
``identify`` and ``diagnose`` read the export as they read any measured CSV), one row per tick, floats at
full precision. NPZ: one array per column, plus ``header_json`` and ``summary_json`` (0-d strings) with
the recording's header and run summary; numpy loads it without pickle.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from rtloop.errors import BadInputError
from rtloop.telemetry.recording import Recording
from rtloop.telemetry.tables import write_csv


def export_csv(rec: Recording, out: str | Path) -> int:
    """Write every column of ``rec`` as CSV; returns the rows written."""
    p = Path(out)
    try:
        write_csv(p, rec.columns)
    except OSError as exc:
        raise BadInputError(str(p), None, f"cannot write the CSV file ({exc.strerror or exc})") from None
    return rec.n_ticks


def export_npz(rec: Recording, out: str | Path) -> int:
    """Write every column of ``rec`` and its header and summary (JSON) to an NPZ file; returns the rows."""
    p = Path(out)
    arrays = {name: np.asarray(col) for name, col in rec.columns.items()}
    arrays["header_json"] = np.array(json.dumps(rec.header, default=str))
    arrays["summary_json"] = np.array(json.dumps(rec.summary, default=str))
    try:
        with p.open("wb") as fh:  # a file object: numpy would otherwise append ".npz" to the name
            np.savez(fh, **arrays)  # type: ignore[arg-type]
    except OSError as exc:
        raise BadInputError(str(p), None, f"cannot write the NPZ file ({exc.strerror or exc})") from None
    return rec.n_ticks
