"""How rtloop's kernels are compiled (:func:`kernel`), and where numba keeps them: a folder per state of
the sources.

numba's on-disk cache notices only a change of the file that defines a kernel. Kernels here read layout
constants of other modules as compile-time constants (the plant's parameter offsets ``P_HYS`` … from
``sim_backends.plant``, the control plane's indices from ``rtloop.runtime.control``), so a change there
alone left a cached kernel reading the wrong slots: a merge that grew the hysteresis block by three
parameters made the default rig fault at t = 0 on a stale sensor status. The cache folder is therefore
keyed by the stamps (modification time, size) of every source file a kernel can depend on; the command
line, the dashboard and the application layer hold no kernel-visible constants and are left out, so that
editing them does not recompile. ``NUMBA_CACHE_DIR`` set by the user is where these folders go (a fixed
folder would load stale kernels after such an edit, silently); a process started by rtloop inherits the
folder its parent chose (``RTLOOP_JITCACHE_DIR`` says it is one).
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

PACKAGES = ("rtloop", "sim_backends", "drivers")
SKIP = ("rtloop/cli", "rtloop/dashboard", "rtloop/app")
KERNEL_OPTIONS: dict[str, Any] = {"cache": True, "no_cfunc_wrapper": True}
"""What every kernel is compiled with. No cfunc wrapper: numba builds one per kernel, a C-callable twin
for taking its address or passing it as a first-class function, which rtloop never does; building them
was a tenth of a cold start's compiling."""

STALE_S = 86400.0
"""Cache folders of other source states unused this long are removed."""


def kernel(fn: Any = None, /, *, internal: bool = False, **options: Any) -> Any:
    """``numba.njit`` with :data:`KERNEL_OPTIONS`, as ``@kernel`` or ``@kernel(nogil=True, ...)``;
    ``options`` are numba's and override them (``cache=False``).

    ``internal``: a kernel that only other kernels call, never Python. It is compiled without numba's
    CPython wrapper too (the boxing of its arguments and result: 40 such kernels were ~6 % of a cold
    start's compiling). numba would jump to the missing wrapper on a call from Python and crash the
    process, so such a call raises TypeError instead; ``py_func`` still runs it as Python.
    ``tests/test_jitcache.py`` checks that no Python code calls one."""
    import numba  # here, not above: configure() must run before numba reads its settings

    opts = {**KERNEL_OPTIONS, **options}
    if internal:
        opts["no_cpython_wrapper"] = True

    def build(f: Any) -> Any:
        d = numba.njit(**opts)(f)
        if internal:
            d.__class__ = _internal_class(type(d))
        return d

    return build if fn is None else build(fn)


class CompileEvents:
    """Calls ``on_start(data)`` and ``on_end(data)`` for each kernel numba starts and finishes compiling in
    this process (its ``numba:compile`` events; ``data`` holds the ``dispatcher`` and its ``args`` types),
    from the compiling thread, until :meth:`close`."""

    def __init__(self, on_start: Any = None, on_end: Any = None) -> None:
        from numba.core import event

        class Listener(event.Listener):
            def on_start(self, ev: Any) -> None:
                if on_start is not None:
                    on_start(ev.data)

            def on_end(self, ev: Any) -> None:
                if on_end is not None:
                    on_end(ev.data)

        self.listener = Listener()
        event.register("numba:compile", self.listener)

    def close(self) -> None:
        from numba.core import event

        event.unregister("numba:compile", self.listener)


class CompileCount(CompileEvents):
    """How many kernels this process has compiled since it was made (one per kernel numba finishes,
    callees and numba's own implementations included) until :meth:`close`."""

    def __init__(self) -> None:
        self.count = 0  # incremented by the compiling thread only
        super().__init__(on_end=self._ended)

    def _ended(self, data: Any) -> None:
        self.count += 1


_INTERNAL: dict[type, type] = {}


