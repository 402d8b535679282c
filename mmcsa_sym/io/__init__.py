"""Reading point clouds and writing results.

Readers are chosen by file extension through the :data:`LOADERS` registry (``.xyz``, ``.txt``,
``.pts``, ``.csv``, ``.ply``, ``.npy``), and so are writers: :data:`POINT_WRITERS` (``.ply``,
``.csv``, ``.xyz``) and :data:`MESH_WRITERS` (``.ply``, ``.obj``). Every writer is atomic, and
:func:`staged_output` makes a whole output folder one transaction. The files of a fit are
written by :func:`mmcsa_sym.io.results.write_fit`, and STEP by :mod:`mmcsa_sym.io.step` (the
``cad`` extra).
"""

from __future__ import annotations

from mmcsa_sym.io.readers import LOADERS, PointFile, load_points, read_points, validate_points
from mmcsa_sym.io.writers import (
    MESH_WRITERS,
    POINT_WRITERS,
    atomic_write,
    staged_output,
    write_csv,
    write_json,
    write_mesh,
    write_obj,
    write_ply,
    write_points,
    write_xyz,
)

__all__ = [
    "LOADERS",
    "MESH_WRITERS",
    "POINT_WRITERS",
    "PointFile",
    "atomic_write",
    "load_points",
    "read_points",
    "staged_output",
    "validate_points",
    "write_csv",
    "write_json",
    "write_mesh",
    "write_obj",
    "write_ply",
    "write_points",
    "write_xyz",
]
