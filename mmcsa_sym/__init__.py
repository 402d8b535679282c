"""mmcsa_sym: Moving Multiple Curves/Surfaces Approximation of mixed point clouds."""

from __future__ import annotations

__version__ = "0.1.0"
