"""Sparse and thin walls (issue 14): Tables 1-2 against point density, and strongly curved walls.

Three variants of the local stage on the paper's protocol (``reports/paper``: d = 0.02, noise
std 0.225 d, the 64 grid references on the true middle surface) at 1,000 to 20,000 points per
sheet:

* ``paper objective``: the product objective (3) alone (``refine=0``), fixed radius;
* ``fixed radius``: the default (``refine=3``), radius 2.5 × the slab width;
* ``adaptive radius``: ``radius="adaptive"`` (the least estimated MSE over 0.25-4 × the fixed
  radius, :mod:`mmcsa_sym.radius`).

The same tables at 20,000 points per sheet; what bounds the clean sphere row at 5,000 (the best
candidate ball per reference point, chosen knowing the truth, and the two-paraboloids model on
the same cloud); then sparse walls bent by 90° at a radius of 3 d and 5 d, 1.2 point spacings
thick, noise 0.2 d, and tubes of radius 3 d, 4 d and 5 d: the share of points on the right side
with the default model and with the adaptive radius (see the README this writes).

Run:  python benchmarks/thin_walls_report.py [--out reports/thin-walls] [--seeds 5]
Writes results.json, README.md and density.png into --out.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from mmcsa_sym import MMCSA
from mmcsa_sym.bench import walls
from mmcsa_sym.bench.datasets import DATASETS
from mmcsa_sym.bench.reproduce.experiments import FULL, TABLE_EXPERIMENTS, score

VARIANTS = {
    "paper objective": {"refine": 0},
    "fixed radius": {},
    "adaptive radius": {"radius": "adaptive"},
}
CURVED_VARIANTS = ("fixed radius", "adaptive radius")
DENSITIES = (1000, 2000, 5000, 10000, 20000)
D = 0.02


def _table_fit(exp, n: int, seed: int, opts: dict, model: str | None = None):
    prot = dataclasses.replace(FULL, n_per_sheet=n)
    ds = DATASETS[exp.dataset](**exp.dataset_kwargs(prot, seed))
    t0 = time.perf_counter()
    est = MMCSA(model or exp.model, mesh=False, fit_sheets=False, **opts).fit(ds.points,
                                                                            ds.references)
    return ds, est, time.perf_counter() - t0


_FITS: dict = {}


def table_err(exp, n: int, seed: int, variant: str) -> tuple[float, float]:
    """err (14) of one fit and its seconds; the density sweep's fits at 5,000 and 20,000
    points per sheet are the tables' (the fits are deterministic), so each runs once."""
    key = (exp.key, n, seed, variant)
    if key not in _FITS:
        ds, est, seconds = _table_fit(exp, n, seed, VARIANTS[variant])
        _FITS[key] = (score(est.targets_, est.success_, [], ds)["err"], seconds)
    return _FITS[key]


def oracle_err(exp, n: int, seed: int) -> float:
    """err (14) of the best trusted candidate ball at every reference point, chosen knowing the
    true sheets: no rule that picks among the adaptive radius's candidates can do better."""
    ds, est, _ = _table_fit(exp, n, seed, VARIANTS["adaptive radius"])
    c = est.radius_choice_
    scale = est.radius_[0] / c.radius[0]  # the choice is in the fit's normalised units
    best = np.full(len(c.choice), np.inf)
    for k in range(c.heights.shape[1]):
        h = c.heights[:, k] * scale
        ok = np.isfinite(h).all(axis=1)
        t = est.references_[ok, None, :] + h[ok, :, None] * est.normals_[ok, None, :]
        d2 = np.array([[ds.distance(t[:, j], i) ** 2 for i in range(2)] for j in range(2)])
        best[ok] = np.minimum(best[ok], np.minimum(d2[0, 0] + d2[1, 1], d2[0, 1] + d2[1, 0]))
    return float(np.sqrt(np.mean(best[np.isfinite(best)])))


