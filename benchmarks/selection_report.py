"""Accuracy of automatic model selection (``MMCSA("auto")``, issue 7): README table and figure.

Run:  python benchmarks/selection_report.py [--out reports/selection] [--seeds 3] [--quick]

Every case is a seeded synthetic cloud with explicit reference points; the share of reference
points where the choice is right is measured for several seeds at two sizes: "test" (the clouds
of ``tests/test_selection.py``) and "large" (four times the points, more references). Also run:
the paper's own sphere pair (radius 0.9, where the curvature is below what a neighbourhood can
resolve) and every case at test size scored with the solver's weights (``score_weights="fit"``)
instead of the default ball weights. ``--quick``: test size, one seed, no extras.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import brentq

from mmcsa_sym import MMCSA
from mmcsa_sym.bench import datasets

SEED = 20140719  # as in tests/conftest.py; the test of each case uses SEED + its index


@dataclass(frozen=True)
class Case:
    name: str
    title: str
    truth: str
    build: Callable[[str, int], tuple[datasets.Dataset, np.ndarray]]
    correct: Callable[[MMCSA, datasets.Dataset], np.ndarray]  # (m,) bool, NaN-free


def _grid(size: str, test: int, large: int) -> int:
    return test if size == "test" else large


def _n(size: str, test: int) -> int:
    return test if size == "test" else 4 * test


def _single(size, seed):
    ds = datasets.single_sheet(n=_n(size, 2000), grid=_grid(size, 5, 8), seed=seed)
    return ds, ds.references


def _plane(size, seed):
    ds = datasets.plane_pair(
        n=_n(size, 2000), noise_fraction=0.225, grid=_grid(size, 5, 8), seed=seed
    )
    return ds, ds.references


def _sphere(size, seed):
    ds = datasets.sphere_shell(
        n=_n(size, 4000), radius=0.3, noise_fraction=0.225,
        n_references=_grid(size, 25, 64), seed=seed,
    )
    return ds, ds.references


def _paper_sphere(size, seed):
    ds = datasets.sphere_pair(
        n=_n(size, 2000), noise_fraction=0.225, grid=_grid(size, 5, 8), seed=seed
    )
    return ds, ds.references


def _three(size, seed):
    ds = datasets.three_layers(n=_n(size, 2000), grid=_grid(size, 5, 8), seed=seed)
    return ds, ds.references


def _four(size, seed):
    # Large: twice the points per curve (the curves are 1-D), twice the references.
    ds = datasets.four_curves(
        n=_grid(size, 400, 800), n_references=_grid(size, 24, 48), seed=seed
    )
    return ds, ds.references


MERGE_XS = {"test": np.linspace(-0.45, 0.45, 19), "large": np.linspace(-0.45, 0.45, 37)}
MERGE_ROWS = {"test": (-0.2, 0.2), "large": (-0.3, 0.0, 0.3)}


def _merge(size, seed):
    ds = datasets.merging_wall(n=_n(size, 2000), noise_fraction=0.1, seed=seed)
    xy = np.array([(x, y) for y in MERGE_ROWS[size] for x in MERGE_XS[size]])
    refs = np.column_stack([xy, ds.geometry.middle.f(xy[:, 0], xy[:, 1])])
    return ds, refs


def _gap(ds, x):
    return 2.0 * np.asarray(ds.geometry.middle.f(np.atleast_1d(x), np.zeros(np.size(x))))


def merge_limits(ds) -> tuple[float, float]:
    """x where the merging wall's gap is 3 sigma and 2 sigma."""
    f = lambda x, k: float(_gap(ds, x)[0]) - k * ds.noise  # noqa: E731
    return brentq(f, -0.5, ds.params["x_merge"], args=(3,)), brentq(
        f, -0.5, ds.params["x_merge"], args=(2,)
    )


def _merge_correct(est, ds):
    gaps = _gap(ds, est.references_[:, 0])
    decided = (gaps > 3 * ds.noise) | (gaps < 2 * ds.noise)
    expected = np.where(gaps > 3 * ds.noise, 2, 1)
    return (est.n_sheets_ == expected)[decided]


def _names(est):
    return np.array(est.models_)


