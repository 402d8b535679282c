"""Exception hierarchy.

Every error caused by what a user supplied (a point file, a spec, an option)
is an :class:`InputError`. Its message is one line that names the offending
file, line or key; the command line prints it and exits with status 2.
Anything else is an internal error (exit status 1).
"""

from __future__ import annotations

__all__ = ["DataError", "InputError", "MMCSAError", "SpecError"]


class MMCSAError(Exception):
    """Base class of all errors raised by mmcsa_sym."""


class InputError(MMCSAError, ValueError):
    """Bad user input: a file, a spec or an option. One-line message."""


class SpecError(InputError):
    """A model spec (TOML file or custom expression) is invalid."""


class DataError(InputError):
    """A point file or point array is invalid."""
