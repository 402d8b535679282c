"""Figures. matplotlib is imported inside the functions only, never by the numerical core."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["SHEET_COLOURS", "plot_atlas", "plot_fit", "scatter_sheets"]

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


def plot_atlas(
    sheets: list[tuple[np.ndarray, np.ndarray, list]],
    path: str | Path,
    *,
    title: str | None = None,
    cut: bool = True,
    view: tuple[float, float] = (28.0, -58.0),
) -> None:
    """3-D view of the B-spline atlas of every sheet, each patch in its own colour.

    Every mesh triangle is drawn on the patch whose core owns its first vertex (its corners
    projected onto that patch), so the picture shows the patches themselves, tiled as the atlas
    uses them.

    Parameters
    ----------
    sheets : list of (vertices (p, 3), faces (f, 3), patches)
        The mesh and the SurfacePatch list of each sheet (one panel per sheet).
    path : where to save the PNG
    cut : bool
        Leave out the triangles with y > 0 (a cut-away view that shows the inside).
    view : (elevation, azimuth) in degrees
    """
    plt = _pyplot()
    from matplotlib import colormaps
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    cmap = colormaps["tab20"]
    light = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    fig = plt.figure(figsize=(6.5 * len(sheets), 6))
    for j, (vertices, faces, patches) in enumerate(sheets):
        ax = fig.add_subplot(1, len(sheets), j + 1, projection="3d")
        owner = np.full(len(vertices), -1)
        for k in range(len(patches) - 1, -1, -1):  # the first patch owning a vertex wins
            owner[patches[k].core] = k
        tri = faces[owner[faces[:, 0]] >= 0]
        centroid = vertices[tri].mean(axis=1)
        if cut:
            tri = tri[centroid[:, 1] <= 0]
        polys = np.empty((len(tri), 3, 3))
        colours = np.empty((len(tri), 4))
        for k, patch in enumerate(patches):
            mine = owner[tri[:, 0]] == k
            if not mine.any():
                continue
            corners = patch.project(vertices[tri[mine]].reshape(-1, 3)).reshape(-1, 3, 3)
            polys[mine] = corners
            n = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), np.finfo(float).tiny)
            shade = 0.45 + 0.55 * np.abs(n @ light)
            colours[mine] = np.c_[np.array(cmap(k % 20)[:3])[None] * shade[:, None],
                                  np.ones(mine.sum())]
        ax.add_collection3d(Poly3DCollection(polys, facecolors=colours, linewidths=0))
        lo, hi = vertices.min(axis=0), vertices.max(axis=0)
        ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), zlim=(lo[2], hi[2]))
        ax.set_box_aspect(hi - lo)
        ax.view_init(*view)
        ax.set_title(f"sheet {j}: {len(patches)} patches")
        ax.set_axis_off()
    fig.suptitle(title or "B-spline atlas, one colour per patch")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
