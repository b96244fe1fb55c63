"""numba's cache folder follows the sources: a change to any kernel-visible module (not only the one that
defines a kernel) gives a new folder, so no kernel compiled against an old layout is loaded."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rtloop import jitcache


def _tree(root: Path) -> None:
    for rel in (
        "sim_backends/plant.py",
        "sim_backends/compiled_io.py",
        "rtloop/cli/run.py",
        "drivers/base.py",
    ):
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text("X = 1\n")


def _pkgs(root: Path) -> list[Path]:
    return [root / "rtloop", root / "sim_backends", root / "drivers"]


def test_a_layout_change_elsewhere_changes_the_folder(tmp_path: Path) -> None:
    _tree(tmp_path)
    base = tmp_path / "cache"
    first = jitcache.cache_dir(_pkgs(tmp_path), base)
    assert jitcache.cache_dir(_pkgs(tmp_path), base) == first  # stable while nothing changes
    # the plant's layout grows; the kernel's own file is untouched (numba alone would reuse its cache)
    (tmp_path / "sim_backends/plant.py").write_text("X = 19\n")
    second = jitcache.cache_dir(_pkgs(tmp_path), base)
    assert second != first and second.parent == first.parent
    # the command line holds no kernel-visible constant: editing it keeps the compiled kernels
    st = (tmp_path / "rtloop/cli/run.py").stat()
    (tmp_path / "rtloop/cli/run.py").write_text("X = 2  # longer\n")
    os.utime(tmp_path / "rtloop/cli/run.py", ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert jitcache.cache_dir(_pkgs(tmp_path), base) == second


def test_the_folder_is_under_the_users_setting_or_the_cache_home(tmp_path: Path) -> None:
    code = (
        "import os, rtloop, numba.core.config as c; print(os.environ['NUMBA_CACHE_DIR']); print(c.CACHE_DIR)"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "RTLOOP_JITCACHE_DIR")}
    env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    mine, numbas = out.stdout.split()
    assert mine == numbas and Path(mine).is_relative_to(tmp_path / "xdg" / "rtloop" / "numba")
    # keyed by the installed packages' sources: the same folder the test process computes
    assert Path(mine).name == jitcache.fingerprint(jitcache.package_dirs())
    # the user's folder is the base: a fixed folder would serve stale kernels after an edit elsewhere
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "own")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    mine, numbas = out.stdout.split()
    assert mine == numbas and Path(mine).is_relative_to(tmp_path / "own")
    assert Path(mine).name == jitcache.fingerprint(jitcache.package_dirs())
    # a process started by rtloop (an executor's worker, a virtual device) keeps its parent's folder
    env.update(NUMBA_CACHE_DIR=mine, RTLOOP_JITCACHE_DIR=mine)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == [mine, mine]


KERNELS = """
import numpy as np
from numba import njit


@njit(cache=True)
def ramp(n):
    out = np.empty(n)  # allocates: runs on the NRT, which a lean load must still start
    for i in range(n):
        out[i] = 0.5 * i
    return out
"""

AFTER_LOAD = """
import sys
import numpy as np
from numba import njit, typed, types
from rtloop.app.run import lean_cache_loads

lean_cache_loads()
import kern
assert kern.ramp(4).tolist() == [0.0, 0.5, 1.0, 1.5]
assert kern.ramp.stats.cache_hits, "not loaded from the cache"
assert "numba.np.polynomial.polynomial_core" not in sys.modules, "the load refreshed in full"


@njit
def fresh(a, b):  # compiled after the lean load: needs linalg and typed containers
    d = typed.Dict.empty(types.int64, types.float64)
    d[1] = np.linalg.solve(a, b)[0]
    return d[1]


