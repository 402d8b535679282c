"""The files of ``mmcsa-sym fit`` (see README.md), written as one transaction.

The formats come from the writer registries of :mod:`mmcsa_sym.io.writers`, keyed by
extension: a 3-D sheet is a mesh (:data:`~mmcsa_sym.io.writers.MESH_WRITERS`: PLY with every
per-vertex value, or OBJ), a 2-D sheet an ordered polyline table, and the labelled points a point
set (:data:`~mmcsa_sym.io.writers.POINT_WRITERS`).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mmcsa_sym.io.writers import (
    MESH_WRITERS,
    staged_output,
    write_csv,
    write_json,
    write_mesh,
    write_points,
)

if TYPE_CHECKING:
    from collections.abc import Callable

    from mmcsa_sym.estimator import MMCSA

__all__ = [
    "MESH_FORMATS",
    "targets_table",
    "write_fit",
    "write_sheet",
    "write_side_points",
]

#: The formats a 3-D sheet can be written in (``--mesh-format``), from the mesh registry.
MESH_FORMATS: tuple[str, ...] = tuple(ext.lstrip(".") for ext in MESH_WRITERS)


def targets_table(est: MMCSA) -> tuple[list[str], list[list[Any]]]:
    """Header and rows of ``targets.csv``: one row per (reference, sheet).

    ``success`` is 1 only where that target point exists (a NaN target is never a success);
    ``thickness`` is the distance to the next sheet along the normal (NaN on the last) and
    ``std`` the standard error of the target along the normal. With ``model="auto"`` a last
    column ``model`` names the model chosen at the reference point.

    Returns
    -------
    header : list of str   ``reference,sheet,x,y[,z],success,thickness,std[,model]``
    rows : list of m*s rows
    """
    m, s, d = est.targets_.shape
    models = getattr(est, "models_", None)
    header = ["reference", "sheet", *"xyz"[:d], "success", "thickness", "std"]
    header += ["model"] if models else []
    thick = np.full((m, s), np.nan)
    thick[:, : s - 1] = est.thickness_
    ok = est.success_[:, None] & np.isfinite(est.targets_).all(axis=2)
    rows = []
    for i in range(m):
        for j in range(s):
            row = [i, j, *est.targets_[i, j].tolist(), bool(ok[i, j]),
                   float(thick[i, j]), float(est.target_std_[i, j])]
            rows.append([*row, models[i]] if models else row)
    return header, rows



def write_sheet(path: Path, sheet: Any, neighbour_thickness: np.ndarray | None = None) -> None:
    """Write one sheet: a mesh (3-D, in the format of ``path``'s extension) or a polyline CSV (2-D).

    3-D, PLY: vertex properties ``x, y, z, nx, ny, nz, thickness, std, thickness_std, quality``
    (``quality`` is the wall thickness at the vertex, to the next sheet or, on the last sheet,
    to the previous one: MeshLab colours by it) and ``face`` ``vertex_indices``; a space curve
    has an ``edge`` element instead of faces. 3-D, OBJ: the vertices, normals and faces (or
    ``l`` segments) only. 2-D: ``x,y,thickness,std``, the pieces in order,
    each closed piece repeating its first vertex at its end, pieces separated by a row of NaN.
    """
    mesh = sheet.mesh
    d = mesh.vertices.shape[1]
    if d == 3:
        quality = mesh.thickness if neighbour_thickness is None else neighbour_thickness
        props = {
            "nx": mesh.normals[:, 0], "ny": mesh.normals[:, 1], "nz": mesh.normals[:, 2],
            "thickness": mesh.thickness, "std": mesh.std, "thickness_std": mesh.thickness_std,
            "quality": quality,
        }
        cells = {"faces": mesh.faces} if mesh.faces.shape[1] == 3 else {"edges": mesh.faces}
        write_mesh(path, mesh.vertices, properties=props, **cells)
        return
    cols = np.column_stack([mesh.vertices, mesh.thickness, mesh.std])
    blocks = []
    for idx, closed in mesh.polylines():
        piece = cols[idx]
        blocks.append(np.vstack([piece, piece[:1]]) if closed else piece)
        blocks.append(np.full((1, 4), np.nan))
    rows = np.vstack(blocks[:-1]) if blocks else np.zeros((0, 4))
    write_csv(path, ["x", "y", "thickness", "std"], rows)


def write_side_points(path: Path, sheet: Any, points: np.ndarray) -> None:
    """The input points labelled with ``sheet``: normals and signed distance to the sheet."""
    if len(points):
        dist, nrm = sheet.distance_and_normals(points)
    else:
        nrm = np.zeros((0, points.shape[1]))
        dist = np.zeros(0)
    props = {f"n{c}": nrm[:, i] for i, c in enumerate("xyz"[: points.shape[1]])}
    write_points(path, points, {**props, "distance": dist})


def write_fit(
    est: MMCSA,
    out_dir: str | Path,
    *,
    overwrite: bool = False,
    preview: bool = True,
    points: np.ndarray | None = None,
    extra: dict[str, Any] | None = None,
    step: bool = False,
    step_unit: str = "MM",
    mesh_format: str = "ply",
) -> list[Path]:
    """Write the outputs of a fitted estimator into ``out_dir``, atomically.

    Parameters
    ----------
    est : MMCSA
        A fitted estimator.
    out_dir : path
    overwrite : bool
        Replace the files of an earlier run (otherwise a non-empty folder is an error).
    preview : bool
        Also render ``preview.png`` and ``thickness.png`` (needs ``points``).
    points : (n, d) float, optional
        The input cloud, for ``points-<j>`` and the figures.
    extra : dict, optional
        Merged into ``summary.json`` (e.g. the input file and what was dropped from it).
    step : bool
        Also write ``sheet-<j>.step``, the B-spline patches of every sheet that has some (needs
        the ``cad`` extra; checked before anything is written).
    step_unit : str
        Length unit the STEP files are labelled with (the coordinates are written unchanged).
    mesh_format : str
        Format of a 3-D ``sheet-<j>`` mesh, one of :data:`MESH_FORMATS` (``"ply"``, which keeps
        the thickness and errors per vertex, or ``"obj"``). 2-D sheets are always CSV.

    Returns
    -------
    list of Path
        The files written, in ``out_dir``.
    """
    from mmcsa_sym.parallel import threads

    # The side points' blends run on the fit's threads (results do not depend on them).
    with threads(getattr(est, "n_jobs", 1)):
        return _write_fit(est, out_dir, overwrite=overwrite, preview=preview, points=points,
                          extra=extra, step=step, step_unit=step_unit,
                          mesh_format=mesh_format)


def _last_wall(sheets: list, j: int, d: int) -> np.ndarray | None:
    """The wall thickness written with sheet ``j``: the last sheet has no next one, so its
    thickness is the previous pair's, seen from this side (None for the others)."""
    if j == len(sheets) - 1 and j > 0 and d == 3:
        sheet = sheets[j]
        return -sheets[j - 1].distance(sheet.mesh.vertices) if sheet.mesh.n_vertices \
            else np.zeros(0)
    return None


def _write_fit(est, out_dir, *, overwrite, preview, points, extra, step, step_unit,
               mesh_format) -> list[Path]:
    """:func:`write_fit` on the threads it set."""
    if mesh_format not in MESH_FORMATS:
        raise ValueError(f"mesh_format must be one of {', '.join(MESH_FORMATS)}, "
                         f"got {mesh_format!r}")
    if step:
        from mmcsa_sym.io.step import require_cad

        require_cad()
    from mmcsa_sym.parallel import map_each

    names = []
    with staged_output(out_dir, overwrite=overwrite) as stage:
        d = est.targets_.shape[2]
        ext = mesh_format if d == 3 else "csv"
        pext = "ply" if d == 3 else "csv"
        sheets = est.sheets_
        # One file per job, on the fit's workers: each is written by the same code wherever
        # it runs. The side points first: each blends every point of its side (the costliest).
        jobs: list[tuple[str, Callable[[Path], None]]] = []
        if points is not None:
            for j, sheet in enumerate(sheets):
                side = points[est.labels_ == j]
                jobs.append((f"points-{j}.{pext}",
                             lambda path, sheet=sheet, side=side: write_side_points(path, sheet,
                                                                                    side)))
        jobs.append(("labels.csv", lambda path: write_csv(
            path, ["index", "sheet"], np.column_stack([np.arange(len(est.labels_)),
                                                       est.labels_]))))
        for j, sheet in enumerate(sheets):
            jobs.append((f"sheet-{j}.{ext}", lambda path, j=j, sheet=sheet: write_sheet(
                path, sheet, _last_wall(sheets, j, d))))
        jobs.append(("targets.csv", lambda path: write_csv(path, *targets_table(est))))
        map_each(lambda job: job[1](stage / job[0]), jobs)
        # Listed as before the jobs were shared out: the tables, then each sheet and its side.
        names += ["targets.csv", "labels.csv"]
        for j in range(len(sheets)):
            names.append(f"sheet-{j}.{ext}")
            if points is not None:
                names.append(f"points-{j}.{pext}")
        if step:
            from mmcsa_sym.atlas import sheet_patches
            from mmcsa_sym.io.step import write_step

            for j, sheet in enumerate(est.sheets_):
                patches = sheet_patches(sheet)
                if patches:
                    write_step(stage / f"sheet-{j}.step", patches, unit=step_unit)
                    names.append(f"sheet-{j}.step")
        summary = est.summary()
        if extra:
            summary.update(extra)
        write_json(stage / "summary.json", summary)
        names.append("summary.json")
        if preview and points is not None:
            from mmcsa_sym.plotting import plot_fit, plot_thickness

            plot_fit(est, points, stage / "preview.png")
            names.append("preview.png")
            plot_thickness(est, stage / "thickness.png")
            names.append("thickness.png")
    return [Path(out_dir) / n for n in names]
