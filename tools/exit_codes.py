"""The one table of exit statuses of every ``aac`` command (docs/CONTRACTS.md, "Exit statuses").

Each command's ``--help`` epilog lists the statuses it can return (:func:`epilog`); the numbers
mean the same thing everywhere. 7 is reserved for the firmware's "drives refused to enable".
"""
from __future__ import annotations

import textwrap

__all__ = ["EXIT_OK", "EXIT_CHECK_FAILED", "EXIT_BAD_INPUT", "EXIT_RUNTIME", "EXIT_DRIVES_DOWN",
           "EXIT_FAULT", "EXIT_STOP_TIMEOUT", "EXIT_REFUSED_ENABLE", "EXIT_INTERNAL",
           "EXIT_INTERRUPTED", "MEANINGS", "epilog"]

EXIT_OK = 0
EXIT_CHECK_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_RUNTIME = 3
EXIT_DRIVES_DOWN = 4
EXIT_FAULT = 5
EXIT_STOP_TIMEOUT = 6
EXIT_REFUSED_ENABLE = 7
EXIT_INTERNAL = 70  # EX_SOFTWARE of sysexits.h
EXIT_INTERRUPTED = 130  # 128 + SIGINT, as shells report it

MEANINGS: dict[int, str] = {
    EXIT_OK: "success",
    EXIT_CHECK_FAILED: "the job ran but a check it was asked to make failed",
    EXIT_BAD_INPUT: "bad input: command line, configuration, scenario or budget file, output "
                    "folder (the message names the option, key, file, line or column)",
    EXIT_RUNTIME: "runtime failure: the CAN bus could not be opened, a solver failed",
    EXIT_DRIVES_DOWN: "the drives did not come up or failed to enable",
    EXIT_FAULT: "stopped on a fault while running (the log names it and the node)",
    EXIT_STOP_TIMEOUT: "the safe stop did not reach neutral in time (drives disabled anyway)",
    EXIT_REFUSED_ENABLE: "drives refused to enable: a position outside the stroke or not a pose",
    EXIT_INTERNAL: "internal error: a bug (a short line and the traceback on stderr)",
    EXIT_INTERRUPTED: "interrupted by SIGINT (Ctrl-C); nothing half-written",
}


def epilog(*codes: int, notes: dict[int, str] | None = None) -> str:
    """The ``--help`` epilog: 'exit status:' and one line per code (``notes`` override the
    meaning for this command)."""
    notes = notes or {}
    lines = ["exit status:"]
    for code in codes:
        lines += textwrap.wrap(notes.get(code, MEANINGS[code]), width=88,
                               initial_indent=f"  {code:>3}  ", subsequent_indent=" " * 7)
    return "\n".join(lines)
