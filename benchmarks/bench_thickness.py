"""Thickness map against M3C2 (py4dgeo) on the same two sides at the same points.

A bowl whose wall folds over and thickens from d at the bottom to about 1.7 d at the rim, with
3x as many points on the inner side as on the outer (60,000 points, noise 0.15 d), is fitted
with the two-paraboloids model. At the reference points below the rim (one neighbourhood radius
away from it) the fit's thickness |T1 - T0| is compared with the true thickness, and so is
M3C2 run between the points the fit labelled 0 and 1, at the same reference points:

- "M3C2, our normals": the fit's oriented normals, projection cylinder of radius r/2 (r the
  neighbourhood radius), so only the distance estimator differs;
- "M3C2, own normals": M3C2's multi-scale normals from side 0 at (0.5, 1, 2) r.

Run:  python benchmarks/bench_thickness.py [--seeds 3] [--out benchmarks/results/thickness.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from mmcsa_sym import MMCSA
from mmcsa_sym.bench import walls
from mmcsa_sym.bench.m3c2 import m3c2_thickness


def _scores(t: np.ndarray, true: np.ndarray, std: np.ndarray | None = None) -> dict:
    rel = (t - true) / true
    out = {
        "rms_rel": float(np.sqrt(np.nanmean(rel**2))),
        "median_bias_rel": float(np.nanmedian(rel)),
        "valid": int(np.count_nonzero(np.isfinite(rel))),
    }
    if std is not None:
        out["rms_z"] = float(np.sqrt(np.nanmean(((t - true) / std) ** 2)))
    return out


def run(seed: int, n: int = 60000) -> dict:
    wall = walls.bowl(n=n, seed=seed)
    t0 = time.perf_counter()
    est = MMCSA("two-paraboloids").fit(wall.points)
    fit_s = time.perf_counter() - t0
    refs = est.references_
    r = float(np.median(est.radius_))
    below = wall.below_rim(refs, r)
    true = wall.true_thickness(refs[below])
    ours = _scores(est.thickness_[below, 0], true, est.thickness_std_[below, 0])
    s0, s1 = wall.points[est.labels_ == 0], wall.points[est.labels_ == 1]
    common = {"cyl_radius": 0.5 * r, "max_distance": 5 * wall.thickness}
    t0 = time.perf_counter()
    a = m3c2_thickness(s0, s1, refs[below], normals=est.normals_[below], **common)
    m3c2_s = time.perf_counter() - t0
    b = m3c2_thickness(s0, s1, refs[below], normal_radii=(0.5 * r, r, 2 * r), **common)
    return {
        "seed": seed,
        "references_below_rim": int(below.sum()),
        "ours": ours,
        "m3c2_our_normals": _scores(np.abs(a["distance"]), true),
        "m3c2_own_normals": _scores(np.abs(b["distance"]), true),
        "m3c2_lod_median": float(np.nanmedian(a["lodetection"])),
        "ours_1.96_std_median": float(1.96 * np.nanmedian(est.thickness_std_[below, 0])),
        "seconds": {"fit": fit_s, "m3c2": m3c2_s},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--out", default="benchmarks/results/thickness.json")
    args = ap.parse_args()
    rows = [run(seed) for seed in range(args.seeds)]
    keys = ["ours", "m3c2_our_normals", "m3c2_own_normals"]
    print(f"{'method':20s} {'RMS rel. error':>22s} {'median bias':>22s}")
    for k in keys:
        rms = np.array([r[k]["rms_rel"] for r in rows])
        bias = np.array([r[k]["median_bias_rel"] for r in rows])
        print(f"{k:20s} {np.median(rms):9.2%} [{rms.min():.2%}, {rms.max():.2%}] "
              f"{np.median(bias):+9.2%} [{bias.min():+.2%}, {bias.max():+.2%}]")
    z = [r["ours"]["rms_z"] for r in rows]
    print(f"ours: RMS of error/std {np.median(z):.2f} [{min(z):.2f}, {max(z):.2f}]; "
          f"median 1.96 std {np.median([r['ours_1.96_std_median'] for r in rows]):.4g}, "
          f"M3C2 LoD {np.median([r['m3c2_lod_median'] for r in rows]):.4g}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
