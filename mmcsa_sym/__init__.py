"""mmcsa_sym: Moving Multiple Curves/Surfaces Approximation of mixed point clouds.

>>> from mmcsa_sym import MMCSA, load_model, read_points
>>> est = MMCSA("two-planes")                       # doctest: +SKIP
>>> est.fit(points).targets_.shape                  # doctest: +SKIP
(m, 2, 3)
"""

from __future__ import annotations

from mmcsa_sym._version import __version__
from mmcsa_sym.errors import (
    DataError,
    FitError,
    InputError,
    MMCSAError,
    NotFittedError,
    SpecError,
)

# Loaded on first use (PEP 562): `python -m mmcsa_sym.cli` imports this package before the
# command line can hold the signals of its start-up, which numpy's import must not meet
# (mmcsa_sym.cli).
_LAZY = {
    "MMCSA": "mmcsa_sym.estimator",
    "read_points": "mmcsa_sym.io",
    "ModelSpec": "mmcsa_sym.spec",
    "builtin_model_names": "mmcsa_sym.spec",
    "load_model": "mmcsa_sym.spec",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'mmcsa_sym' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "MMCSA",
    "DataError",
    "FitError",
    "InputError",
    "MMCSAError",
    "ModelSpec",
    "NotFittedError",
    "SpecError",
    "__version__",
    "builtin_model_names",
    "load_model",
    "read_points",
]
