"""MATLAB ``.mat`` and HDF5 files, read and written: the formats labs keep measured data in.

Written by ``rtloop export``:

- MAT (v5, compressed, through ``scipy.io``; opens in MATLAB and ``scipy.io.loadmat``): one N×1 double
  (or int32 for ``flags``) variable per column; ``units``, a struct of column → unit; ``header``, the
  recording's header as a struct (keys made valid MATLAB names, null as []); ``header_json`` and
  ``summary_json``, the exact header and run summary as JSON text; ``column_names``, a struct of the
  original names of any column whose name is not a valid MATLAB identifier.
- HDF5 (through h5py; opens in MATLAB's ``h5read``, h5py, HDFView): one dataset per column at the root,
  gzip-compressed, with a ``units`` attribute; the root attributes ``format`` = ``rtloop-table``,
  ``source``, ``header_json`` and ``summary_json``; a group ``header`` whose attributes are the header's
  leaves under dotted names (``rig.loop.period_s``).

Read back (and from other tools' files) by :func:`read_mat` and :func:`read_hdf5` into a
:class:`rtloop.telemetry.readers.Table`; the naming of columns is described in
:mod:`rtloop.telemetry.readers`.
"""

from __future__ import annotations

import faulthandler
import json
import multiprocessing
import pickle
import subprocess
import sys
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rtloop.errors import BadInputError
from rtloop.telemetry.columns import matlab_name
from rtloop.telemetry.outfiles import atomic_path
from rtloop.telemetry.readers import Table, _reason

TABLE_FORMAT = "rtloop-table"
_META_VARS = ("header", "summary", "units", "column_names", "header_json", "summary_json")
_MAX_DEPTH = 6


def _is_numeric(a: Any) -> bool:
    return isinstance(a, np.ndarray) and a.dtype.kind in "biuf"


def _add_array(cols: dict[str, NDArray[Any]], name: str, a: NDArray[Any]) -> None:
    """A numeric array as columns: a vector as ``name``, an N×k matrix as ``name:1`` … (samples along
    the longer side, as MATLAB's and HDF5's orders of a matrix differ)."""
    a = np.squeeze(a)
    if a.ndim == 1 and a.size >= 2:
        cols[name] = np.ascontiguousarray(a)
    elif a.ndim == 2 and min(a.shape) >= 1:
        m = a if a.shape[0] >= a.shape[1] else a.T
        for j in range(m.shape[1]):
            cols[f"{name}:{j + 1}"] = np.ascontiguousarray(m[:, j])


def _scalar(v: Any) -> Any:
    if isinstance(v, np.ndarray) and v.size == 1 and v.dtype.kind in "biuf":
        return v.item()
    if isinstance(v, np.generic):
        return v.item()
    return v


def _strings(d: Any) -> dict[str, str]:
    return {str(k): str(v) for k, v in d.items() if isinstance(v, str)} if isinstance(d, dict) else {}


def _json_dict(text: Any) -> dict[str, Any] | None:
    if not isinstance(text, str):
        return None
    try:
        obj = json.loads(text)
    except ValueError:
        return None
    return obj if isinstance(obj, dict) else None


# ============================================================================================= MAT
def read_mat(path: str | Path) -> Table:
    """A MAT file's numeric vectors and matrices (also inside structs) as columns; v7.3 through h5py."""
    import scipy.io

    p = Path(path)
    src = str(p)
    try:
        d = scipy.io.loadmat(p, simplify_cells=True)
    except NotImplementedError:  # v7.3: an HDF5 file
        return read_hdf5(p, fmt="mat")
    except Exception as exc:  # scipy.io raises many types (ValueError, TypeError, zlib.error...) on bad files
        raise BadInputError(src, None, f"not a readable MAT file ({_reason(exc)})") from None
    cols: dict[str, NDArray[Any]] = {}
    scalars: dict[str, Any] = {}

    def walk(prefix: str, obj: Any, depth: int) -> None:
        if depth > _MAX_DEPTH:
            return
        if isinstance(obj, dict):
            for k, v in obj.items():
                walk(f"{prefix}.{k}" if prefix else str(k), v, depth + 1)
        elif _is_numeric(obj):
            if obj.size == 1:
                scalars[prefix] = _scalar(obj)
            else:
                _add_array(cols, prefix, obj)
        elif isinstance(obj, int | float | str) and not isinstance(obj, bool):
            scalars[prefix] = obj

    for name, value in d.items():
        if name.startswith("__") or name in _META_VARS:
            continue
        walk(name, value, 0)
    header = _json_dict(d.get("header_json"))
    if header is None:
        header = {"source": src, "format": "mat", "variables": scalars}
    names = d.get("column_names")
    units = _strings(d.get("units"))
    original = _strings(names)
    if original:  # restore the original names of columns renamed for MATLAB, in their order
        cols = {original.get(k, k): v for k, v in cols.items()}
        units = {original.get(k, k): v for k, v in units.items()}
    return Table(cols, src, "mat", units, header, _json_dict(d.get("summary_json")))


