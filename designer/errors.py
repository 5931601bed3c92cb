"""The one base class of every error that is the user's to fix (bad model, spec, option, infeasible design).

The CLI prints such an error as one ``error:`` line and exits with code 2; anything else that escapes
is a bug in dbsynth, reported as ``internal error`` with the traceback in a log file.  Each concrete
error also derives from the builtin it refines (``ValueError``, ``MemoryError``, …), so API users can
keep catching those.
"""

from __future__ import annotations

__all__ = ["UserError", "format_bytes"]


class UserError(Exception):
    """A problem with the user's input or request; the message names the parameter and the fix."""


def format_bytes(n: float) -> str:
    """A size for a message, in the unit that shows it (``1 KiB``, ``576 MiB``, ``8.8 GiB``): a refusal
    that printed ``need 0.0 GiB > memory_budget 0.0 GiB`` for a 1 KiB budget hid both sizes."""
    n = float(n)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if abs(n) < 1024:
            return f"{n:.0f} B" if unit == "B" else f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} TiB"