CASES = [
    Case("single", "single noisy sheet", "s = 1", _single, lambda e, d: e.n_sheets_ == 1),
    Case("plane", "noisy plane pair", "2-planes", _plane, lambda e, d: _names(e) == "2-planes"),
    Case("sphere", "sphere pair (shell, R = 0.3)", "2-paraboloids", _sphere,
         lambda e, d: _names(e) == "2-paraboloids"),
    Case("three", "three stacked curved layers", "s = 3", _three, lambda e, d: e.n_sheets_ == 3),
    Case("four", "four parabolas", "s = 4", _four, lambda e, d: e.n_sheets_ == 4),
    Case("merge", "merging wall", "s = 2 where gap > 3 sigma, s = 1 where gap < 2 sigma",
         _merge, _merge_correct),
]
PAPER_SPHERE = Case("paper-sphere", "paper's sphere pair (R = 0.9)", "s = 2", _paper_sphere,
                    lambda e, d: e.n_sheets_ == 2)


def run(case: Case, size: str, seed: int, **kwargs) -> dict:
    ds, refs = case.build(size, seed)
    t0, c0 = time.perf_counter(), time.process_time()
    est = MMCSA("auto", **kwargs).fit(ds.points, refs)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    ok = case.correct(est, ds)
    names, counts = np.unique(est.models_, return_counts=True)
    out = {
        "case": case.name,
        "size": size,
        "seed": seed,
        "points": len(ds.points),
        "references": len(refs),
        "k_median": float(np.median(est.n_neighbours_)),
        "accuracy": float(np.mean(ok)),
        "scored": len(ok),
        "counts": dict(zip(names.tolist(), counts.tolist(), strict=True)),
        "failed": int(np.count_nonzero(~est.success_)),
        "wall_s": wall,
        "cpu_s": cpu,
        "options": kwargs,
    }
    if case.name == "merge":
        x3, x2 = merge_limits(ds)
        xs = MERGE_XS[size]
        switches = []
        for r in range(len(MERGE_ROWS[size])):
            s = est.n_sheets_[r * len(xs):(r + 1) * len(xs)]
            two = np.flatnonzero(s == 2)
            last = int(two.max()) if len(two) else -1
            switches.append(
                {
                    "y": MERGE_ROWS[size][r],
                    "switch_x": float(0.5 * (xs[last] + xs[min(last + 1, len(xs) - 1)])),
                    "monotone": bool(np.all(np.diff(s) <= 0)),
                }
            )
        tol = float(np.median(est.radius_))
        for row in switches:
            row["within"] = bool(x3 - tol <= row["switch_x"] <= x2 + tol)
        out["merge"] = {
            "x_gap_3sigma": x3, "x_gap_2sigma": x2, "x_merge": ds.params["x_merge"],
            "spacing": float(xs[1] - xs[0]), "radius": tol, "rows": switches,
        }
    return out, (ds, refs, est)


# ----------------------------------------------------------------------------- figure
S_COLOURS = {1: "#1f77b4", 2: "#d62728", 3: "#2ca02c", 4: "#9467bd"}


def _family_marker(name: str) -> str:
    if "+" in name:
        return "s"
    return "^" if ("parabol" in name) else "o"


