"""The errors a command ends on: one line on stderr naming the file or option and what is
wrong, and an exit status; raised anywhere below a command, caught once in `edge.cli`.

Exit 1: bad data in a file the command was given (`DataError`) or an output it cannot
write (`OutputError`: not writable, disk full). Exit 2: bad usage (`UsageError`) or
configuration (`edge.config.ConfigError`), which a restart would not mend (the unit's
`RestartPreventExitStatus=2`).
"""

from __future__ import annotations


class CommandError(Exception):
    """A command cannot go on; the message names the file or option."""

    exit_code = 1


class DataError(CommandError):
    """A file the command was given holds data it cannot use."""


class OutputError(CommandError):
    """An output the command cannot write."""


class UsageError(CommandError):
    """Arguments that cannot work together or with what is on disk."""

    exit_code = 2


def os_error_line(exc: OSError, path: object = None) -> str:
    """'PATH: what the OS said', for an OSError the command did not foresee."""
    where = exc.filename if exc.filename is not None else path
    reason = exc.strerror or str(exc)
    return f"{where}: {reason}" if where is not None else reason
