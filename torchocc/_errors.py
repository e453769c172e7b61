"""The package's input error, importable without torch (the command line's help needs nothing heavy)."""

from __future__ import annotations

__all__ = ["InputError"]


class InputError(ValueError):
    """Bad input to a torchocc function: the message names the argument and the problem."""


InputError.__module__ = "torchocc"  # its public name (torchocc.InputError), wherever it is defined
