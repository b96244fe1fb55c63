"""Where a daemon's control endpoint listens, and who may reach it.

:func:`parse_endpoint` reads ``--control``: ``unix`` (the default socket of the rig, :func:`default_socket`),
``unix:PATH``, ``tcp://HOST:PORT`` (only with a token file of mode 0600 or stricter, owned by the user:
:func:`read_token_file`) or ``off``. :func:`bind_unix` creates the socket mode 0600 (under a umask, so it
is never reachable by others, not even for an instant) in a folder of mode 0700, replaces the stale socket
of a daemon that died and refuses one that another daemon serves.
"""

from __future__ import annotations

import contextlib
import os
import re
import socket
import stat
from dataclasses import dataclass, field
from pathlib import Path

from rtloop.errors import BadInputError
from rtloop.wire import socket_folders


@dataclass(frozen=True)
class Endpoint:
    """Where the control endpoint listens: ``kind`` unix, tcp or off."""

    kind: str
    path: Path | None = None
    host: str = ""
    port: int = 0
    token: bytes | None = field(default=None, repr=False)

    def describe(self) -> str:
        if self.kind == "unix":
            return f"unix:{self.path}"
        if self.kind == "tcp":
            return f"tcp://{self.host}:{self.port}"
        return "off"


BACKLOG = 64
"""Connections waiting to be accepted: a burst of clients (a script, a flood) waits instead of being refused
while the endpoint's thread is busy (8 refused them with EAGAIN on a loaded machine)."""


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", name).strip("-.") or "rtloop"


def default_socket(rig_name: str) -> Path:
    """The default socket of a rig: ``<rig>.sock`` in the first of :func:`rtloop.wire.socket_folders`
    where its path is short enough for the system."""
    folders = socket_folders()
    name = f"{_slug(rig_name)}.sock"
    for folder in folders:
        if len(os.fsencode(str(folder / name))) <= 107:
            return folder / name
    return folders[-1] / name


def read_token_file(path: str | Path, source: str = "--control-token") -> bytes:
    """The token in ``path``; BadInputError unless it is a regular file of the owner's, mode 0600 or
    stricter (no bits for group or others), and not empty."""
    p = Path(path).expanduser()
    try:
        st = p.stat()
        data = p.read_bytes().strip()
    except OSError as exc:
        raise BadInputError(source, str(p), f"cannot read the token file ({exc.strerror or exc})") from None
    if not stat.S_ISREG(st.st_mode):
        raise BadInputError(source, str(p), "the token file is not a regular file")
    if st.st_mode & 0o077:
        raise BadInputError(
            source, str(p), f"the token file has mode {oct(st.st_mode & 0o777)}; expected 0600 (chmod 600)"
        )
    if st.st_uid != os.getuid():
        raise BadInputError(source, str(p), "the token file belongs to another user")
    if len(data) < 16:
        raise BadInputError(source, str(p), "the token is shorter than 16 characters")
    return data


def parse_endpoint(text: str | None, rig_name: str, token_file: str | None = None) -> Endpoint:
    """``--control`` (``unix`` / ``unix:PATH`` / ``tcp://HOST:PORT`` / ``off``; None: the default)."""
    t = (text or "unix").strip()
    if t == "off":
        return Endpoint("off")
    if t == "unix":
        return Endpoint("unix", default_socket(rig_name))
    if t.startswith("unix:"):
        path = t[5:]
        if not path:
            raise BadInputError("--control", t, "expected unix:PATH")
        return Endpoint("unix", Path(path).expanduser())
    if t.startswith("tcp://"):
        host, sep, port_s = t[6:].rpartition(":")
        host = host.strip("[]")
        try:
            port = int(port_s)
        except ValueError:
            port = -1
        if not sep or not host or not 0 <= port <= 65535:
            raise BadInputError("--control", t, "expected tcp://HOST:PORT, e.g. tcp://127.0.0.1:7070")
        if token_file is None:
            raise BadInputError(
                "--control", t, "TCP control needs --control-token FILE (a token in a file of mode 0600)"
            )
        return Endpoint("tcp", None, host, port, read_token_file(token_file))
    raise BadInputError("--control", t, "expected unix, unix:PATH, tcp://HOST:PORT or off")


def bind_unix(path: Path) -> socket.socket:
    """A listening Unix socket at ``path`` (mode 0600) in a folder of mode 0700 (created as needed); a
    stale socket of a daemon that died is replaced, a live one is bad input."""
    src = "--control"
    if len(os.fsencode(str(path))) > 107:
        raise BadInputError(
            src, f"unix:{path}", "the socket path is longer than 107 bytes; choose a shorter one"
        )
    folder = path.parent
    try:
        if not folder.exists():
            folder.mkdir(mode=0o700, parents=True)
            os.chmod(folder, 0o700)
        elif folder.name in ("rtloop", ".rtloop") or folder.name.startswith("rtloop-"):
            st = folder.stat()
            if st.st_uid != os.getuid():
                raise BadInputError(src, str(folder), "the socket folder belongs to another user")
            if st.st_mode & 0o077:
                os.chmod(folder, 0o700)
    except OSError as exc:
        raise BadInputError(
            src, str(folder), f"cannot create the socket folder ({exc.strerror or exc})"
        ) from None
    if path.exists() or path.is_symlink():
        if not stat.S_ISSOCK(path.lstat().st_mode):
            raise BadInputError(src, str(path), "exists and is not a socket")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            probe.settimeout(0.5)
            probe.connect(str(path))
        except OSError:
            with contextlib.suppress(OSError):
                path.unlink()  # a daemon that died left it: nobody listens
        else:
            raise BadInputError(src, str(path), "another daemon is serving this socket")
        finally:
            probe.close()
    # bound and listening under a temporary name, then renamed: a client that sees the path appear can
    # connect at once (between bind and listen it would be refused)
    tmp = folder / f".{path.name}.{os.getpid()}"
    if len(os.fsencode(str(tmp))) > 107:
        tmp = path  # no room for a temporary name: bound in place
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    old_umask = os.umask(0o177)  # the socket is created 0600: never reachable by others, not even briefly
    try:
        s.bind(str(tmp))
        os.chmod(tmp, 0o600)
        s.listen(BACKLOG)
        if tmp != path:
            os.replace(tmp, path)
    except OSError as exc:
        s.close()
        if tmp != path:
            with contextlib.suppress(OSError):
                tmp.unlink()
        raise BadInputError(src, str(path), f"cannot listen ({exc.strerror or exc})") from None
    finally:
        os.umask(old_umask)
    return s