assert abs(fresh(np.array([[2.0, 0.0], [0.0, 4.0]]), np.array([1.0, 1.0])) - 0.5) < 1e-12
print("ok")
"""


def test_a_lean_cache_load_runs_the_kernel_and_a_later_compile_still_works(tmp_path: Path) -> None:
    """:func:`rtloop.app.run.lean_cache_loads` skips numba's full refresh on a cache load: the loaded
    kernel (which allocates) gives the right numbers, and a kernel compiled afterwards, using what the
    skipped refresh would have loaded (linalg, typed dicts), compiles and runs."""
    (tmp_path / "kern.py").write_text(KERNELS)
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"), PYTHONPATH=str(tmp_path))
    first = subprocess.run(  # rtloop is imported first: it picks the cache folder
        [sys.executable, "-c", "import rtloop, kern; kern.ramp(3)"], env=env, capture_output=True, text=True
    )
    assert first.returncode == 0, first.stderr
    second = subprocess.run(
        [sys.executable, "-c", AFTER_LOAD], env=env, capture_output=True, text=True, cwd=tmp_path
    )
    assert second.returncode == 0, second.stderr
    assert second.stdout.strip() == "ok"


def _is_kernel(deco: ast.expr) -> bool:
    f = deco.func if isinstance(deco, ast.Call) else deco
    return (isinstance(f, ast.Name) and f.id == "kernel") or (
        isinstance(f, ast.Attribute) and f.attr == "kernel"
    )


def _is_overload(deco: ast.expr) -> bool:
    """numba's ``@overload(...)``: the implementations it returns are compiled into their callers."""
    f = deco.func if isinstance(deco, ast.Call) else deco
    return isinstance(f, ast.Name) and f.id == "overload"


def _is_internal(deco: ast.expr) -> bool:
    return (
        _is_kernel(deco)
        and isinstance(deco, ast.Call)
        and any(
            k.arg == "internal" and isinstance(k.value, ast.Constant) and k.value.value for k in deco.keywords
        )
    )


COMPILES_ONLY = {"callee_signatures"}
"""Python functions that name internal kernels to hand them to numba's ``compile`` (a compile builds no
CPython wrapper either), never to call them: ``rtloop.runtime.compiled_tick.callee_signatures``."""


def test_no_python_code_calls_an_internal_kernel() -> None:
    """A kernel compiled without its CPython wrapper (``kernel(internal=True)``) is named only inside other
    kernels' bodies (numba overloads' implementations count), in the package and in the tests and
    benchmarks alike (this file's test of the refusal apart), and in :data:`COMPILES_ONLY`."""
    root = Path(__file__).resolve().parents[1]
    trees = {
        p: ast.parse(p.read_text())
        for d in ("rtloop", "sim_backends", "drivers", "tests", "benchmarks")
        for p in (root / d).rglob("*.py")
        if p != Path(__file__).resolve()
    }
    internal = {
        node.name
        for t in trees.values()
        for node in ast.walk(t)
        if isinstance(node, ast.FunctionDef) and any(_is_internal(d) for d in node.decorator_list)
    }
    assert len(internal) >= 30  # the marking is in place (40 when it was made)
    named_from_python: set[str] = set()

    def visit(node: ast.AST, in_kernel: bool) -> None:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            inside = (  # a function defined in one of those (an overload's implementation) too
                in_kernel
                or any(_is_kernel(d) or _is_overload(d) for d in node.decorator_list)
                or node.name in COMPILES_ONLY
            )
            for d in node.decorator_list:
                visit(d, in_kernel)
            for b in node.body:
                visit(b, inside)
            return
        name = (
            node.id if isinstance(node, ast.Name) else node.attr if isinstance(node, ast.Attribute) else None
        )
        if name in internal and not in_kernel:
            named_from_python.add(name)
        for child in ast.iter_child_nodes(node):
            visit(child, in_kernel)

    for t in trees.values():
        visit(t, False)
    assert named_from_python == set()


def test_an_internal_kernel_called_from_python_raises_instead_of_crashing() -> None:
    from rtloop.control import bank

    with pytest.raises(TypeError, match=r"rtloop\.control\.bank\.bank_x_m is an internal kernel"):
        bank.bank_x_m(np.zeros((1, 4)), np.zeros(1), np.zeros(4))
    assert bank.bank_x_m.py_func.__name__ == "bank_x_m"  # still there as Python
