"""The files of ``mmcsa-sym fit`` (see README.md), written as one transaction."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from mmcsa_sym.estimator import MMCSA
from mmcsa_sym.io import staged_output, write_csv, write_json, write_ply

__all__ = ["targets_table", "write_fit"]


def targets_table(est: MMCSA) -> tuple[list[str], list[list[Any]]]:
    """Header and rows of ``targets.csv``: one row per (reference, sheet).

    With ``model="auto"`` a last column ``model`` names the model chosen at the
    reference point; its sheets beyond that model's s are NaN rows.

    Returns
    -------
    header : list of str   ``reference,sheet,x,y[,z],success[,model]``
    rows : list of m*s rows
    """
    m, s, d = est.targets_.shape
    models = getattr(est, "models_", None)
    header = ["reference", "sheet", *"xyz"[:d], "success"] + (["model"] if models else [])
    rows = []
    for i in range(m):
        for j in range(s):
            row = [i, j, *est.targets_[i, j].tolist(), bool(est.success_[i])]
            rows.append([*row, models[i]] if models else row)
    return header, rows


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
        Also render ``preview.png`` (needs ``points``).
    points : (n, d) float, optional
        The input cloud, for the preview.
    extra : dict, optional
        Merged into ``summary.json`` (e.g. the input file and what was dropped from it).
    step : bool
        Also write ``sheet-<j>.step``, the B-spline patches of every sheet that has some (needs
        the ``cad`` extra; checked before anything is written).
    step_unit : str
        Length unit the STEP files are labelled with (the coordinates are written unchanged).

    Returns
    -------
    list of Path
        The files written, in ``out_dir``.
    """
    if step:
        from mmcsa_sym.io.step import require_cad

        require_cad()
    names = []
    with staged_output(out_dir, overwrite=overwrite) as stage:
        header, rows = targets_table(est)
        write_csv(stage / "targets.csv", header, rows)
        names.append("targets.csv")
        labels = np.column_stack([np.arange(len(est.labels_)), est.labels_])
        write_csv(stage / "labels.csv", ["index", "sheet"], labels)
        names.append("labels.csv")
        d = est.targets_.shape[2]
        for j in range(est.targets_.shape[1]):
            sheet = est.targets_[est.success_, j]
            # model="auto": a reference point with fewer sheets has none here.
            sheet = sheet[np.isfinite(sheet).all(axis=1)]
            if d == 3:
                write_ply(stage / f"sheet-{j}.ply", sheet)
                names.append(f"sheet-{j}.ply")
            else:
                write_csv(stage / f"sheet-{j}.csv", ["x", "y"], sheet)
                names.append(f"sheet-{j}.csv")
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
            from mmcsa_sym.plotting import plot_fit

            plot_fit(est, points, stage / "preview.png")
            names.append("preview.png")
    return [Path(out_dir) / n for n in names]
