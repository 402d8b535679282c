"""Figures. matplotlib is imported inside the functions only, never by the numerical core."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["SHEET_COLOURS", "plot_fit", "scatter_sheets"]

SHEET_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only: works with no display, in CI and workers
    import matplotlib.pyplot as plt

    return plt


def scatter_sheets(
    ax: Any,
    points: np.ndarray,
    labels: np.ndarray | None = None,
    *,
    size: float = 1.0,
    alpha: float = 0.35,
    basis: np.ndarray | None = None,
    centre: np.ndarray | None = None,
    axes: tuple[int, int] = (0, 1),
) -> None:
    """Scatter a cloud, coloured by sheet label (grey for -1 / unlabelled).

    Parameters
    ----------
    ax : matplotlib Axes
    points : (n, d) float
    labels : (n,) int, optional
    basis, centre : optional projection (rows of ``basis``) applied to 3-D points
    axes : which projected coordinates to show
    """
    pts = points if basis is None else (points - centre) @ basis.T
    pts = pts[:, list(axes)]
    if labels is None:
        ax.scatter(pts[:, 0], pts[:, 1], s=size, c="0.5", alpha=alpha, linewidths=0)
        return
    for j in np.unique(labels):
        m = labels == j
        colour = "0.6" if j < 0 else SHEET_COLOURS[int(j) % len(SHEET_COLOURS)]
        ax.scatter(pts[m, 0], pts[m, 1], s=size, c=colour, alpha=alpha, linewidths=0)


def plot_fit(
    est: Any,
    points: np.ndarray,
    path: str | Path,
    *,
    max_points: int = 20000,
    title: str | None = None,
) -> None:
    """Preview of a fit: the labelled cloud and the target points of every sheet.

    2-D clouds get one panel; 3-D clouds a plan view and a section across the wall.

    Parameters
    ----------
    est : MMCSA
        A fitted estimator.
    points : (n, d) float
    path : where to save the PNG
    max_points : int
        The cloud is thinned (deterministically) to at most this many points.
    """
    plt = _pyplot()
    points = np.asarray(points, dtype=float)
    step = max(1, len(points) // max_points)
    pts, labels = points[::step], est.labels_[::step]
    targets = est.targets_
    s = targets.shape[1]
    d = points.shape[1]
    if d == 2:
        fig, axs = plt.subplots(1, 1, figsize=(8, 5))
        axs = [axs]
        views = [(None, None, (0, 1))]
    else:
        fig, axs = plt.subplots(1, 2, figsize=(12, 5))
        c = points.mean(axis=0)
        _, _, vt = np.linalg.svd(points[:: max(1, len(points) // 5000)] - c, full_matrices=False)
        views = [(vt, c, (0, 1)), (vt, c, (0, 2))]
    for panel, (ax, (basis, centre, axes)) in enumerate(zip(axs, views, strict=True)):
        keep_pts = np.ones(len(pts), dtype=bool)
        keep_t = np.ones(len(targets), dtype=bool)
        if panel == 1:
            # A section: only what lies in a slab across the middle of the wall.
            v_pts = (pts - centre) @ basis[1]
            v_ref = (np.nanmean(targets, axis=1) - centre) @ basis[1]
            half = 0.04 * np.ptp(v_pts)
            spacing = np.nanmedian(np.abs(np.diff(np.sort(v_ref)))) if len(v_ref) > 1 else 0
            keep_pts = np.abs(v_pts) < half
            keep_t = np.abs(v_ref) < max(half, 2 * spacing)
        scatter_sheets(
            ax,
            pts[keep_pts],
            labels[keep_pts],
            basis=basis,
            centre=centre,
            axes=axes,
            size=2.0 if panel else 1.0,
        )
        for j in range(s):
            tj = targets[keep_t, j]
            tj = tj[np.all(np.isfinite(tj), axis=1)]
            if basis is not None:
                tj = (tj - centre) @ basis.T
            tj = tj[:, list(axes)]
            ax.scatter(
                tj[:, 0],
                tj[:, 1],
                s=14,
                marker="x",
                c=SHEET_COLOURS[j % len(SHEET_COLOURS)],
                label=f"sheet {j} targets",
            )
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(loc="best", fontsize=8, markerscale=1.5)
    if d == 3:
        axs[0].set_title("plan (two main directions)")
        axs[1].set_title("section: a slab across the middle (normal axis stretched)")
        axs[1].set_aspect("auto")
    n_fail = int(np.count_nonzero(~est.success_))
    fig.suptitle(
        title
        or f"{est.spec_.name}: {len(est.references_)} local models, "
        f"{n_fail} failed; {len(points)} points"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
