"""The fake ``libcomedi.so.0`` (``tests/fake_comedi/fake_comedi.c``): a PCI-1716 that is not there, behind the
real C API, so the DAQ driver's ``comedi`` back-end (ctypes) and compiled code calling the C functions by
address run end to end without a card. What the card does (loopback AO 0 → AI 0, AI 1 at a fixed voltage,
fault injection by environment variables read at ``comedi_open``): the C file's head comment.

:func:`build_fake_comedi` compiles it with the system C compiler; the session fixture ``fake_comedi`` of
``tests/conftest.py`` builds it once (:func:`build_or_skip`) and gives its path, or skips without a compiler.
In this process: ``monkeypatch.setattr(drivers.comedi, "LIBRARY_NAME", str(fake_comedi))``. In a subprocess:
:func:`subprocess_env` (``LD_LIBRARY_PATH`` to its folder, so ``ctypes.CDLL("libcomedi.so.0")`` finds it).
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Mapping
from pathlib import Path

import pytest

SOURCE = Path(__file__).resolve().parent / "fake_comedi" / "fake_comedi.c"
LIBRARY_FILE = "libcomedi.so.0"  # the soname drivers.comedi loads


def build_fake_comedi(tmp_dir: Path) -> Path | None:
    """Compile the fake into ``tmp_dir/libcomedi.so.0``; None when there is no C compiler (``cc``).

    A compiler that is there but fails is an error (the fake is broken), not a reason to skip."""
    cc = shutil.which("cc")
    if cc is None:
        return None
    out = Path(tmp_dir) / LIBRARY_FILE
    cmd = [cc, "-O2", "-shared", "-fPIC", "-o", str(out), str(SOURCE), "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    if proc.returncode != 0:
        raise RuntimeError(f"building the fake libcomedi failed: {' '.join(cmd)}\n{proc.stderr}")
    return out


def subprocess_env(library: Path, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """``base`` (default: this process's environment) with the fake's folder first on ``LD_LIBRARY_PATH``,
    for a subprocess that loads ``libcomedi.so.0`` by name."""
    env = dict(os.environ if base is None else base)
    folder = str(Path(library).parent)
    env["LD_LIBRARY_PATH"] = os.pathsep.join(p for p in (folder, env.get("LD_LIBRARY_PATH", "")) if p)
    return env


def build_or_skip(tmp_dir: Path) -> Path:
    """:func:`build_fake_comedi`, skipping the calling test when there is no C compiler (the body of the
    session fixture ``fake_comedi`` in ``tests/conftest.py``)."""
    path = build_fake_comedi(tmp_dir)
    if path is None:
        pytest.skip("no C compiler (cc) to build the fake libcomedi.so.0 (tests/fake_comedi/fake_comedi.c)")
    return path