def _internal_class(base: type) -> type:
    """numba's dispatcher class ``base`` with a call from Python refused (see :func:`kernel`)."""
    if base not in _INTERNAL:

        def __call__(self: Any, *args: Any, **kwargs: Any) -> Any:
            raise TypeError(
                f"{self.py_func.__module__}.{self.py_func.__qualname__} is an internal kernel (compiled "
                "without a CPython wrapper): call it from a kernel, or its py_func from Python"
            )

        _INTERNAL[base] = type(f"Internal{base.__name__}", (base,), {"__call__": __call__})
    return _INTERNAL[base]


def _stamps(packages: Sequence[Path]) -> list[tuple[str, int, int]]:
    """(path relative to the package's parent, e.g. ``sim_backends/plant.py``; mtime in ns; size) of each
    kernel-visible source, sorted. Plain ``os.scandir``: this runs at every start (pathlib took 15 ms)."""
    out: list[tuple[str, int, int]] = []

    def walk(folder: str, rel: str) -> None:
        with os.scandir(folder) as it:
            for entry in it:
                name = entry.name
                if entry.is_dir(follow_symlinks=True):
                    sub = f"{rel}/{name}"
                    if name != "__pycache__" and sub not in SKIP:
                        walk(entry.path, sub)
                elif name.endswith(".py"):
                    st = entry.stat()
                    out.append((f"{rel}/{name}", st.st_mtime_ns, st.st_size))

    for base in packages:
        if base.is_dir():
            walk(str(base), base.name)
    return sorted(out)


def fingerprint(packages: Sequence[Path]) -> str:
    """A digest of the stamps of the kernel-visible sources in the package folders ``packages``."""
    h = hashlib.blake2b(digest_size=8)
    for rel, mtime_ns, size in _stamps(packages):
        h.update(f"{rel}\0{mtime_ns}\0{size}\n".encode())
    return h.hexdigest()


def cache_dir(packages: Sequence[Path], base: Path) -> Path:
    """``base/<the install's location>/<fingerprint>``."""
    where = hashlib.blake2b(str(packages[0].resolve()).encode(), digest_size=6).hexdigest()
    return base / where / fingerprint(packages)


def package_dirs() -> list[Path]:
    """The folders of the installed ``PACKAGES`` (found, not imported)."""
    out = [Path(__file__).resolve().parent]  # rtloop itself: this module's folder
    for name in PACKAGES[1:]:
        spec = importlib.util.find_spec(name)
        if spec is not None and spec.submodule_search_locations:
            out.append(Path(next(iter(spec.submodule_search_locations))).resolve())
    return out


def _prune(current: Path) -> None:
    import shutil  # rarely needed: not on every start

    now = time.time()
    for other in current.parent.iterdir():
        try:
            if other != current and other.is_dir() and now - other.stat().st_mtime > STALE_S:
                shutil.rmtree(other, ignore_errors=True)
        except OSError:
            continue


def configure() -> None:
    """Set ``NUMBA_CACHE_DIR`` to this source state's folder under the user's ``NUMBA_CACHE_DIR``, else
    under the user's cache (``$XDG_CACHE_HOME/rtloop/numba``, else ``~/.cache/rtloop/numba``); left as it
    is when rtloop chose it in a parent process, or when the folder cannot be written (numba's default
    stays then, or the user's folder as given)."""
    given = os.environ.get("NUMBA_CACHE_DIR")
    if given and given == os.environ.get("RTLOOP_JITCACHE_DIR"):
        return
    try:
        xdg = os.environ.get("XDG_CACHE_HOME")
        base = Path(given) if given else (Path(xdg) if xdg else Path.home() / ".cache") / "rtloop" / "numba"
        path = cache_dir(package_dirs(), base)
        path.mkdir(parents=True, exist_ok=True)
        os.utime(path)  # in use: not pruned by another source state
        if not os.access(path, os.W_OK):
            return
        _prune(path)
    except (OSError, RuntimeError, ValueError, ImportError):
        return
    os.environ["NUMBA_CACHE_DIR"] = os.environ["RTLOOP_JITCACHE_DIR"] = str(path)
    import sys

    config = sys.modules.get("numba.core.config")
    if config is not None:  # numba imported before rtloop: it read its settings already
        config.reload_config()
