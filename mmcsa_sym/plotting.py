"""Figures. matplotlib is imported inside the functions only, never by the numerical core."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["SHEET_COLOURS", "plot_atlas", "plot_fit", "plot_thickness", "scatter_sheets"]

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


def _section_frame(est: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A plane across the wall: (centre, tangent t, normal n) at the reference nearest the
    centre of the references, so the section cuts the wall at right angles."""
    ok = np.isfinite(est.normals_).all(axis=1)
    refs, nrm = est.references_[ok], est.normals_[ok]
    i = int(np.argmin(np.linalg.norm(refs - np.median(refs, axis=0), axis=1)))
    n = nrm[i]
    # The tangent of least extent of the cloud: across a tube or a bend rather than along it.
    rel = refs - refs[i]
    rel_t = rel - np.outer(rel @ n, n)
    _, _, vt = np.linalg.svd(rel_t, full_matrices=False)
    t = vt[1] - (vt[1] @ n) * n
    return refs[i], t / np.linalg.norm(t), n


def _units(label: str, units: str | None) -> str:
    return f"{label} [{units}]" if units else label


def _mesh_faces(mesh: Any, max_faces: int) -> np.ndarray:
    step = max(1, len(mesh.faces) // max_faces)
    return mesh.faces[::step]


def _draw_meshes_3d(ax: Any, est: Any, max_faces: int, units: str | None) -> None:
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    lo, hi = [], []
    for sheet in est.sheets_:
        m = sheet.mesh
        colour = SHEET_COLOURS[sheet.index % len(SHEET_COLOURS)]
        if not len(m.faces) or m.faces.shape[1] != 3:
            # No mesh (mesh=False, or none could be made): the sheet's target points instead.
            tj = sheet.targets
            if len(tj) and tj.shape[1] == 3:
                ax.scatter(tj[:, 0], tj[:, 1], tj[:, 2], s=8, c=colour,
                           label=f"sheet {sheet.index} targets (no mesh)")
                lo.append(tj.min(axis=0))
                hi.append(tj.max(axis=0))
            continue
        tri = m.vertices[_mesh_faces(m, max_faces)]
        ax.add_collection3d(Poly3DCollection(tri, facecolor=colour, edgecolor="none",
                                             alpha=0.45, label=f"sheet {sheet.index}"))
        lo.append(m.vertices.min(axis=0))
        hi.append(m.vertices.max(axis=0))
    if lo:
        lo, hi = np.min(lo, axis=0), np.max(hi, axis=0)
        _true_aspect(ax, lo, hi)
    for name, setter in zip("xyz", (ax.set_xlabel, ax.set_ylabel, ax.set_zlabel), strict=True):
        setter(_units(name, units), fontsize=8)
    ax.tick_params(labelsize=7)
    ax.legend(loc="upper left", fontsize=7)


def _middle_and_thickness(est: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices of the middle surface (from sheet 0 half a wall along its normal), faces and the
    thickness at every vertex."""
    m = est.sheets_[0].mesh
    t = m.thickness
    mid = m.vertices + 0.5 * np.nan_to_num(t)[:, None] * m.normals
    return mid, m.faces, t


def _true_aspect(ax: Any, lo: np.ndarray, hi: np.ndarray) -> None:
    """3-D axes over [lo, hi] in true proportions, with fewer ticks on the shorter axes: a
    short axis with the default six ticks prints its labels on top of each other."""
    from matplotlib.ticker import MaxNLocator

    extent = np.maximum(hi - lo, 1e-9 * np.max(hi - lo))
    ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), zlim=(lo[2], hi[2]))
    ax.set_box_aspect(extent)
    for axis, share in zip((ax.xaxis, ax.yaxis, ax.zaxis), extent / extent.max(), strict=True):
        axis.set_major_locator(MaxNLocator(nbins=max(2, round(6 * float(share)))))


def _draw_thickness_3d(fig: Any, ax: Any, est: Any, max_faces: int, units: str | None,
                       norm: Any, cmap: Any) -> None:
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    V, F, t = _middle_and_thickness(est)
    if len(F) and F.shape[1] == 3:
        F = F[::max(1, len(F) // max_faces)]
        ft = np.nanmean(t[F], axis=1)
        keep = np.isfinite(ft)
        poly = Poly3DCollection(V[F[keep]], facecolor=cmap(norm(ft[keep])), edgecolor="none")
        ax.add_collection3d(poly)
        lo, hi = V.min(axis=0), V.max(axis=0)
        _true_aspect(ax, lo, hi)
    elif est.thickness_.shape[1]:
        # No mesh: the thickness at the reference points.
        r, tr = est.references_, est.thickness_[:, 0]
        ok = np.isfinite(tr)
        ax.scatter(r[ok, 0], r[ok, 1], r[ok, 2], s=12, c=cmap(norm(tr[ok])))
    thin = est.thin_references()
    if thin.size:
        r = est.references_[thin]
        ax.scatter(r[:, 0], r[:, 1], r[:, 2], marker="o", s=30, facecolors="none",
                   edgecolors="k", label=f"thinner than {est.min_thickness:g}")
        ax.legend(loc="upper left", fontsize=7)
    for name, setter in zip("xyz", (ax.set_xlabel, ax.set_ylabel, ax.set_zlabel), strict=True):
        setter(_units(name, units), fontsize=8)
    ax.tick_params(labelsize=7)


def _draw_thickness_2d(ax: Any, est: Any, norm: Any, cmap: Any) -> None:
    """The middle curve as segments coloured by the thickness."""
    from matplotlib.collections import LineCollection

    V, F, t = _middle_and_thickness(est)
    if len(F):
        seg_t = np.nanmean(t[F], axis=1)
        keep = np.isfinite(seg_t)
        ax.add_collection(LineCollection(V[F[keep]], colors=cmap(norm(seg_t[keep])), lw=3))
        ax.autoscale()


def _thickness_norm(est: Any) -> tuple[Any, Any]:
    import matplotlib as mpl

    t = est.thickness_[np.isfinite(est.thickness_)]
    mesh_t = np.concatenate([sh.mesh.thickness for sh in est.sheets_]) if est.sheets_ else t
    mesh_t = mesh_t[np.isfinite(mesh_t)]
    allt = np.concatenate([t, mesh_t])
    if allt.size == 0:
        return mpl.colors.Normalize(0, 1), mpl.colormaps["viridis"]
    lo, hi = np.percentile(allt, [1, 99])
    if not hi > lo:
        lo, hi = lo - 0.5 * abs(lo) - 1e-12, hi + 0.5 * abs(hi) + 1e-12
    return mpl.colors.Normalize(lo, hi), mpl.colormaps["viridis"]


def plot_thickness(est: Any, path: str | Path, *, units: str | None = "input units",
                   max_faces: int = 150000) -> None:
    """The wall thickness over the middle surface (or along the middle curve), with a colour bar.

    Reference points thinner than ``est.min_thickness`` are circled.
    """
    plt = _pyplot()
    norm, cmap = _thickness_norm(est)
    d = est.targets_.shape[2]
    if d == 3:
        fig = plt.figure(figsize=(8, 6.5))
        ax = fig.add_subplot(projection="3d")
        _draw_thickness_3d(fig, ax, est, max_faces, units, norm, cmap)
    else:
        fig, ax = plt.subplots(figsize=(8, 5))
        _draw_thickness_2d(ax, est, norm, cmap)
        thin = est.thin_references()
        if thin.size:
            r = est.references_[thin]
            ax.scatter(r[:, 0], r[:, 1], marker="o", s=40, facecolors="none", edgecolors="k",
                       label=f"thinner than {est.min_thickness:g}")
            ax.legend(fontsize=8)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel(_units("x", units))
        ax.set_ylabel(_units("y", units))
    sm = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
    # The 3-D axes' z label sits outside their box: the bar keeps clear of it (as in preview).
    fig.colorbar(sm, ax=ax, shrink=0.7, pad=0.14 if d == 3 else 0.05,
                 label=_units("wall thickness", units))
    t = est.thickness_[np.isfinite(est.thickness_)]
    stats = (f"median {np.median(t):.4g}, min {np.min(t):.4g}, max {np.max(t):.4g}"
             if t.size else "no wall: one sheet")
    ax.set_title(f"wall thickness (sheet 0 to sheet 1) over the middle surface\n{stats}",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_fit(
    est: Any,
    points: np.ndarray,
    path: str | Path,
    *,
    max_points: int = 20000,
    max_faces: int = 150000,
    title: str | None = None,
    units: str | None = "input units",
) -> None:
    """Preview of a fit: the sheets, a section across the wall and the thickness map.

    3-D clouds: the sheet meshes in 3-D, the thickness over the middle surface, and a section
    across the wall at the reference point nearest the middle of the cloud (its tangent across,
    its oriented normal up, so sheet 0 is below). 2-D clouds: the labelled points with the
    sheets' polylines and targets, and the thickness along the middle curve.

    Parameters
    ----------
    est : MMCSA
        A fitted estimator.
    points : (n, d) float
    path : where to save the PNG
    max_points : int
        The cloud is thinned (deterministically) to at most this many points.
    max_faces : int
        At most this many faces of each mesh are drawn.
    units : str, optional
        Axis unit label.
    """
    plt = _pyplot()
    points = np.asarray(points, dtype=float)
    step = max(1, len(points) // max_points)
    pts, labels = points[::step], est.labels_[::step]
    targets = est.targets_
    s = targets.shape[1]
    d = points.shape[1]
    norm, cmap = _thickness_norm(est)
    if d == 3:
        fig = plt.figure(figsize=(16, 5.2))
        ax_mesh = fig.add_subplot(1, 3, 1, projection="3d")
        _draw_meshes_3d(ax_mesh, est, max_faces, units)
        ax_mesh.set_title("sheet meshes", fontsize=9)
        ax_t = fig.add_subplot(1, 3, 2, projection="3d")
        _draw_thickness_3d(fig, ax_t, est, max_faces, units, norm, cmap)
        # The 3-D axes' z label sits outside their box: the bar keeps clear of it.
        fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap=cmap), ax=ax_t, shrink=0.6,
                     pad=0.14, label=_units("wall thickness", units))
        ax_t.set_title("thickness over the middle surface", fontsize=9)
        ax = fig.add_subplot(1, 3, 3)
        c, t, n = _section_frame(est)
        b = np.cross(n, t)
        width = 1.0 * float(np.nanmedian(est.radius_))
        rel = pts - c
        keep = np.abs(rel @ b) < 0.25 * width
        scatter_sheets(ax, rel[keep] @ np.stack([t, n]).T, labels[keep], size=3.0, alpha=0.5)
        for sheet in est.sheets_:
            if not len(sheet.mesh.vertices):
                continue
            v = sheet.mesh.vertices - c
            near = np.abs(v @ b) < 0.5 * est.mesh_spacing_
            q = v[near] @ np.stack([t, n]).T
            q = q[np.argsort(q[:, 0])]
            colour = SHEET_COLOURS[sheet.index % len(SHEET_COLOURS)]
            ax.plot(q[:, 0], q[:, 1], ".", ms=2.5, c=colour, label=f"sheet {sheet.index} mesh")
        tr = targets - c
        tk = np.abs(np.nanmean(tr, axis=1) @ b) < 0.5 * float(np.nanmedian(est.radius_))
        for j in range(s):
            q = tr[tk, j]
            q = q[np.isfinite(q).all(axis=1)] @ np.stack([t, n]).T
            ax.scatter(q[:, 0], q[:, 1], s=30, marker="x",
                       c=SHEET_COLOURS[j % len(SHEET_COLOURS)], label=f"sheet {j} targets")
        ax.set_xlabel(_units("across the section (tangent)", units))
        ax.set_ylabel(_units("along the normal (sheet 0 below)", units))
        ax.set_title(f"section across the wall, slab of width {0.5 * width:.3g}", fontsize=9)
        ax.legend(loc="best", fontsize=7, markerscale=2)
    else:
        fig, (ax, ax_t) = plt.subplots(1, 2, figsize=(14, 5))
        scatter_sheets(ax, pts, labels, size=2.0)
        for sheet in est.sheets_:
            colour = SHEET_COLOURS[sheet.index % len(SHEET_COLOURS)]
            for idx, closed in sheet.mesh.polylines():
                v = sheet.mesh.vertices[np.append(idx, idx[0]) if closed else idx]
                ax.plot(v[:, 0], v[:, 1], "-", c=colour, lw=1.2)
        for j in range(s):
            tj = targets[:, j]
            tj = tj[np.all(np.isfinite(tj), axis=1)]
            ax.scatter(tj[:, 0], tj[:, 1], s=14, marker="x",
                       c=SHEET_COLOURS[j % len(SHEET_COLOURS)], label=f"sheet {j}")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel(_units("x", units))
        ax.set_ylabel(_units("y", units))
        ax.legend(loc="best", fontsize=8)
        ax.set_title("labelled points, sheets (lines) and targets (x)", fontsize=9)
        _draw_thickness_2d(ax_t, est, norm, cmap)
        ax_t.set_aspect("equal", adjustable="datalim")
        ax_t.set_xlabel(_units("x", units))
        ax_t.set_ylabel(_units("y", units))
        fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap=cmap), ax=ax_t,
                     label=_units("wall thickness", units))
        ax_t.set_title("thickness along the middle curve", fontsize=9)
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
        _true_aspect(ax, lo, hi)
        ax.view_init(*view)
        ax.set_title(f"sheet {j}: {len(patches)} patches")
        ax.set_axis_off()
    fig.suptitle(title or "B-spline atlas, one colour per patch")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
