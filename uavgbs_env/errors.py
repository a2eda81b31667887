"""The project's own error classes and the exit codes of every command.

Every error a user can cause (a bad file, parameter, route, option or output path) is
an instance of :class:`UAVGBSError`; the command line prints it as one line on stderr
and exits with :data:`EXIT_USAGE`. Any other exception is a bug and keeps its traceback.

Exit codes (the same for ``uavgbs`` and ``train.py``):

=====  ===================================================================
code   meaning
=====  ===================================================================
0      an answer: a route, a report, a trained model
1      proven infeasible: no route meets the constraints (or a checked route breaks a rule)
2      usage or input error: bad option, file, parameter, route or output path
3      stopped by a limit (time, iterations) without an answer
4      no route found by a heuristic or learned solver (not a proof that none exists)
130    interrupted (Ctrl-C)
=====  ===================================================================
"""

from __future__ import annotations

import re

EXIT_OK = 0
EXIT_INFEASIBLE = 1
EXIT_USAGE = 2
EXIT_LIMIT = 3
EXIT_NO_ROUTE = 4
EXIT_INTERRUPTED = 130


class UAVGBSError(Exception):
    """Base class of the errors a user's input can cause (exit status 2 on the CLI)."""


class UsageError(UAVGBSError):
    """A wrong option or combination of options."""


class OutputPathError(UAVGBSError):
    """An output path that cannot be written (a directory, under a file, read-only)."""


class ModelError(UAVGBSError):
    """A model file that cannot be loaded (corrupt, truncated, or not one of ours)."""


class TooLargeError(UAVGBSError, MemoryError):
    """An instance or a request whose memory estimate is over the budget (refused before any
    work, with the estimate: exit status 2)."""


class LimitError(Exception):
    """Stopped by a limit the user set (``--time-limit``) before an answer: one line on the
    command line, exit status :data:`EXIT_LIMIT` (what was done is kept, e.g. in the store)."""


class ArgumentError(UAVGBSError, ValueError):
    """A bad argument to a public function (also a ``ValueError`` for Python callers)."""


_ANSI = re.compile(r"\x1b\[[0-9;?]*[ -/]*[@-~]")


def one_line(message: object) -> str:
    """A message as one line: ANSI colour codes stripped, control characters (a newline in a
    file name) escaped."""
    text = _ANSI.sub("", str(message))
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
