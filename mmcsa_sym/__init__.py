"""mmcsa_sym: Moving Multiple Curves/Surfaces Approximation of mixed point clouds.

>>> from mmcsa_sym import MMCSA, load_model, read_points
>>> est = MMCSA("two-planes")                       # doctest: +SKIP
>>> est.fit(points).targets_.shape                  # doctest: +SKIP
(m, 2, 3)
"""

from __future__ import annotations

from mmcsa_sym.errors import (
    DataError,
    FitError,
    InputError,
    MMCSAError,
    NotFittedError,
    SpecError,
)
from mmcsa_sym.estimator import MMCSA
from mmcsa_sym.io import read_points
from mmcsa_sym.spec import ModelSpec, builtin_model_names, load_model

__version__ = "0.1.0"

__all__ = [
    "MMCSA",
    "DataError",
    "FitError",
    "InputError",
    "MMCSAError",
    "ModelSpec",
    "NotFittedError",
    "SpecError",
    "builtin_model_names",
    "load_model",
    "read_points",
]
