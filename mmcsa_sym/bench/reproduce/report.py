"""The Markdown page of the reproduction report (``README.md`` of the output folder)."""

from __future__ import annotations

from typing import Any

import numpy as np

from mmcsa_sym.bench.reproduce.experiments import (
    COMPARISON_METHODS,
    CURVE_EXPERIMENTS,
    EXPERIMENTS,
    OTHER_SURFACE_EXPERIMENTS,
    TABLE_EXPERIMENTS,
)

__all__ = ["render_readme"]


def _e(v: float | None, digits: int = 3) -> str:
    return "n/a" if v is None else f"{v:.{digits}e}"


def _ms(stat: dict[str, Any] | None, digits: int = 3) -> str:
    """'mean ± std' of a summary, or n/a."""
    if not stat or stat.get("mean") is None:
        return "n/a"
    return f"{stat['mean']:.{digits}e} ± {stat['std']:.1e}"


def _pct(stat: dict[str, Any] | None) -> str:
    if not stat or stat.get("mean") is None:
        return "n/a"
    return f"{100 * stat['mean']:.2f} %"


def _solved(res: dict[str, Any]) -> str:
    return f"{sum(res['solved'])}/{sum(res['references'])}"


def _bias(res: dict[str, Any]) -> str:
    b = res.get("bias")
    if not b or b.get("mean") is None:
        return "n/a"
    return f"{b['mean']:+.4f} d"


def _verdict(mean: float | None, paper: float | None) -> str:
    if mean is None or paper is None:
        return "n/a"
    return "at or below" if mean <= paper else "**worse**"