def _to_matlab(value: Any, depth: int = 0) -> Any:
    """A JSON-like value as something ``scipy.io.savemat`` writes: dict → struct (valid field names),
    list of numbers → double array, other list → cell array, None → []."""
    if depth > 20:
        return json.dumps(value, default=str)
    if value is None:
        return np.zeros((0, 0))
    if isinstance(value, bool):
        return np.bool_(value)
    if isinstance(value, int | float):
        return float(value)
    if isinstance(value, str):
        return value
    if isinstance(value, Mapping):
        taken: set[str] = set()
        return {matlab_name(str(k), taken): _to_matlab(v, depth + 1) for k, v in value.items()}
    if isinstance(value, list | tuple):
        if value and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
            return np.asarray(value, dtype=float)
        cell = np.empty(len(value), dtype=object)
        for i, v in enumerate(value):
            cell[i] = _to_matlab(v, depth + 1)
        return cell
    if isinstance(value, np.ndarray):
        return value
    return str(value)


def write_mat(table: Table, out: str | Path) -> int:
    """Write ``table`` as a MAT v5 file (see the module's docstring); returns the rows written."""
    import scipy.io

    taken = set(_META_VARS)
    variables: dict[str, Any] = {}
    units: dict[str, str] = {}
    renamed: dict[str, str] = {}
    for name, col in table.columns.items():
        short = matlab_name(name, taken)
        if short != name:
            renamed[short] = name
        variables[short] = np.asarray(col).reshape(-1, 1)
        units[short] = table.unit(name)
    variables["units"] = units
    variables["header"] = _to_matlab(table.header)
    variables["header_json"] = json.dumps(table.header, default=str)
    if table.summary is not None:
        variables["summary"] = _to_matlab(table.summary)
        variables["summary_json"] = json.dumps(table.summary, default=str)
    if renamed:
        variables["column_names"] = renamed
    with atomic_path(out, "MAT file") as tmp:
        scipy.io.savemat(tmp, variables, do_compression=True, long_field_names=True, oned_as="column")
    return table.n_rows


# ============================================================================================= HDF5
def _h5py(command: str = "reading an HDF5 file") -> Any:
    try:
        import h5py
    except ImportError:
        raise BadInputError("h5py", None, f"{command} needs h5py (pip install h5py)") from None
    return h5py


def _attr_text(v: Any) -> str | None:
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, str):
        return v
    if isinstance(v, np.ndarray) and v.dtype.kind in "SU" and v.size == 1:
        return _attr_text(v.item())
    return None


def read_hdf5(path: str | Path, fmt: str = "hdf5") -> Table:
    """An HDF5 file's numeric datasets as columns (named by path), their ``units`` attributes as units.

    The file is parsed in a child process: libhdf5 can crash on a damaged file (a segmentation fault, not
    an exception; seen with a fuzzed attribute), and a damaged file must be one line of bad input, not the
    end of the process that reads it. The child is a fork when this process runs one thread (cheap), else
    a fresh interpreter (a fork beside other threads could inherit a lock one of them holds)."""
    _h5py()
    src = str(Path(path))
    result = _hdf5_in_fork(src, fmt) if threading.active_count() == 1 else _hdf5_in_interpreter(src, fmt)
    if isinstance(result, BadInputError):
        raise result
    if isinstance(result, Table):
        return result
    kind = "MAT (v7.3)" if fmt == "mat" else "HDF5"
    raise BadInputError(src, None, f"not a readable {kind} file (the HDF5 library failed on it: {result})")


def _hdf5_in_fork(src: str, fmt: str) -> Table | BadInputError | str:
    """:func:`_parse_hdf5` in a forked child: its table or bad input, or how it died (text)."""
    receive, send = multiprocessing.Pipe(duplex=False)
    child = multiprocessing.get_context("fork").Process(target=_parse_hdf5_into, args=(src, fmt, send))
    child.start()
    send.close()
    try:
        result: Table | BadInputError | str = receive.recv()  # before join: a large table fills the pipe
    except EOFError:
        result = ""
    finally:
        receive.close()
    child.join()
    code = child.exitcode
    return result or (f"signal {-code}" if code is not None and code < 0 else "no result")


_CHILD = """import pickle, sys
from rtloop.telemetry.labfiles import _parse_hdf5_into
class Out:
    def send(self, obj): sys.stdout.buffer.write(pickle.dumps(obj))
    def close(self): sys.stdout.flush()
_parse_hdf5_into(sys.argv[1], sys.argv[2], Out())
"""


