"""Reproduction of the paper's experiments: ``mmcsa-sym reproduce``.

:func:`reproduce` runs every experiment of Sect. 5 under a stated protocol
(:data:`~mmcsa_sym.bench.reproduce.experiments.FULL`, or the reduced
:data:`~mmcsa_sym.bench.reproduce.experiments.QUICK`), and writes into one folder:

- ``README.md``: Tables 1 and 2 beside the paper's values, one figure per experiment, the Fig. 19
  comparison, the noise and density sweeps, the initial-guess comparison and the protocol;
- ``results.json``: every number of the page;
- the PNG figures.

The folder is written as one transaction (:func:`mmcsa_sym.io.staged_output`).
"""

from __future__ import annotations

import json
import math
import platform
import sys
import time
from pathlib import Path
from typing import Any

from mmcsa_sym.bench.reproduce.experiments import (
    COMPARISON_DATA,
    EXPERIMENTS,
    FULL,
    QUICK,
    Protocol,
    Runner,
)

__all__ = ["reproduce", "run"]

COMMAND = "mmcsa-sym reproduce --out {out} --overwrite"


def run(protocol: Protocol, *, verbose: bool = True) -> tuple[dict[str, Any], Runner]:
    """Run every experiment of `protocol`; return the results and the runner (with artifacts).

    Parameters
    ----------
    protocol : Protocol
    verbose : bool
        One progress line per fit on stderr.

    Returns
    -------
    results : dict
        JSON-able; see ``results.json``.
    runner : Runner
    """
    def log(line: str) -> None:
        if verbose:
            print(line, file=sys.stderr, flush=True)

    runner = Runner(protocol, log=log)
    t0 = time.perf_counter()
    results: dict[str, Any] = {"protocol": protocol.as_dict(), "experiments": {}}
    for exp in EXPERIMENTS:
        results["experiments"][exp.key] = runner.timed(
            exp.key, lambda exp=exp: runner.experiment(exp)
        )
    by_key = {e.key: e for e in EXPERIMENTS}
    results["comparison"] = {
        key: runner.timed(f"comparison {key}", lambda key=key: runner.comparison(by_key[key]))
        for key in COMPARISON_DATA
    }
    results["sweeps"] = {
        axis: runner.timed(f"sweep {axis}", lambda axis=axis: runner.sweep(axis))
        for axis in ("noise", "density")
    }
    results["init"] = runner.timed("init comparison", runner.init_comparison)
    results["references"] = runner.timed("reference comparison", runner.reference_comparison)
    results["runtime"] = {
        "total_seconds": time.perf_counter() - t0,
        "fits": runner.n_fits,
        "sections": dict(runner.seconds),
    }
    results["environment"] = _environment()
    return results, runner


def reproduce(
    out: str | Path, *, quick: bool = False, verbose: bool = True, overwrite: bool = False
) -> dict[str, Any]:
    """Regenerate the reproduction report in `out`.

    Parameters
    ----------
    out : str or path
        Report folder; created if missing.
    overwrite : bool
        Replace the files of an earlier report in ``out``. Otherwise a folder that is
        not empty is refused, before anything is computed (as ``mmcsa-sym fit``).
    quick : bool
        The reduced protocol (under a minute): fewer points, references, seeds and sweep values.
    verbose : bool
        Progress on stderr.

    Returns
    -------
    dict
        The results written to ``results.json``.
    """
    from mmcsa_sym.bench.reproduce import figures
    from mmcsa_sym.bench.reproduce.report import render_readme
    from mmcsa_sym.errors import InputError
    from mmcsa_sym.io import staged_output

    folder = Path(out)
    if folder.exists() and not folder.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    if folder.is_dir() and any(folder.iterdir()) and not overwrite:
        raise InputError(f"{out}: exists and is not empty; pass --overwrite")
    protocol = QUICK if quick else FULL
    results, runner = run(protocol, verbose=verbose)
    t0 = time.perf_counter()
    with staged_output(out, overwrite=overwrite) as stage:
        written: dict[str, str] = {}
        for exp in EXPERIMENTS:
            name = f"{exp.key}.png"
            figures.experiment_figure(stage / name, exp, runner.artifacts, protocol,
                                      results["experiments"][exp.key])
            written[exp.key] = name
        figures.comparison_figure(stage / "fig19-comparison.png", runner.artifacts, protocol,
                                  results["comparison"])
        written["fig19-comparison"] = "fig19-comparison.png"
        figures.sweep_figure(stage / "sweeps.png", results["sweeps"], protocol)
        written["sweeps"] = "sweeps.png"
        results["runtime"]["figures_seconds"] = time.perf_counter() - t0
        results["figures"] = written
        (stage / "results.json").write_text(
            json.dumps(_finite(results), indent=1, allow_nan=False) + "\n"
        )
        command = COMMAND.format(out=out) + (" --quick" if quick else "")
        (stage / "README.md").write_text(render_readme(results, written, command=command))
    return results


def _finite(obj: Any) -> Any:
    """A copy with non-finite floats replaced by None, so the JSON is standard."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _environment() -> dict[str, str]:
    import casadi
    import numpy
    import scipy

    return {
        "python": f"Python {platform.python_version()}",
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
        "casadi": casadi.__version__,
        "machine": platform.machine(),
    }
