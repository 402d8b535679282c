"""Figures of the reproduction report, in the spirit of the paper's (matplotlib, PNG).

A wall is a few hundredths thick over a unit-sized part, so views of the whole cloud cannot show
how well the sheets are separated. Every experiment figure therefore has four panels:

(a) the cloud (coloured by true side) and the reference points;
(b) the target points of every local model and the fitted B-spline sheets;
(c) a section across the wall: the offset of points, targets and fitted sheets from the true
    middle sheet, in units of the wall thickness d, along a row of reference points;
(d) the histogram of the target errors along the normal (outward positive), for the paper's
    objective and for ours.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from mmcsa_sym.bench.datasets import Dataset
from mmcsa_sym.bench.reproduce.experiments import (
    COMPARISON_METHODS,
    EXPERIMENTS,
    SWEEP_METHODS,
    Artifacts,
    Experiment,
    Protocol,
    outward_errors,
    over_references,
    sheet_points,
    true_offsets,
    wall_coordinates,
    wall_offset,
    wall_position,
)
from mmcsa_sym.plotting import SHEET_COLOURS
from mmcsa_sym.sheet import single_patches

__all__ = ["comparison_figure", "experiment_figure", "sweep_figure"]

TRUE_STYLE = {"color": "k", "lw": 0.8, "ls": "--"}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only: no display needed
    import matplotlib.pyplot as plt

    return plt


def _thin(n: int, most: int) -> np.ndarray:
    return np.arange(0, n, max(1, n // most))


def _binned(u: np.ndarray, o: np.ndarray, bins: int = 120) -> tuple[np.ndarray, np.ndarray]:
    """Mean of o in equal-width bins of u (empty bins dropped)."""
    if len(u) == 0:
        return u, o
    edges = np.linspace(u.min(), u.max(), bins + 1)
    k = np.clip(np.searchsorted(edges, u, side="right") - 1, 0, bins - 1)
    cnt = np.bincount(k, minlength=bins)
    su = np.bincount(k, u, minlength=bins)
    so = np.bincount(k, o, minlength=bins)
    ok = cnt > 0
    return su[ok] / cnt[ok], so[ok] / cnt[ok]


def _section_row(ds: Dataset) -> tuple[float, float]:
    """(v0, half width): the row of reference points nearest the middle, and the slab half width."""
    v = wall_position(ds, ds.references)[:, 1]
    vals = np.unique(np.round(v, 9))
    v0 = float(vals[np.argmin(np.abs(vals - np.median(v)))])
    extent = float(np.ptp(wall_position(ds, ds.points[::50])[:, 1]))
    return v0, 0.012 * max(extent, 1e-9)


# --------------------------------------------------------------------------- panels


def _true_index(ds: Dataset, targets: np.ndarray) -> np.ndarray:
    """(s,) int: the true sheet nearest to each found sheet, so colours match the true sides.

    A one-sheet method (MPA) keeps index 0.
    """
    s = targets.shape[1]
    if s != ds.n_sheets:
        return np.zeros(s, dtype=int)
    ok = np.all(np.isfinite(targets), axis=(1, 2))
    mean = [float(np.mean(wall_offset(ds, targets[ok, j]))) if ok.any() else 0.0
            for j in range(s)]
    true = true_offsets(ds)
    return np.array([int(np.argmin(np.abs(true - m))) for m in mean])


def _colour(j: int) -> str:
    return "0.6" if j < 0 else SHEET_COLOURS[int(j) % len(SHEET_COLOURS)]


def _scatter_sides(ax: Any, pts: np.ndarray, side: np.ndarray, size: float) -> None:
    for j in np.unique(side):
        m = side == j
        coords = [pts[m, i] for i in range(pts.shape[1])]
        ax.scatter(*coords, s=size, c=_colour(j), alpha=0.5, linewidths=0,
                   label="outliers" if j < 0 else f"side {j}")


def _sheet_curves(ax: Any, sheets: list, ds: Dataset, order: np.ndarray) -> None:
    """The fitted sheets over the reference points' region (surfaces as meshes)."""
    for j, sh in enumerate(sheets):
        if isinstance(sh, Exception):
            continue
        colour = _colour(order[j])
        if hasattr(sh, "support"):
            g = sh.support.shape[0]
            step = max(1, g // 40)
            grid = sh.sample(g, g)[::step, ::step]
            mask = sh.support[::step, ::step].copy()
            mask &= over_references(ds, grid.reshape(-1, 3)).reshape(mask.shape)
            grid = np.where(mask[..., None], grid, np.nan)
            ax.plot_surface(grid[..., 0], grid[..., 1], grid[..., 2], color=colour, alpha=0.35,
                            linewidth=0, antialiased=False)
        else:
            q = sheet_points(sh, ds)
            ax.plot(*[q[:, i] for i in range(q.shape[1])], color=colour, lw=1.2,
                    label=f"B-spline, side {order[j]}")


def _targets(ax: Any, targets: np.ndarray, order: np.ndarray, size: float = 14) -> None:
    for j in range(targets.shape[1]):
        tj = targets[:, j]
        tj = tj[np.all(np.isfinite(tj), axis=1)]
        ax.scatter(*[tj[:, i] for i in range(tj.shape[1])], s=size, marker="x",
                   c=_colour(order[j]), linewidths=0.8, label=f"targets, side {order[j]}")


def _section(
    ax: Any,
    ds: Dataset,
    *,
    labels: np.ndarray | None,
    methods: list[tuple[str, np.ndarray, list, str]],
    most: int,
) -> None:
    """Panel (c): offsets from the true middle sheet along a row of reference points."""
    if ds.kind == "surface":
        v0, half = _section_row(ds)
        pos, off = wall_coordinates(ds, ds.points)
        m = np.abs(pos[:, 1] - v0) < half
        where = f" (slab |v - {v0:.3g}| < {half:.2g})"
    else:
        v0, half = 0.0, np.inf
        sel = _thin(len(ds.points), most)
        pos, off = wall_coordinates(ds, ds.points[sel])
        m = np.ones(len(sel), dtype=bool)
        labels = None if labels is None else labels[sel]
        where = ""
    idx = np.flatnonzero(m)
    idx = idx[_thin(len(idx), most)]
    if labels is None:
        lab = np.full(len(idx), -1)
    else:
        lab = labels[m][_thin(m.sum(), most)]
        order = _true_index(ds, methods[0][1])
        lab = np.where(lab >= 0, order[np.clip(lab, 0, None)], -1)
    for j in np.unique(lab):
        k = lab == j
        ax.scatter(pos[idx[k], 0], off[idx[k]], s=2, c=_colour(j), alpha=0.3, linewidths=0)
    for o in true_offsets(ds):
        ax.axhline(o, **TRUE_STYLE)
    for name, targets, sheets, marker in methods:
        t = targets.reshape(-1, targets.shape[2])
        t = t[np.all(np.isfinite(t), axis=1)]
        tp, to = wall_coordinates(ds, t)
        keep = np.abs(tp[:, 1] - v0) < max(half * 4, 1e-9) if ds.kind == "surface" else slice(None)
        ax.scatter(tp[keep, 0], to[keep], s=28, marker=marker, c="k", linewidths=0.9,
                   label=f"targets, {name}", zorder=4)
        order = _true_index(ds, targets)
        for j, sh in enumerate(sheets):
            if isinstance(sh, Exception):
                continue
            q = sheet_points(sh, ds)
            qp, qo = wall_coordinates(ds, q)
            sel = np.abs(qp[:, 1] - v0) < half if ds.kind == "surface" else slice(None)
            u, o = _binned(qp[sel, 0], qo[sel])
            ax.plot(u, o, color=_colour(order[j]), lw=1.4, ls="-" if marker == "x" else ":",
                    label=f"B-spline, side {order[j]}, {name}")
    ax.set_ylabel("offset from the true middle sheet / d")
    ax.set_xlabel({"cylinder-scan": "arc length on the middle cylinder",
                   "double-helix": "helix parameter t = z / rise"}.get(ds.name, "x"))
    ax.set_title(f"(c) section across the wall{where}; dashed: true sheets", fontsize=9)


def _histogram(ax: Any, ds: Dataset, runs: dict[str, tuple[np.ndarray, float | None]]) -> None:
    errs = {k: outward_errors(ds, t) for k, (t, _) in runs.items()}
    allv = np.concatenate([v for v in errs.values() if len(v)]) if errs else np.zeros(1)
    lim = max(float(np.max(np.abs(allv))) if len(allv) else 0.0, 1e-12)
    bins = np.linspace(-lim, lim, 41)
    for (name, (_, err)), colour in zip(runs.items(), ("0.45", "#d62728"), strict=False):
        v = errs[name]
        label = f"{name}: err (14) = {err:.3g}" if err is not None else name
        ax.hist(v, bins=bins, histtype="stepfilled" if colour == "0.45" else "step",
                color=colour, alpha=0.6 if colour == "0.45" else 1.0, lw=1.5, label=label)
        if len(v):
            ax.axvline(float(np.mean(v)), color=colour, lw=1.0)
    ax.axvline(0.0, color="k", lw=0.6)
    ax.set_xlabel("target error along the normal / d (outward positive)")
    ax.set_ylabel("targets")
    ax.set_title("(d) target errors; vertical lines: means", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")


# --------------------------------------------------------------------------- figures


def experiment_figure(
    path: Path, exp: Experiment, artifacts: Artifacts, protocol: Protocol, result: dict[str, Any]
) -> None:
    """The four-panel figure of one experiment (see the module notes)."""
    plt = _pyplot()
    ds = artifacts.datasets[exp.key]
    ours = artifacts.estimators[(exp.key, 3)]
    paper = artifacts.estimators[(exp.key, 0)]
    d = ds.points.shape[1]
    fig = plt.figure(figsize=(12, 9.5))
    proj = "3d" if d == 3 else None
    ax_a = fig.add_subplot(2, 2, 1, projection=proj)
    ax_b = fig.add_subplot(2, 2, 2, projection=proj)
    ax_c = fig.add_subplot(2, 2, 3)
    ax_d = fig.add_subplot(2, 2, 4)
    sel = _thin(len(ds.points), protocol.figure_points)
    size = 2.0 if d == 3 else 3.0
    _scatter_sides(ax_a, ds.points[sel], ds.side[sel], size)
    ref = ds.references
    ax_a.scatter(*[ref[:, i] for i in range(d)], s=6, c="k", marker="o",
                 label=f"{len(ref)} reference points")
    ax_a.set_title(f"(a) {len(ds.points)} points (colour: true side), noise std "
                   f"{ds.noise:.3g} = {ds.noise / ds.offset:.3g} d", fontsize=9)
    ax_a.legend(fontsize=7, loc="upper left", markerscale=2.5)
    order = _true_index(ds, ours.targets_)
    _targets(ax_b, ours.targets_, order)
    _sheet_curves(ax_b, single_patches(ours.sheets_), ds, order)
    if ds.name in ("cylinder-scan", "double-helix"):
        # Closed-ish shapes: equal scales show the bend; graphs keep matplotlib's stretch of z,
        # without which a wall 0.02 thick over a unit square is one flat sheet.
        for a in (ax_a, ax_b):
            a.set_box_aspect(np.ptp(ds.points, axis=0))
            if ds.name == "cylinder-scan":
                a.view_init(elev=50, azim=-120)  # from above the axis: the sector's bend shows
                a.locator_params(nbins=4)
    n_ok = int(np.count_nonzero(ours.success_))
    ax_b.set_title(f"(b) targets of {n_ok}/{len(ours.success_)} local models (ours) and "
                   "B-spline sheets", fontsize=9)
    if d == 2:
        for a in (ax_a, ax_b):
            a.set_aspect("equal", adjustable="datalim")
        ax_b.legend(fontsize=7, loc="best")
    _section(ax_c, ds, labels=ours.labels_,
             methods=[("ours", ours.targets_, single_patches(ours.sheets_), "x"),
                      ("paper objective", paper.targets_, [], "+")],
             most=protocol.figure_points // 4)
    ax_c.legend(fontsize=6, loc="upper right", ncol=2)
    _histogram(ax_d, ds, {
        "paper objective (refine=0)": (paper.targets_, result["paper"]["err"]["values"][0]),
        "ours (refine=3)": (ours.targets_, result["ours"]["err"]["values"][0]),
    })
    fig.suptitle(f"{exp.figure}: {exp.title} (seed {protocol.seeds[0]}, model {exp.model})")
    # A fixed layout: tight_layout would draw the 3-D axes once more.
    fig.subplots_adjust(left=0.06, right=0.98, bottom=0.06, top=0.93, wspace=0.18, hspace=0.2)
    fig.savefig(path, dpi=protocol.dpi)
    plt.close(fig)


def comparison_figure(
    path: Path, artifacts: Artifacts, protocol: Protocol, results: dict[str, Any]
) -> None:
    """Fig. 19: sections of every method's fitted sheets, on the scan and the noisy sphere."""
    plt = _pyplot()
    keys = list(artifacts.comparison)
    labels = [m for m in COMPARISON_METHODS if "paper objective" not in m]
    fig, axs = plt.subplots(len(keys), len(labels), figsize=(4.2 * len(labels), 3.8 * len(keys)),
                            squeeze=False, sharey="row")
    for r, key in enumerate(keys):
        ds = artifacts.datasets[key]
        exp = next(e for e in EXPERIMENTS if e.key == key)
        for c, label in enumerate(labels):
            ax = axs[r, c]
            kept = artifacts.comparison[key][label]
            _section(ax, ds, labels=None, methods=[("", kept["targets"], kept["sheets"], "x")],
                     most=protocol.figure_points // 6)
            res = results[key]["methods"][label]
            se = res.get("sheet_err", {}).get("mean")
            te = res.get("err", {}).get("mean")
            ax.set_title(f"{label}\n{exp.figure} data: sheet err {_g(se)}, target err {_g(te)}",
                         fontsize=8)
            if c:
                ax.set_ylabel("")
    fig.suptitle("Fig. 19: the fitted sheets of each method across the wall (dashed: truth); "
                 f"seed {protocol.seeds[0]}, means over {len(protocol.seeds)} seeds in titles",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=protocol.dpi)
    plt.close(fig)


def sweep_figure(path: Path, sweeps: dict[str, dict[str, Any]], protocol: Protocol) -> None:
    """err (14) against noise level and against points per sheet, one line per method."""
    plt = _pyplot()
    fig, axs = plt.subplots(1, len(sweeps), figsize=(6.5 * len(sweeps), 4.8), squeeze=False)
    styles = dict(zip(SWEEP_METHODS, ("-o", "--o", "-s", "-^", "-v", "-d"), strict=True))
    for ax, (axis, sw) in zip(axs[0], sweeps.items(), strict=True):
        x = np.array(sw["values"], dtype=float)
        xs = 100 * x if axis == "noise" else x
        for label, rows in sw["methods"].items():
            mean = np.array([_nan(r.get("err", {}).get("mean")) for r in rows])
            std = np.array([_nan(r.get("err", {}).get("std")) for r in rows])
            y = np.maximum(mean, 1e-18)
            ax.errorbar(xs, y, yerr=np.where(np.isfinite(std), std, 0), fmt=styles[label],
                        ms=4, capsize=2, lw=1.2, label=label)
        ax.set_yscale("log")
        if axis == "noise":
            ax.set_xlabel(f"noise std, % of the offset d (n = {sw['fixed']['n_per_sheet']} "
                          "per sheet)")
        else:
            ax.set_xscale("log")
            ax.set_xlabel(f"points per sheet (noise {100 * sw['fixed']['noise_fraction']:g} % "
                          "of d)")
        ax.set_ylabel("err (14)")
        ax.grid(True, which="both", alpha=0.3)
        ax.set_title(f"sphere pair, {protocol.grid ** 2} grid references, seeds "
                     f"{sw['seeds']}", fontsize=9)
    axs[0, 0].legend(fontsize=7)
    fig.suptitle("Beyond the paper: err (14) on the sphere pair (mean ± std over seeds)")
    fig.tight_layout()
    fig.savefig(path, dpi=protocol.dpi)
    plt.close(fig)


def _nan(v: float | None) -> float:
    return np.nan if v is None else float(v)


def _g(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.3g}"