def _panel(ax, case: Case, ds, refs, est) -> None:
    names = est.models_
    pts = ds.points[:: max(1, len(ds.points) // 6000)]
    if case.name == "sphere":
        def proj(p):
            r = np.linalg.norm(p, axis=1)
            return np.column_stack([np.degrees(np.arctan2(p[:, 1], p[:, 0])),
                                    np.degrees(np.arcsin(p[:, 2] / r))])
        xy_pts, xy_ref = proj(pts), proj(est.references_)
        ax.set_xlabel("longitude (deg)")
        ax.set_ylabel("latitude (deg)")
    else:
        xy_pts, xy_ref = pts[:, :2], est.references_[:, :2]
    ax.scatter(xy_pts[:, 0], xy_pts[:, 1], s=0.3, c="0.75", linewidths=0, rasterized=True)
    for i, name in enumerate(names):
        ax.scatter(xy_ref[i, 0], xy_ref[i, 1], s=36, marker=_family_marker(name),
                   c=S_COLOURS.get(int(est.n_sheets_[i]), "k"), edgecolors="k", linewidths=0.4)
    if case.name == "merge":
        x3, x2 = merge_limits(ds)
        for x, style, label in ((x3, ":", "gap 3$\\sigma$"), (x2, "--", "gap 2$\\sigma$"),
                                (ds.params["x_merge"], "-", "x_merge")):
            ax.axvline(x, color="k", ls=style, lw=0.8)
            ax.text(x, 0.52, label, rotation=90, fontsize=7, ha="right", va="top")
    correct = case.correct(est, ds)
    ax.set_title(f"{case.title}\nexpected {case.truth}: {100 * correct.mean():.0f} % right",
                 fontsize=9)
    if case.name != "sphere":
        ax.set_aspect("equal", adjustable="datalim")


def figure(panels, path: Path, size: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    n = len(panels)
    cols = 4
    rows = int(np.ceil((n + 1) / cols))
    fig, axs = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.9 * rows))
    axs = axs.ravel()
    for ax, (case, ds, refs, est) in zip(axs, panels, strict=False):
        _panel(ax, case, ds, refs, est)
    legend_ax = axs[n]
    legend_ax.axis("off")
    handles = [Line2D([], [], ls="", marker="o", color=c, markeredgecolor="k", label=f"s = {s}")
               for s, c in S_COLOURS.items()]
    handles += [
        Line2D([], [], ls="", marker="o", color="w", markeredgecolor="k",
               label="flat (plane/line)"),
        Line2D([], [], ls="", marker="^", color="w", markeredgecolor="k",
               label="curved (paraboloid/parabola)"),
        Line2D([], [], ls="", marker="s", color="w", markeredgecolor="k",
               label="one curved + flat"),
    ]
    legend_ax.legend(handles=handles, loc="center", fontsize=9, title="chosen model")
    for ax in axs[n + 1:]:
        ax.axis("off")
    fig.suptitle(
        f"MMCSA('auto'): model chosen at every reference point ({size} clouds, first seed)"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------- README
def _table(rows: list[dict], cases: list[Case]) -> list[str]:
    lines = [
        "| case | expected | size | points | refs | k (median) | right, per seed | "
        "chosen (all seeds) | s per fit (CPU) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for case in cases:
        for size in ("test", "large"):
            rs = [r for r in rows if r["case"] == case.name and r["size"] == size]
            if not rs:
                continue
            counts: dict[str, int] = {}
            for r in rs:
                for k, v in r["counts"].items():
                    counts[k] = counts.get(k, 0) + v
            chosen = ", ".join(f"{k} {v}" for k, v in sorted(counts.items(), key=lambda t: -t[1]))
            acc = " / ".join(f"{100 * r['accuracy']:.0f} %" for r in rs)
            lines.append(
                f"| {case.title} | {case.truth} | {size} | {rs[0]['points']} | "
                f"{rs[0]['references']} | {rs[0]['k_median']:.0f} | {acc} | {chosen} | "
                f"{np.mean([r['cpu_s'] for r in rs]):.0f} |"
            )
    return lines


def readme(rows: list[dict], extras: list[dict], args, total: float) -> str:
    seeds = sorted({r["seed"] for r in rows})
    lines = [
        "# Automatic model selection (`--model auto`, `MMCSA(\"auto\")`)",
        "",
        "Issue 7, part 1. Every reference point is fitted with every candidate local model and",
        "the candidates are compared by the BIC of a Gaussian mixture along the normal, pooled",
        "over neighbouring reference points; the method is documented in",
        "[`mmcsa_sym/selection.py`](../../mmcsa_sym/selection.py). Default candidates (11):",
        "s = 1..4 planes, s = 1..4 paraboloids, one paraboloid + (s - 1) planes for s = 2..4",
        "(curves: lines, parabolas, one parabola + lines).",
        "",
        "Regenerate (about "
        f"{total / 60:.0f} min on this machine):",
        "",
        "```",
        "python benchmarks/selection_report.py --out reports/selection"
        + (f" --seeds {args.seeds}" if args.seeds != 3 else ""),
        "```",
        "",
        "![choice per reference point](selection.png)",
        "",
        "## Accuracy",
        "",
        f"Share of reference points where the choice is right, per seed: seed {SEED} + case "
        f"index + k for k = 0 .. {max(0, len(seeds) - 6)} (k = 0 is the seed of the test; "
        "*large* runs one seed fewer). *test*: the clouds of "
        "`tests/test_selection.py`; *large*: four times the points and more references "
        "(four parabolas: 800 points per curve, 48 references). Issue 7 asks for >= 95 %.",
        "",
        *_table(rows, CASES),
        "",
        "Cases (all noise Gaussian, `datasets` generators, explicit reference points):",
        "",
        "- single noisy sheet: `single_sheet` z = 0.3 (x^2 + y^2), noise 0.0045 (22.5 % of the "
        "paper's offset 0.02); right = one sheet, plane or paraboloid (the curvature, a bias of "
        "~0.1 noise std over a neighbourhood, is not required to be detected).",
        "- noisy plane pair: `plane_pair`, offset 0.02, noise 22.5 %; right = 2-planes.",
        "- sphere pair: `sphere_shell(radius=0.3)`, spheres of radius 0.3 and 0.32, noise 22.5 %,",
        "  Fibonacci references on the middle sphere. Radius 0.3 is where the curvature is",
        "  detectable: over a neighbourhood of radius ~0.085 a plane leaves a bias of ~0.8",
        "  noise std. A closed shell has no border, where half balls weaken the evidence: "
        "on a cap of radius 0.3 (x, y in [-0.15, 0.15], 500 points per sheet, 5 x 5 grid) "
        "0, 1 and 3 corner references of 25 chose otherwise for three seeds. "
        "Right = 2-paraboloids.",
        "- three stacked curved layers: `three_layers`, z = 0.3 (x^2 + y^2) and offsets 0.02, "
        "0.04, noise 22.5 %; right = three sheets (any family).",
        "- four parabolas: `four_curves` (paper Fig. 7), y = -0.5 x^2 and offsets 0.05, 0.1, "
        "0.15, noise 22.5 %, references on the central offset over the whole curve; right = "
        "four curves (any family).",
        "- merging wall: `merging_wall(noise_fraction=0.1)`, z = 0 and z = 0.02 w(x) (quintic "
        "smoothstep, gap 0 from x = 0.2), references on the middle surface in rows y = "
        f"{MERGE_ROWS['test']} (test) / {MERGE_ROWS['large']} (large), x from -0.45 to 0.45. "
        "Right = s = 2 where the gap exceeds 3 sigma, s = 1 where it is below 2 sigma (an equal "
        "two-Gaussian mixture is unimodal below 2 sigma); reference points in between are "
        "not scored and the switch is checked instead:",
        "",
    ]
    lines += [
        "| size | seed | x (gap 3σ) | x (gap 2σ) | x_merge | radius R | switch x per row "
        "| one switch per row | in [x(3σ) - R, x(2σ) + R] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r["case"] != "merge":
            continue
        mg = r["merge"]
        sw = ", ".join(f"{row['switch_x']:+.3f}" for row in mg["rows"])
        mono = all(row["monotone"] for row in mg["rows"])
        within = all(row["within"] for row in mg["rows"])
        lines.append(
            f"| {r['size']} | {r['seed'] - SEED} | {mg['x_gap_3sigma']:+.3f} | "
            f"{mg['x_gap_2sigma']:+.3f} | {mg['x_merge']:+.3f} | {mg['radius']:.3f} | {sw} | "
            f"{'yes' if mono else 'no'} | {'yes' if within else 'no'} |"
        )
    lines += [
        "",
        "The switch is placed midway between the last s = 2 and the first s = 1 reference point "
        "of a row (reference spacing 0.05 test, 0.025 large). The test asserts it lies within "
        "one neighbourhood radius R of [x(gap 3σ), x(gap 2σ)]: a local model at x sees the "
        "wall over [x - R, x + R]. It cannot be at x_merge itself: the "
        "smoothstep closes the gap tangentially, it is below one noise std from x ≈ 0.03 on, "
        "so no local method can see two sheets there. Where s = 1 the single target is sheet 0 "
        "and sheet 1 is NaN (see the module docstring, 'Sheet indices where s changes').",
        "",
    ]
    if extras:
        lines += [
            "## Extras",
            "",
            "| run | size | seed | right | chosen | s per fit (CPU) |",
            "|---|---|---|---|---|---|",
        ]
        for r in extras:
            chosen = ", ".join(
                f"{k} {v}" for k, v in sorted(r["counts"].items(), key=lambda t: -t[1])
            )
            label = r["label"]
            lines.append(
                f"| {label} | {r['size']} | {r['seed'] - SEED} | {100 * r['accuracy']:.0f} % | "
                f"{chosen} | {r['cpu_s']:.0f} |"
            )
        lines += [
            "",
            "- *paper's sphere pair*: `sphere_pair` (cap of radius 0.9, offset 0.02, noise "
            "22.5 %), scored on the number of sheets only. Over a neighbourhood of radius "
            "~0.09 the sphere departs from a plane by a bias of ~0.2 noise std, which these "
            "point counts barely resolve: the criterion picks 2-planes at most points (all at "
            "test size, 56 of 64 at large size), which is what the data support (a plane "
            "model's bias is below its noise there).",
            "- *score_weights=\"fit\"*: the likelihood weighted with the solver's Gauss "
            "weights (4) and n_eff = (Σw)²/Σw² instead of every point of the ball alike. "
            "Those weights concentrate on the inner half of the ball, where a second sheet "
            "or a curvature is least visible, and n_eff drops to 0.2-0.4 k: it is why the "
            "default scores the whole ball.",
            "",
        ]
    cpu_total = sum(r["cpu_s"] for r in rows + extras)
    lines += [
        "## Runtime",
        "",
        "CPU seconds per fit are in the tables (one process; every candidate solved at the "
        "screened reference points, about 1 in 6 of a surface's and 1 in 3 of a curve's, the "
        "others solving only the candidates plausible at their nearest screened points; "
        "`selection={\"screen\": 0}` solves all 11 everywhere). Total for this report: "
        f"{cpu_total:.0f} s CPU, {total:.0f} s wall, on {platform.machine()} "
        f"({platform.python_version()}).",
        "",
        "Raw numbers: [`results.json`](results.json).",
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="reports/selection")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    sizes = ("test",) if args.quick else ("test", "large")
    n_seeds = 1 if args.quick else args.seeds
    rows, extras, panels = [], [], []
    for index, case in enumerate(CASES):
        for size in sizes:
            for k in range(n_seeds if size == "test" else max(1, n_seeds - 1)):
                seed = SEED + index + k
                row, fitted = run(case, size, seed)
                rows.append(row)
                print(f"{case.name} {size} seed+{seed - SEED}: {100 * row['accuracy']:.0f} % "
                      f"{row['counts']} {row['cpu_s']:.0f} s", flush=True)
                if k == 0 and size == sizes[-1]:
                    panels.append((case, *fitted))
    if not args.quick:
        for size in ("test", "large"):
            row, fitted = run(PAPER_SPHERE, size, SEED + 2)
            row["label"] = "paper's sphere pair (R = 0.9)"
            extras.append(row)
            print(f"paper-sphere {size}: {row['counts']}", flush=True)
            if size == "large":
                panels.append((PAPER_SPHERE, *fitted))
        for index, case in enumerate(CASES):
            row, _ = run(case, "test", SEED + index, selection={"score_weights": "fit"})
            row["label"] = f"{case.title}, score_weights=\"fit\""
            extras.append(row)
            print(f"{case.name} fit-weights: {100 * row['accuracy']:.0f} % {row['counts']}",
                  flush=True)
    figure(panels, out / "selection.png", sizes[-1])
    total = time.perf_counter() - t_start
    (out / "results.json").write_text(json.dumps({"runs": rows, "extras": extras}, indent=1))
    (out / "README.md").write_text(readme(rows, extras, args, total))
    print(f"wrote {out} in {total:.0f} s")


if __name__ == "__main__":
    main()
