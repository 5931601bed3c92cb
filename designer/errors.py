"""The one base class of every error that is the user's to fix (bad model, spec, option, infeasible design).

The CLI prints such an error as one ``error:`` line and exits with code 2; anything else that escapes
is a bug in dbsynth, reported as ``internal error`` with the traceback in a log file.  Each concrete
error also derives from the builtin it refines (``ValueError``, ``MemoryError``, …), so API users can
keep catching those.
"""

from __future__ import annotations

__all__ = ["UserError"]


class UserError(Exception):
    """A problem with the user's input or request; the message names the parameter and the fix."""
