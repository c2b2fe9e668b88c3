"""One exception type for every problem the user can fix (bad file, bad parameter)."""

from __future__ import annotations


class CiliaInputError(ValueError):
    """Bad input: the message names the file, row, column or parameter at fault.

    The CLI prints it without a traceback, and the app shows it as a notification while
    keeping whatever trace and fit were already loaded.
    """


class CiliaWarning(UserWarning):
    """Suspicious but usable input (e.g. a frame whose traced length is off)."""


class CiliaSolverError(RuntimeError):
    """An optimiser or solver did not succeed; the message says which and why.

    Raised to the caller instead of passing a failed solve on as a result.
    """


class CiliaCancelled(RuntimeError):
    """A long computation (a diagnosis) was cancelled through its ``cancel`` event."""