def _hdf5_in_interpreter(src: str, fmt: str) -> Table | BadInputError | str:
    """:func:`_parse_hdf5` in a fresh interpreter: its table or bad input, or how it died (text)."""
    run = subprocess.run([sys.executable, "-c", _CHILD, src, fmt], capture_output=True, check=False)
    if run.returncode != 0 or not run.stdout:
        return f"signal {-run.returncode}" if run.returncode < 0 else "no result"
    out: Table | BadInputError = pickle.loads(run.stdout)  # our own child's pickle
    return out


def _parse_hdf5_into(src: str, fmt: str, send: Any) -> None:
    """The child of :func:`read_hdf5`: the table, or the bad input, through ``send``."""
    faulthandler.disable()  # a crash here is reported by the parent in one line, not as a traceback
    try:
        out: Table | BadInputError = _parse_hdf5(src, fmt)
    except BadInputError as exc:
        out = exc
    send.send(out)
    send.close()


def _parse_hdf5(src: str, fmt: str) -> Table:
    """:func:`read_hdf5`'s parse, in this process."""
    h5py = _h5py()
    p = Path(src)
    cols: dict[str, NDArray[Any]] = {}
    units: dict[str, str] = {}
    scalars: dict[str, Any] = {}
    header: dict[str, Any] | None = None
    summary: dict[str, Any] | None = None
    try:
        with h5py.File(p, "r") as f:

            def visit(name: str | bytes, obj: Any) -> None:
                if not isinstance(obj, h5py.Dataset) or obj.dtype.kind not in "biuf":
                    return
                if isinstance(name, bytes):  # h5py hands over a path that is not UTF-8 as bytes
                    name = name.decode("utf-8", "replace")
                if name in ("header_json", "summary_json"):
                    return
                if obj.size == 1:
                    scalars[name] = _scalar(np.asarray(obj[()]))
                    return
                if obj.ndim > 2:
                    return
                before = set(cols)
                _add_array(cols, name, np.asarray(obj[()]))
                unit = _attr_text(obj.attrs.get("units", obj.attrs.get("unit")))
                if unit is not None:
                    for c in set(cols) - before:
                        units[c] = unit

            f.visititems(visit)
            header = _json_dict(_attr_text(f.attrs.get("header_json")))
            summary = _json_dict(_attr_text(f.attrs.get("summary_json")))
    except BadInputError:
        raise
    except Exception as exc:  # h5py raises OSError, KeyError, ValueError... on a damaged file
        kind = "MAT (v7.3)" if fmt == "mat" else "HDF5"
        raise BadInputError(src, None, f"not a readable {kind} file ({_reason(exc)})") from None
    if header is None:
        header = {"source": src, "format": fmt, "datasets": scalars}
    return Table(cols, src, fmt, units, header, summary)


def _flat_attrs(prefix: str, value: Any, out: dict[str, Any], depth: int = 0) -> None:
    """The leaves of a JSON-like value as HDF5 attributes under dotted names."""
    if depth > 20:
        return
    if isinstance(value, Mapping):
        for k, v in value.items():
            _flat_attrs(f"{prefix}.{k}" if prefix else str(k), v, out, depth + 1)
    elif value is None:
        out[prefix] = ""
    elif isinstance(value, bool | int | float | str):
        out[prefix] = value
    elif isinstance(value, list | tuple):
        if value and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
            out[prefix] = np.asarray(value, dtype=float)
        elif value and all(isinstance(v, str) for v in value):
            out[prefix] = list(value)
        else:
            out[prefix] = json.dumps(value, default=str)
    else:
        out[prefix] = str(value)


def write_hdf5(table: Table, out: str | Path) -> int:
    """Write ``table`` as an HDF5 file (see the module's docstring); returns the rows written."""
    h5py = _h5py("rtloop export --hdf5")
    with atomic_path(out, "HDF5 file") as tmp, h5py.File(tmp, "w") as f:
        f.attrs["format"] = TABLE_FORMAT
        f.attrs["source"] = table.source
        f.attrs["header_json"] = json.dumps(table.header, default=str)
        if table.summary is not None:
            f.attrs["summary_json"] = json.dumps(table.summary, default=str)
        for name, col in table.columns.items():
            a = np.asarray(col)
            kw: dict[str, Any] = {"compression": "gzip", "shuffle": True} if a.size > 1 else {}
            ds = f.create_dataset(name.replace("/", "_"), data=a, **kw)
            ds.attrs["units"] = table.unit(name)
        attrs: dict[str, Any] = {}
        _flat_attrs("", table.header, attrs)
        g = f.create_group("header")
        for k, v in attrs.items():
            g.attrs[k] = v
    return table.n_rows
