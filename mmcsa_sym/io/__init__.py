"""Reading point clouds and writing results.

Readers are chosen by file extension through the :data:`LOADERS` registry (``.xyz``, ``.txt``,
``.pts``, ``.csv``, ``.ply``, ``.npy``); every writer is atomic, and :func:`staged_output`
makes a whole output folder one transaction.
"""

from __future__ import annotations

from mmcsa_sym.io.readers import LOADERS, PointFile, load_points, read_points, validate_points
from mmcsa_sym.io.writers import atomic_write, staged_output, write_csv, write_json, write_ply

__all__ = [
    "LOADERS",
    "PointFile",
    "atomic_write",
    "load_points",
    "read_points",
    "staged_output",
    "validate_points",
    "write_csv",
    "write_json",
    "write_ply",
]
