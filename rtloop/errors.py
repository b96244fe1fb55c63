"""Errors that cross the command line: each maps to one exit status and one line of text.

Exit statuses (DESIGN, Command line): 0 success, 2 bad input (config, data, arguments), 3 a safety fault
or driver failure during a run, 130 interrupted.
"""

from __future__ import annotations

EXIT_OK = 0
EXIT_BAD_INPUT = 2
EXIT_FAULT = 3
EXIT_INTERRUPTED = 130


class RtloopError(Exception):
    """Base of rtloop's own errors; ``exit_code`` is what the command line returns for it."""

    exit_code: int = 1


class BadInputError(RtloopError):
    """A file, field or argument that is not what was expected.

    The message is one line: ``<source>: <where>: <expected>``, e.g.
    ``configs/x.toml: loop.period_s: expected a number > 0, got -0.001``.
    """

    exit_code = EXIT_BAD_INPUT

    def __init__(self, source: str, where: str | None, expected: str) -> None:
        self.source = str(source)
        self.where = where
        self.expected = expected
        parts = [self.source]
        if where:
            parts.append(where)
        parts.append(expected)
        super().__init__(": ".join(parts))

    def __reduce__(self) -> tuple[type[BadInputError], tuple[str, str | None, str]]:
        # picklable with its three fields, so it crosses a process pool intact
        return (type(self), (self.source, self.where, self.expected))


class RunFault(RtloopError):
    """A run ended on a latched safety fault or a driver failure (exit 3)."""

    exit_code = EXIT_FAULT