def curved(kind: str, bend: float, seed: int, opts: dict) -> dict:
    h = D / 1.2
    if kind == "bent sheet":
        rb = bend * D
        n = int(2 * (2 * 0.15 + np.pi / 2 * rb) * 0.3 / h**2)
        w = walls.bent_sheet(n=n, bend_radius=rb, flange=0.15, width=0.3, d=D, noise=0.2,
                             density=1.0, seed=seed)
    else:
        n = int(2 * 2 * np.pi * bend * D * 0.6 / h**2)
        w = walls.tube(n=n, radius=bend * D, length=0.6, d=D, noise=0.2, density=1.0, seed=seed)
    est = MMCSA("two-paraboloids", mesh=False, fit_sheets=False, **opts).fit(w.points)
    lab = est.labels_
    right = max(np.mean(lab == w.side), np.mean(lab == 1 - w.side))
    return {"points": len(w.points), "right": float(right), "undecided": float(np.mean(lab < 0)),
            "solved": float(est.success_.mean())}


def _stats(values: list[float]) -> dict:
    return {"mean": float(np.mean(values)), "std": float(np.std(values))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="reports/thin-walls")
    ap.add_argument("--seeds", type=int, default=5, help="seeds of the 5,000-point tables")
    ap.add_argument("--sweep-seeds", type=int, default=2)
    ap.add_argument("--from-json", action="store_true",
                    help="only redraw the figure and README from --out/results.json")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.from_json:
        res = json.loads((out / "results.json").read_text())
        figure(res, out / "density.png")
        write_readme(res, out / "README.md")
        return
    t0 = time.perf_counter()
    res: dict = {"tables_5000": {}, "tables_20000": {}, "seconds_5000": {}, "density": {},
                 "curved": {}, "sphere_bound": {}, "seeds": args.seeds,
                 "sweep_seeds": args.sweep_seeds}
    seeds = range(args.seeds)
    times: dict = {name: [] for name in VARIANTS}
    for exp in TABLE_EXPERIMENTS:
        for n, table in ((5000, "tables_5000"), (20000, "tables_20000")):
            row = {"paper": exp.paper, "table": exp.table, "row": exp.row}
            for name in VARIANTS:
                if n == 20000 and name == "paper objective":
                    continue
                runs = [table_err(exp, n, s, name) for s in seeds]
                row[name] = _stats([e for e, _ in runs])
                if n == 5000:
                    times[name] += [t for _, t in runs]
            res[table][exp.key] = row
            print(f"[{time.perf_counter() - t0:6.0f} s] {n} {exp.key}", flush=True)
        sweep = {}
        for name in VARIANTS:
            sweep[name] = [float(np.mean([table_err(exp, n, s, name)[0]
                                          for s in range(args.sweep_seeds)]))
                           for n in DENSITIES]
        res["density"][exp.key] = {"paper": exp.paper, **sweep}
        print(f"[{time.perf_counter() - t0:6.0f} s] sweep {exp.key}", flush=True)
    res["seconds_5000"] = {name: float(np.mean(v)) for name, v in times.items()}
    sphere = next(e for e in TABLE_EXPERIMENTS if e.key == "fig11-sphere-clean")
    bound = {"paper": sphere.paper, "oracle": _stats([oracle_err(sphere, 5000, s) for s in seeds])}
    for name in ("fixed radius", "adaptive radius"):
        errs = []
        for s in seeds:
            ds, est, _ = _table_fit(sphere, 5000, s, VARIANTS[name], model="two-paraboloids")
            errs.append(score(est.targets_, est.success_, [], ds)["err"])
        bound[f"two-paraboloids, {name}"] = _stats(errs)
    res["sphere_bound"] = bound
    for kind, bends in (("bent sheet", (3, 5)), ("tube", (3, 4, 5))):
        for bend in bends:
            res["curved"][f"{kind}, R = {bend} d"] = {
                name: [curved(kind, bend, s, VARIANTS[name]) for s in range(3)]
                for name in CURVED_VARIANTS}
    res["seconds"] = time.perf_counter() - t0
    res["command"] = (f"python benchmarks/thin_walls_report.py --out {args.out} --seeds "
                      f"{args.seeds} --sweep-seeds {args.sweep_seeds}")
    (out / "results.json").write_text(json.dumps(res, indent=1, sort_keys=True) + "\n")
    figure(res, out / "density.png")
    write_readme(res, out / "README.md")
    print(f"done in {res['seconds']:.0f} s")