def _table(results: dict[str, Any], table: str) -> list[str]:
    lines = [
        "| Example | paper | paper objective (refine=0) | vs paper | ours (refine=3) | vs paper "
        "| label accuracy (ours) | solved (ours, all seeds) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for exp in TABLE_EXPERIMENTS:
        if exp.table != table:
            continue
        r = results["experiments"][exp.key]
        p, o = r["paper"], r["ours"]
        lines.append(
            f"| {exp.row} | {exp.paper:.4e} | {_ms(p['err'])} | "
            f"{_verdict(p['err']['mean'], exp.paper)} | {_ms(o['err'])} | "
            f"{_verdict(o['err']['mean'], exp.paper)} | {_pct(o.get('label_accuracy'))} | "
            f"{_solved(o)} |"
        )
    return lines


def _worse_rows(results: dict[str, Any]) -> list[tuple[str, str, float, float]]:
    out = []
    for exp in TABLE_EXPERIMENTS:
        r = results["experiments"][exp.key]
        for variant in ("paper", "ours"):
            m = r[variant]["err"]["mean"]
            if m is not None and m > exp.paper:
                out.append((exp.row, variant, m, exp.paper))
    return out


def _protocol(results: dict[str, Any]) -> list[str]:
    p = results["protocol"]
    d = p["offset"]
    curves = ", ".join(
        f"{e.dataset} {results['experiments'][e.key]['dataset_params']['n_per_sheet']} per curve "
        f"(offset {results['experiments'][e.key]['dataset_params']['offset']:g})"
        for e in CURVE_EXPERIMENTS
    )
    return [
        "| parameter | value |",
        "|---|---|",
        "| surfaces | (x, y) ∈ [−0.5, 0.5]²: plane z = 0.02, sphere z = √(0.9² − x² − y²), "
        "z = −x² − y², z = x² − y²; the second sheet is the TRUE offset surface at distance d "
        "along the unit normal (not a shifted copy) |",
        f"| wall thickness (offset) d | {d:g} (not stated in the paper; matches the plane "
        "z = 0.02 and the size of the Table 1 errors) |",
        f"| points | {p['n_per_sheet']} per sheet, base (x, y) uniform in the square |",
        f"| noise | {p['noise_model']}; noisy rows: std = {p['noise_fraction']:g} d = "
        f"{p['noise_std']:g} (the paper's \"22.5 % of the distance\"; it does not say std or "
        "amplitude) |",
        f"| reference points | the {p['grid']}×{p['grid']} = {p['references']} grid-cell centres "
        "of the square, lifted onto the true middle surface (the paper's 64 local models; the "
        "paper samples a principal surface, see the reference-point check below) |",
        f"| neighbourhood B_x | radius {p['radius_factor']:g} × thickness, {p['thickness']} "
        "(Sect. 4) |",
        f"| weights / init | {p['weight']} (eq. 4) / \"{p['init']}\" (the init comparison below "
        "measures the paper's scheme) |",
        "| objective | paper objective = the product objective (3) solved as is (refine=0); "
        "ours = the same solve followed by 3 rounds of assignment refit (refine=3, the "
        "estimator's default) |",
        f"| seeds | {p['seeds']} (mean ± std over them; std with ddof 0) |",
        f"| sweeps, init and reference checks | seeds {p['sweep_seeds']} |",
        f"| curves | {curves}; noise 0.225 × offset; the generators' references (32, 32, 24 and "
        "64 points uniform along the true middle curve) |",
        f"| workers | n_jobs = {p['n_jobs']} |",
    ]


def _experiment_section(exp: Any, r: dict[str, Any], figure: str | None) -> list[str]:
    lines = [f"### {exp.figure}: {exp.title}", ""]
    lines += [
        "| | err (14) | sheet err (B-splines) | label accuracy | mean target error along "
        "the normal (outward +) | solved |",
        "|---|---|---|---|---|---|",
    ]
    for variant, name in (("paper", "paper objective (refine=0)"), ("ours", "ours (refine=3)")):
        v = r[variant]
        lines.append(
            f"| {name} | {_ms(v['err'])} | {_ms(v.get('sheet_err'))} | "
            f"{_pct(v.get('label_accuracy'))} | {_bias(v)} | {_solved(v)} |"
        )
    errs = r["ours"].get("sheet_errors")
    if errs:
        lines += ["", "Sheets that could not be fitted: " + "; ".join(errs)]
    if r.get("paper_value") is not None:
        lines += ["", f"Paper (Table {r['table']}): {r['paper_value']:.4e}."]
    if figure:
        lines += ["", f"![{exp.figure}]({figure})"]
    lines.append("")
    return lines


def _comparison(results: dict[str, Any], figure: str | None) -> list[str]:
    lines = [
        "## Fig. 19: comparison with MPA, boundary approximation and a cluster baseline",
        "",
        "All methods use the same 64 reference points and the same balls B_x (the radius MMSA "
        "estimated). Scores against the exact sheets:",
        "",
        "- **target err** is err (14) of the method's target points; MPA has one target per "
        "reference, which stands in for both sheets (its distance to each true sheet is counted).",
        "- **sheet err** = sqrt(Σ_j mean_q dist(q, true sheet j)²) over the points q of a regular "
        "120 × 120 parameter grid (2000 points for curves) on fitted B-spline sheet j, those over "
        "the box spanned by the reference points (beyond it the splines only extrapolate); MPA's "
        "single sheet is measured against both true sheets.",
        "- (a) MPA: the estimator with the built-in `mpa-surface` model (s = 1).",
        "- (b) boundary approximation: per ball, the 1 % and 99 % quantiles of the heights along "
        "the PCA normal of the ball of twice the radius (measured from the plane through the "
        "ball's centroid) are the two envelope targets; a B-spline surface is fitted to each "
        "envelope.",
        "- (c) MMSA two planes + surface fitting, with the paper's objective and with ours.",
        "- (d) per ball, 1-D 2-means of the heights along the PCA normal, a least-squares plane "
        "per cluster, target = where it meets the normal line; B-spline surface per sheet.",
        "",
    ]
    for key, comp in results["comparison"].items():
        exp = next(e for e in EXPERIMENTS if e.key == key)
        lines += [
            f"**{exp.figure} data ({exp.title})**, mean ± std over seeds "
            f"{results['protocol']['seeds']}:",
            "",
            "| method | target err | sheet err | sheet RMS to true sheet 0 / 1 | label accuracy |",
            "|---|---|---|---|---|",
        ]
        for label in COMPARISON_METHODS:
            m = comp["methods"][label]
            rms = m.get("sheet_rms")
            rms_s = " / ".join(f"{v:.2e}" for v in rms) if rms else "n/a"
            lines.append(
                f"| {label} | {_ms(m.get('err'))} | {_ms(m.get('sheet_err'))} | {rms_s} | "
                f"{_pct(m.get('label_accuracy'))} |"
            )
        lines.append("")
    lines += _comparison_notes(results)
    if figure:
        lines += [f"![Fig. 19]({figure})", ""]
    return lines


def _comparison_notes(results: dict[str, Any]) -> list[str]:
    comp = results["comparison"]
    lines = ["What the numbers say:", ""]
    for key, c in comp.items():
        exp = next(e for e in EXPERIMENTS if e.key == key)
        best = min(c["methods"], key=lambda m: c["methods"][m]["err"]["mean"])
        lines.append(f"- {exp.figure} data: lowest target err: {best}.")
    lines += [
        "- MPA finds one middle sheet, about d/2 from each true sheet, and the boundary envelopes "
        "lie about two noise std outside the sheets: neither separates the sides.",
    ]
    sphere = results["experiments"].get("fig12-sphere-noisy")
    if sphere and "fig10-plane-noisy" in comp:
        r = _stat(sphere["ours"], "radius")
        sag = r * r / (4 * 0.9)
        lines.append(
            "- The cluster baseline is the best method on the flat noisy plane: there each "
            "cluster is exactly one plane, and its unweighted fit gives every point of the ball "
            "the same weight, where the Gauss weights (4) of MMSA concentrate on fewer points. "
            "On curved walls the "
            "same unweighted plane over the "
            f"whole ball sags: by r²/(4R) = {sag:.2e} per sheet on the sphere (r = {r:.3g}, "
            f"R = 0.9), i.e. err ≈ {np.sqrt(2) * sag:.2e}, which is what it scores; MMSA's "
            "weights concentrate near the reference point and keep the sag several times smaller."
        )
    lines.append("")
    return lines


def _sweeps(results: dict[str, Any], figure: str | None) -> list[str]:
    lines = ["## Beyond the paper: noise and density", ""]
    lines += [
        "err (14) on the sphere pair (64 grid references) against the noise std (with "
        f"{results['protocol']['n_per_sheet']} points per sheet) and against the number of "
        f"points per sheet (noise {100 * results['protocol']['noise_fraction']:g} % of d), "
        f"mean over seeds {results['protocol']['sweep_seeds']}. MPA's one target stands in for "
        "both sheets, so its err is about d/√2 whatever the noise: it cannot separate the sides.",
        "",
    ]
    if figure:
        lines += [f"![sweeps]({figure})", ""]
    for axis, sw in results["sweeps"].items():
        head = "noise / d" if axis == "noise" else "points per sheet"
        lines += [f"| method \\ {head} | " + " | ".join(f"{v:g}" for v in sw["values"]) + " |"]
        lines += ["|---|" + "---|" * len(sw["values"])]
        for label, rows in sw["methods"].items():
            cells = [_e(r.get("err", {}).get("mean"), 2) for r in rows]
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def _init(results: dict[str, Any]) -> list[str]:
    rows = results["init"]
    if not rows:
        return []
    cols = list(rows[0]["results"])
    lines = [
        "## Initial guess: the paper's scheme against the cluster default",
        "",
        "Sect. 4's initial guess (`init=\"paper\"`: offset of the second sheet from the uppermost "
        "point) against the default (`init=\"cluster\"`: 1-D k-means of the heights), each with "
        "both objectives; err (14) mean over seeds "
        f"{results['protocol']['sweep_seeds']} and the local models solved.",
        "",
        "| case | " + " | ".join(cols) + " |",
        "|---|" + "---|" * len(cols),
    ]
    for row in rows:
        cells = [
            f"{_e(row['results'][c]['err']['mean'])} ({_solved(row['results'][c])})" for c in cols
        ]
        lines.append(f"| {row['figure']} {row['experiment']} | " + " | ".join(cells) + " |")
    gaps = [
        abs(r["results"][f"init=paper, {v}"]["err"]["mean"]
            / r["results"][f"init=cluster, {v}"]["err"]["mean"] - 1)
        for r in rows for v in ("paper", "ours")
    ]
    lines += [
        "",
        f"The two schemes differ by at most {100 * max(gaps):.1f} % in err (14) on these cases, "
        "and solve the same number of local models: the initial guess leaves no measurable trace "
        "in these cases, the four curves included. The cluster default is kept because it "
        "starts every component on its own sheet, which the paper's rule (offsets from the "
        "uppermost point) does not promise for s > 2; these cases do not show that it matters.",
        "",
    ]
    return lines


def _references(results: dict[str, Any]) -> list[str]:
    rows = results["references"]
    if not rows:
        return []
    lines = [
        "## Reference points found from the data",
        "",
        "The tables use reference points on the TRUE middle surface (the protocol above). A user "
        "has no such surface; the estimator then spreads reference points over the cloud and "
        "pulls them onto its middle surface (`references=None`). The same rows with those "
        "reference points (ours, refine=3), seeds "
        f"{results['protocol']['sweep_seeds']}:",
        "",
        "| Example | paper | ours, grid references | ours, references from the data | same, "
        "interior references only | solved, all seeds (interior) |",
        "|---|---|---|---|---|---|",
    ]
    for row in rows:
        grid = results["experiments"][row["experiment"]]["ours"]["err"]
        lines.append(
            f"| {row['row']} | {row['paper_value']:.4e} | {_ms(grid)} | "
            f"{_ms(row['auto']['err'])} | {_ms(row['auto'].get('err_interior'))} | "
            f"{_solved(row['auto'])} ({sum(row['auto']['interior']['values']):.0f}) |"
        )
    above = [
        row["row"]
        for row in rows
        if (row["auto"]["err"]["mean"] or 0.0) > row["paper_value"]
    ]
    lines += [
        "",
        "Above the paper's value with references from the data: "
        + (", ".join(above) if above else "none") + ".",
        "",
        "Interior references are those over the box of the grid references; the others have "
        "half balls at the border of the cloud, where a local fit sees one side only of its "
        "reference point. The data-driven references are slightly off the true middle surface, "
        "which does not matter: target points are where the sheets meet the normal line.",
        "",
    ]
    return lines


def _stat(res: dict[str, Any], key: str) -> float:
    return float(res[key]["mean"])


def _explain(results: dict[str, Any]) -> list[str]:
    f = results["protocol"]["noise_fraction"]
    d = results["protocol"]["offset"]
    worse = _worse_rows(results)
    lines = ["### Rows above the paper's value", ""]
    if not worse:
        lines += ["None: every row of both columns is at or below the paper's value.", ""]
    else:
        for row, variant, m, p in worse:
            name = "paper objective (refine=0)" if variant == "paper" else "ours (refine=3)"
            lines.append(f"- {row}, {name}: {m:.3e} against the paper's {p:.4e}.")
        lines.append("")
    plane = results["experiments"]["fig10-plane-noisy"]
    b_paper, b_ours = _stat(plane["paper"], "bias"), _stat(plane["ours"], "bias")
    rho = _stat(plane["ours"], "radius") / 3  # half the mean distance to X in a uniform disc
    product = np.sqrt(0.25 + f * f) - 0.5
    pull = f * f * d * d / rho**2
    lines += [
        "Why the paper's objective loses precision under noise, and what is left in ours:",
        "",
        "- For a symmetric wall with Gaussian noise of std σ = f d, the product objective "
        "E[(h − c₁)²(h − c₂)²] over the heights h is minimised by sheets at ±√(d²/4 + σ²): each "
        f"sheet is pushed outward by (√(1/4 + f²) − 1/2) d = {product:.3f} d at f = {f:g}.",
        "- The Gauss weights (4) are centred on the reference point, in the middle of the wall, so "
        "within each noisy sheet they favour the points on its inner side: a weighted mean of "
        f"heights moves inward by about 2σ²(d/2)/ρ² = {pull:.3f} d (ρ ≈ r/3 = {rho:.3g}, r the "
        "radius of B_x). In the paper's objective this pull cancels part of the outward push. "
        "Ours refits each sheet to its own points with Gauss weights of the distance in the "
        "tangent plane of the solved normal, which no height changes, so it has neither bias.",
        "- Measured mean target offset along the normal on the noisy plane (outward positive): "
        f"paper objective {b_paper:+.4f} d, ours {b_ours:+.4f} d. A bias b on both sheets alone "
        f"gives err (14) = √2·|b|·d: {np.sqrt(2) * abs(b_paper) * d:.2e} for the paper objective "
        f"(already above the paper's 8.91e-4 before any sampling error) and "
        f"{np.sqrt(2) * abs(b_ours) * d:.2e} for ours; the rest of ours is the sampling error of "
        "the local fits.",
        "- The paper does not say whether \"22.5 % noise\" is a std or an amplitude. Uniform noise "
        f"of amplitude {f:g} d has std {f / np.sqrt(3):.3f} d and a product-objective bias of "
        f"{np.sqrt(0.25 + f * f / 3) - 0.5:.3f} d, so the paper's noisy rows may well have been "
        "measured at less noise than ours. We keep the std reading for every row rather than "
        "choose a reading per row.",
        "",
    ]
    return lines


def render_readme(
    results: dict[str, Any], figures: dict[str, str], *, command: str
) -> str:
    """The report page.

    Parameters
    ----------
    results : dict
        What :func:`mmcsa_sym.bench.reproduce.reproduce` writes to ``results.json``.
    figures : dict
        Figure key -> file name (relative to the page) of every figure that was written.
    command : str
        The command that regenerates the report.
    """
    p = results["protocol"]
    lines = [
        "# Reproduction of the paper's experiments",
        "",
        "*Moving Multiple Curves/Surfaces Approximation of Mixed Point Clouds* (MMC/SA), Sect. 5: "
        "every experiment, Tables 1 and 2, the Fig. 19 comparison, and measurements beyond the "
        "paper. Generated by",
        "",
        "```",
        command,
        "```",
        "",
        f"Protocol `{p['name']}`; {results['runtime']['fits']} local-model fits in "
        f"{results['runtime']['total_seconds']:.0f} s on {p['n_jobs']} worker "
        f"({results['environment']['python']}, numpy {results['environment']['numpy']}, "
        f"scipy {results['environment']['scipy']}, casadi {results['environment']['casadi']}). "
        "All numbers are also in [`results.json`](results.json).",
        "",
    ]
    if p["name"] != "full":
        lines += [
            "**This is the reduced `--quick` run** (fewer points, references, seeds and sweep "
            "values): its numbers are NOT comparable with the paper's.",
            "",
        ]
    lines += ["## Protocol", "", *_protocol(results), ""]
    lines += [
        "## Table 1: two planes approximation, err (14)",
        "",
        *_table(results, "1"),
        "",
        "## Table 2: two paraboloids approximation, err (14)",
        "",
        *_table(results, "2"),
        "",
    ]
    lines += _explain(results)
    lines += _references(results)
    lines += ["## Experiments", ""]
    lines += [
        "Each figure: (a) the cloud coloured by true side and the reference points; (b) the "
        "target points and the fitted B-spline sheets (ours); (c) a section across the wall: "
        "offsets from the true middle sheet in units of d, of the points in a thin slab (coloured "
        "by our labels), of the targets (× ours, + paper objective) and of the fitted sheets "
        "(lines); colours are the true sides, our sheets coloured by the true side they "
        "match; (d) the histogram of target errors along the normal. Scores are mean ± std "
        "over the seeds; sheet err is defined in the Fig. 19 section.",
        "",
    ]
    for exp in CURVE_EXPERIMENTS + TABLE_EXPERIMENTS + OTHER_SURFACE_EXPERIMENTS:
        lines += _experiment_section(exp, results["experiments"][exp.key], figures.get(exp.key))
    lines += _comparison(results, figures.get("fig19-comparison"))
    lines += _sweeps(results, figures.get("sweeps"))
    lines += _init(results)
    lines += [
        "## Run time",
        "",
        "| section | seconds |",
        "|---|---|",
        *[f"| {k} | {v:.1f} |" for k, v in results["runtime"]["sections"].items()],
        f"| figures | {results['runtime'].get('figures_seconds', 0.0):.1f} |",
        "",
    ]
    return "\n".join(lines)
