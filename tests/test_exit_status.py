"""The exit status a script reads is the command's, even when a SIGINT (a Ctrl-C as the command ends) lands
while the process exits: Python gives SIGINT back its default action early in its exit, and a signal then
killed the process instead (one CI run read -2 for a commissioning that had faulted, with exit 3)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

from tests.conftest import ROOT

# SIGINT handled as Python sets it up when started from a terminal (a child of a background job starts
# with SIGINT ignored, and Python leaves it so); then a global of the script's __main__, which Python
# destroys as it unloads its modules, after its own signal handling is gone, and which sends the process
# a SIGINT then
LATE = """
import os, signal, sys, time
signal.signal(signal.SIGINT, signal.default_int_handler)
class Late:
    def __del__(self):
        sys.stderr.write("SIGINT sent at exit\\n")
        sys.stderr.flush()
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)
late = Late()
"""


def _python(code: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], env=env, capture_output=True, text=True, timeout=120
    )


def test_a_sigint_as_the_process_unloads_keeps_the_commands_status() -> None:
    # `python -m rtloop run` on a missing rig file: bad input, exit 2, one line
    command = "import runpy; sys.argv = ['rtloop', 'run', '/nonexistent/rig.toml']; "
    r = _python(LATE + command + "runpy.run_module('rtloop', run_name='__main__')")
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 2 and "/nonexistent/rig.toml" in lines[0] and lines[1] == "SIGINT sent at exit"
    # without rtloop's entry point (the same exit with the same signal) the process dies of it
    bare = _python(LATE + "sys.exit(2)")
    assert bare.returncode == -2 and bare.stderr == "SIGINT sent at exit\n"


def test_a_sigint_while_threads_are_joined_leaves_at_once_with_the_status() -> None:
    r = _python(
        """
        import os, signal, sys, threading, time
        from rtloop.cli import common

        def late():  # a thread the exit waits for, which gets a SIGINT sent first
            time.sleep(0.2)
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(60)

        threading.Thread(target=late).start()
        common.keep_exit_status(3)
        sys.exit(3)
        """
    )
    assert r.returncode == 3, r.stderr  # not 60 s later: the communicate above would time out
    assert "Traceback" not in r.stderr