def _committed_20000() -> dict:
    """err (14) of ``ours`` in the committed paper reproduction, by experiment."""
    path = Path(__file__).resolve().parent.parent / "reports" / "paper" / "results.json"
    if not path.exists():
        return {}
    exps = json.loads(path.read_text())["experiments"]
    return {k: v["ours"]["err"]["mean"] for k, v in exps.items() if "ours" in v}


def _e(v: float) -> str:
    return f"{v:.3g}"


def write_readme(res: dict, path: Path) -> None:
    lines = [
        "# Sparse and thin walls",
        "",
        "Generated by `" + res["command"] + f"` in {res['seconds'] / 60:.0f} min (one core).",
        "The protocol is the paper reproduction's ([../paper](../paper/README.md)): d = 0.02, "
        "noise std 0.225 d on the noisy rows, the 64 grid references on the true middle surface, "
        "Gauss weights; only the number of points per sheet changes. err (14) is the RMS "
        "distance of the target points to the true sheets.",
        "",
        "Variants: **paper objective** = the product objective (3) alone, `refine=0`; **fixed "
        "radius** = the default (`refine=3`, radius 2.5 × the slab width); **adaptive radius** = "
        "`radius=\"adaptive\"`: at each reference point the ball of least estimated mean "
        "squared error among 0.25–4 × that radius, its bias read off the drift of the nested "
        "balls' heights and its noise from the residuals of a jet one degree higher "
        "(`mmcsa_sym/radius.py`).",
        "",
        "## Tables 1–2 at 5,000 points per sheet",
        "",
        f"Mean ± std over {res['seeds']} seeds (0 to {res['seeds'] - 1}), "
        "(ratio to the paper in brackets).",
        "",
        "| row | paper | " + " | ".join(VARIANTS) + " |",
        "|---|---|" + "---|" * len(VARIANTS),
    ]
    for key, row in res["tables_5000"].items():
        cells = [f"{_e(row[v]['mean'])} ± {row[v]['std']:.1g} ({row[v]['mean'] / row['paper']:.2f})"
                 for v in VARIANTS]
        lines.append(f"| {key} | {_e(row['paper'])} | " + " | ".join(cells) + " |")
    sec = res["seconds_5000"]
    lines += [
        "",
        "Seconds per fit, mean over these rows and seeds (one core): "
        + ", ".join(f"{v} {sec[v]:.2f} s" for v in VARIANTS) + ".",
        "",
        "## Tables 1–2 at 20,000 points per sheet",
        "",
        f"Mean ± std over {res['seeds']} seeds; the committed paper reproduction "
        "([../paper](../paper/README.md), `ours`) beside them.",
        "",
        "| row | paper | paper reproduction | fixed radius | adaptive radius |",
        "|---|---|---|---|---|",
    ]
    committed = _committed_20000()
    for key, row in res["tables_20000"].items():
        cells = [f"{_e(row[v]['mean'])} ± {row[v]['std']:.1g} ({row[v]['mean'] / row['paper']:.2f})"
                 for v in ("fixed radius", "adaptive radius")]
        ref = committed.get(key)
        lines.append(f"| {key} | {_e(row['paper'])} | {_e(ref) if ref else '–'} | "
                     + " | ".join(cells) + " |")
    b = res["sphere_bound"]
    lines += [
        "",
        "## What bounds the clean sphere at 5,000 points per sheet",
        "",
        f"err (14) of fig11-sphere-clean, mean ± std over {res['seeds']} seeds (ratio to the "
        "paper's value):",
        "",
        "| | err (14) |",
        "|---|---|",
    ]
    names = {"oracle": "two planes, the best trusted candidate ball at each reference point, "
             "chosen knowing the true sheets"}
    for key in ("oracle", *(f"two-paraboloids, {v}" for v in CURVED_VARIANTS)):
        v = b[key]
        lines.append(f"| {names.get(key, key)} | {_e(v['mean'])} ± {v['std']:.1g} "
                     f"({v['mean'] / b['paper']:.2f}) |")
    lines += [
        "",
        "## err (14) against density",
        "",
        "![err against density](density.png)",
        "",
        f"Points per sheet; mean over {res['sweep_seeds']} seeds.",
        "",
        "| row | variant | " + " | ".join(f"{n:,}" for n in DENSITIES) + " |",
        "|---|---|" + "---|" * len(DENSITIES),
    ]
    for key, row in res["density"].items():
        for v in VARIANTS:
            lines.append(f"| {key} | {v} | " + " | ".join(_e(x) for x in row[v]) + " |")
    lines += [
        "",
        "## Strongly curved walls, 1.2 point spacings thick",
        "",
        "Noise 0.2 d, both sides sampled alike, the `two-paraboloids` model with the default "
        "options (fixed radius) and with `radius=\"adaptive\"`; share of the points on the "
        "right side (−1 counts as wrong), per seed 0, 1, 2.",
        "",
        "| wall | points | variant | right side | undecided | local models solved |",
        "|---|---|---|---|---|---|",
    ]
    for key, by in res["curved"].items():
        for name in CURVED_VARIANTS:  # results.json sorts its keys
            runs = by[name]
            lines.append(
                f"| {key} | {runs[0]['points']} | {name} | "
                + ", ".join(f"{r['right']:.2%}" for r in runs) + " | "
                + ", ".join(f"{r['undecided']:.2%}" for r in runs) + " | "
                + ", ".join(f"{r['solved']:.0%}" for r in runs) + " |"
            )
    path.write_text("\n".join(lines) + "\n" + NOTES)


