"""Exception hierarchy.

Every error caused by what a user supplied (a point file, a spec, an option)
is an :class:`InputError`. Its message is one line that names the offending
file, line or key; the command line prints it and exits with status 2.
A fit that cannot be made from valid input (a sheet no B-spline can follow)
is a :class:`FitError`, not an input error: it is reported in the results and
the run goes on. Using a fitted attribute of an estimator before ``fit``
raises :class:`NotFittedError`.
Anything else is an internal error (exit status 1).
"""

from __future__ import annotations

__all__ = ["DataError", "FitError", "InputError", "MMCSAError", "NotFittedError", "SpecError"]


class MMCSAError(Exception):
    """Base class of all errors raised by mmcsa_sym."""


class InputError(MMCSAError, ValueError):
    """Bad user input: a file, a spec or an option. One-line message."""


class SpecError(InputError):
    """A model spec (TOML file or custom expression) is invalid."""


class DataError(InputError):
    """A point file or point array is invalid."""


class FitError(MMCSAError, ValueError):
    """A fit failed on valid input (e.g. a sheet that no B-spline can follow); the message says why.

    A ValueError, as SciPy's fitting routines raise, but not an :class:`InputError`:
    the input was fine, the data did not allow the fit.
    """


class NotFittedError(MMCSAError, ValueError, AttributeError):
    """A fitted attribute or result was used before ``fit``.

    A ValueError and an AttributeError, as scikit-learn's ``NotFittedError``, so
    that ``hasattr(est, "labels_")`` is False before ``fit``.
    """