NOTES = """
## Reading these numbers

- **What the adaptive radius does.** Each reference point keeps, among balls of 0.25–4 × the
  fixed radius, the one of least estimated mean squared error of its target heights: the
  bias is read off how the heights drift from one ball to the next larger one, and the
  noise from the residuals of a jet one degree above the model's. On flat noisy walls the
  balls grow until thinning to `max_neighbours` stops their variance falling (the noisy
  plane pair at 5,000 points per sheet: 0.62 × the paper's value, where the fixed radius is
  1.16 ×); on clean curved walls they shrink to the smallest that determines the model (the
  clean sphere: 2.2 × below the fixed radius at 5,000 points per sheet, 6.6 × at 20,000).
- **Against the fixed radius.** At 5,000 points per sheet it is lower on seven rows (the noisy
  sphere by 0.6 %, within the seeds' spread) and equal on the clean plane pair; at 20,000 points
  per sheet it is lower on every row but the clean plane pair (equal, at rounding level), so no
  row gets worse than the committed paper reproduction. In the density sweep it loses on the
  clean paraboloid pairs at 1,000 and 2,000 points per sheet (2.7e-5 against 2.2e-5, elliptic,
  1,000). Why was not investigated; there the first pass's ball holds little more than the
  points a paraboloid needs, so the drift and the noise are both measured on few points. Its
  cost is one local stage and one jet fit per candidate ball: about 2.5 × the fixed radius's
  time per fit here.
- **Why it is not the default.** The issue that asked for it set the bar: the default changes
  if the adaptive radius wins on every case here. On the strongly curved walls it does not:
  their labels come from the first pass's balls either way, but the targets that start the
  relabelling move, and the tube of 3 d at seed 2 falls from 97.05 % to 96.44 % of the points
  on the right side (the other 14 runs move by −0.6 to +0.3 %).
- **The previous rule.** Lepski's ICI (`adaptive_radius(rule="ici")`), this report's adaptive
  radius until now, judges a ball by its intervals alone and tolerates a bias of about Γ
  standard errors: at 5,000 points per sheet it left the noisy sphere at 3.3e-3 (the fixed
  radius 1.6e-3) and the clean rows above the fixed radius (sphere 5.0e-4, paraboloids
  6.0e-6 and 6.6e-6), and at 20,000 it lost on the noisy plane pair (6.3e-4 against 4.9e-4).
- **The clean sphere row cannot be 10× below the paper at 5,000 points per sheet with two
  planes.** Its error is the planes' sagitta, ∝ r², and the smallest balls have 3 points per
  unknown of the model (16 points): the best candidate ball at each reference point, chosen
  knowing the true sheets, leaves 2.23e-4, 0.23 × the paper's 9.69e-4, which is what the
  adaptive radius reaches. A family that follows the curvature does: two paraboloids on the
  same clouds give 1.3e-7 (fixed radius) and 1.0e-7 (adaptive), 10⁻⁴ × the paper.
- **Tubes.** Four things failed on a tube a few wall thicknesses wide, each fixed where it
  failed:
  - *The reference points' pull* fitted a quadratic on a ball of up to 4 neighbourhood radii,
    which held the whole cross-section and pulled them towards the axis (R = 5 d: 51 % right,
    references 3.6 d from the axis instead of 5.5 d). The pull ball is now no larger than the
    wall's radius of curvature; and a reference point pulled further than the slab's width
    to a place further than half a slab from every data point (its frame ball, twice the pull
    ball, held a whole cross-section) stays where it was.
  - *The global thickness* saw the diameter at R = 3 d and 4 d (7.8 d and 9.8 d): every ball
    up to the diameter is consistent, since the width grows with the ball. The scan now stops
    where, after the wall was found, the width grows faster than the ball while the wall
    turns by more than a radian across the frame ball; it reads 1.9-2.0 d there.
  - *The orientation of the normals* compared neighbours by n_i·n_j, which reads the far side
    of a narrow tube (antiparallel normal) as flipped: both sides ended up pointing the same
    way, and the sheet numbering swapped between halves of the tube (R = 3 d with the right
    thickness: 51-58 % right). Across the wall (the chord longer than the slab along both
    normals) the agreement is now n_j with n_i reflected across the bisecting plane of their
    chord, exact on any circle or sphere.
  - *The balls* of 2.5 thicknesses (4.8 d) spanned 1.4 radians of the tube of 3 d, which a
    paraboloid follows poorly (92-99 % right with the fixes above). Where most of a wall folds
    within the thickness scan's balls, no neighbourhood is now wider than the scale before
    the fold (3.5-3.8 d on that tube); on every other wall here the cap is inf.
- **The tube of radius 3 d is at the edge.** Over seeds 3-6 it gives 96.4, 98.3, 98.3 and
  94.1 %. Two other fixes were tried and not kept: taking the frames of the initial normals
  from the ball itself where the ball twice as wide is the less planar (solved every local
  model but moved the labels both ways: 3 d 92-96 %, 4 d seed 2 98.6 -> 93.4 %), and a radius
  bounded by 1/κ of a quadratic fitted in the ball (the quadratic overstates κ where the ball
  spans more than a radian: balls of 2.4 d, 85-92 % right).
"""


def figure(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(res["density"])
    fig, axes = plt.subplots(2, 4, figsize=(15, 7), sharex=True)
    for ax, key in zip(axes.ravel(), keys, strict=True):
        row = res["density"][key]
        for name, style in zip(VARIANTS, ("s:", "o--", "^-"), strict=True):
            ax.loglog(DENSITIES, np.maximum(row[name], 1e-18), style, label=name)
        ax.axhline(row["paper"], color="k", lw=0.8, label="paper")
        ax.set_title(key, fontsize=9)
        ax.set_xlabel("points per sheet")
    axes[0, 0].set_ylabel("err (14)")
    axes[1, 0].set_ylabel("err (14)")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    main()
