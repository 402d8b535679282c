"""The ``mmcsa-sym`` command line.

The options of ``fit`` and ``demo`` are generated from the estimator's
parameter table (:data:`mmcsa_sym.params.PARAMETERS`): one flag per parameter,
with its default and help; ``--workers`` and ``--jobs`` are both ``n_jobs``.

Exit status: 0 on success, 2 on bad input or usage (one line on stderr naming
the file, line or key, no traceback), 1 on an internal error.
"""

# ruff: noqa: E402 - the imports after the signals are held (below)
from __future__ import annotations

import signal
import sys

# Run as the program: a SIGINT or SIGTERM that arrives while the modules below load is held
# until main() starts, which then exits 130 with nothing written. Raised inside a C
# extension's initialisation (numpy's, 0.2 s into a run under load), the KeyboardInterrupt
# would come out as an ImportError with a traceback. An ignored signal stays ignored.
_EARLY: list[int] = []
_EARLY_PREVIOUS: dict[int, object] = {}
if __name__ == "__main__":
    for _sig in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(_sig) is not signal.SIG_IGN:
            _EARLY_PREVIOUS[_sig] = signal.signal(_sig, lambda signum, frame: _EARLY.append(signum))

import argparse
import contextlib
import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mmcsa_sym.errors import InputError
from mmcsa_sym.io.results import MESH_FORMATS
from mmcsa_sym.params import PARAMETERS, add_cli_options

__all__ = ["main"]

PROG = "mmcsa-sym"


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, status 2, as for bad input
        raise InputError(f"usage: {message} (see '{self.prog} --help')")


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _add_fit_options(p: argparse.ArgumentParser, *, require_model: bool = False) -> None:
    # Every estimator parameter, from its row of the table (flag, default, help).
    add_cli_options(p, required=("model",) if require_model else ())
    p.add_argument(
        "--scheduler",
        default=None,
        help="dask scheduler address (default with --executor dask: a LocalCluster)",
    )
    p.add_argument(
        "--s-max",
        type=_positive_int,
        default=None,
        help="--model auto: largest number of sheets tried (default: 4)",
    )
    p.add_argument(
        "--families",
        default=None,
        help="--model auto: comma-separated families tried (default: plane,paraboloid for "
        "surfaces, line,parabola for curves)",
    )
    p.add_argument(
        "--no-mixed",
        action="store_true",
        help="--model auto: no candidates that mix a curved and flat components",
    )
    p.add_argument(
        "--overwrite", action="store_true", help="replace the outputs of an earlier run in --out"
    )
    p.add_argument(
        "--no-preview", action="store_true", help="do not render preview.png and thickness.png"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar and no report")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG,
        description="Separate mixed point clouds of thin-wall objects "
        "with Moving Multiple Curves/Surfaces Approximation (MMC/SA).",
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    fit = sub.add_parser("fit", help="separate the sheets of a point cloud")
    fit.add_argument("input", help="point file: .xyz .txt .pts .csv .ply .npy")
    fit.add_argument("--references", default=None, help="file of reference points")
    fit.add_argument("--out", default="mmcsa-out", help="output folder (default: mmcsa-out)")
    fit.add_argument(
        "--step",
        action="store_true",
        help='also write sheet-<j>.step, B-spline patches for CAD (needs: pip install '
        '"mmcsa_sym[cad]")',
    )
    fit.add_argument(
        "--step-unit",
        default="MM",
        help="length unit the STEP files are labelled with; coordinates are written as they "
        "are (default: MM)",
    )
    fit.add_argument(
        "--mesh-format",
        default="ply",
        choices=MESH_FORMATS,
        help="format of the 3-D sheet-<j> meshes: ply keeps the thickness and errors per "
        "vertex, obj only the vertices, normals and faces (default: ply)",
    )
    fit.add_argument(
        "--drop-invalid",
        action="store_true",
        help="skip unparsable or non-finite rows instead of failing",
    )
    _add_fit_options(fit, require_model=True)

    sub.add_parser("models", help="list the built-in models and their variables")

    demo = sub.add_parser("demo", help="the main job on a built-in noisy thin-wall sample")
    demo.add_argument("--out", default="mmcsa-demo", help="output folder (default: mmcsa-demo)")
    _add_fit_options(demo)

    rep = sub.add_parser("reproduce", help="regenerate the paper-reproduction report")
    rep.add_argument("--out", default="reports/paper", help="report folder")
    rep.add_argument("--quick", action="store_true", help="a reduced run (under a minute)")
    rep.add_argument("--quiet", action="store_true")
    rep.add_argument(
        "--overwrite", action="store_true", help="replace the files of an earlier report in --out"
    )

    comp = sub.add_parser("compile", help="precompile the generated solvers of models")
    comp.add_argument("models", nargs="+", help="built-in names or TOML paths")
    comp.add_argument(
        "--sizes",
        default=None,
        help="comma-separated padded neighbourhood sizes (default: common sizes)",
    )
    return parser


def _estimator(args: argparse.Namespace, model):
    from mmcsa_sym.estimator import MMCSA

    params = {p.name: getattr(args, p.name) for p in PARAMETERS if p.flags}
    params["model"] = model
    if args.executor == "dask":
        from mmcsa_sym.distributed import dask_map

        # The cluster gets the workers; the estimator then maps over it.
        params["executor"] = dask_map(args.scheduler, n_workers=args.n_jobs)
        params["n_jobs"] = 1
    elif args.scheduler:
        raise InputError("--scheduler: only meaningful with --executor dask")
    params["selection"] = _selection_options(args, model)
    params["progress"] = args.progress and not args.quiet
    return MMCSA(**params)


def _selection_options(args: argparse.Namespace, model) -> dict | None:
    given = {
        "--selection": args.selection is not None,
        "--s-max": args.s_max is not None,
        "--families": args.families is not None,
        "--no-mixed": args.no_mixed,
    }
    if model != "auto":
        for flag, used in given.items():
            if used:
                raise InputError(f"{flag}: only meaningful with --model auto")
        return None
    options: dict = dict(args.selection or {})
    if args.s_max is not None:
        options["s_max"] = args.s_max
    if args.families is not None:
        options["families"] = [f.strip() for f in args.families.split(",") if f.strip()]
    if args.no_mixed:
        options["mixed"] = False
    return options or None


def _report(est, out: Path, files: list[Path]) -> None:
    ok = int(est.success_.sum())
    print(
        f"{est.spec_.name}: {ok}/{len(est.success_)} local models solved, "
        f"{len(est.labels_)} points labelled into {est.targets_.shape[1]} sheets "
        f"({int((est.labels_ < 0).sum())} undecided); "
        f"local solves {est.timings_['local_solve']:.2f} s"
    )
    t = est.thickness_[np.isfinite(est.thickness_)]
    if t.size:
        std = float(np.nanmedian(est.thickness_std_))
        line = (f"wall thickness: median {np.median(t):.4g} (± {std:.2g}), "
                f"min {t.min():.4g}, max {t.max():.4g}")
        if est.min_thickness is not None:
            line += f"; {len(est.thin_references())} reference points below {est.min_thickness:g}"
        print(line)
    if getattr(est, "models_", None) is not None:
        counts = est.selection_.summary()["counts"]
        chosen = ", ".join(f"{name} at {n}" for name, n in counts.items())
        print(f"auto: {chosen} reference points; global choice {est.spec_.name}")
    print(f"wrote {', '.join(f.name for f in files)} to {out}")


def _cmd_fit(args: argparse.Namespace) -> int:
    from mmcsa_sym import capture
    from mmcsa_sym.io import load_points, read_points
    from mmcsa_sym.io.results import write_fit

    # Cheap checks first, the points last: arguments, spec, output folder (and the
    # kernel cache), the input file; only then the work.
    est = _estimator(args, args.model)
    spec = est._validate_params()
    if spec is not None:
        est.model = spec
    _check_out(args.out, args.overwrite)
    _check_cache()
    pf = load_points(args.input, drop_invalid=args.drop_invalid)
    refs = read_points(args.references) if args.references else None
    _check_dims(spec, pf.points, args.input, refs, args.references)
    if args.step:  # before the (long) fit
        from mmcsa_sym.io.step import check_unit, require_cad

        require_cad()
        check_unit(args.step_unit)
    try:
        est.fit(pf.points, references=refs)
    except InputError as exc:
        # The estimator names its arrays; here they are files. It checks the cloud's extent
        # (far outliers, coordinates too large) first, so the command line need not as well.
        msg = str(exc)
        for name, path in (("points", args.input), ("references", args.references)):
            if path and msg.startswith(f"{name}: "):
                raise type(exc)(f"{path}: {msg[len(name) + 2:]}") from None
        raise
    if _signalled["hit"]:
        # The signal's Interrupted did not come up: CasADi catches an exception raised while
        # IPOPT runs and ends that solve as failed ("NonIpopt_Exception_Thrown"), and the fit
        # went on without the model. Interrupted all the same: nothing is written.
        raise Interrupted
    extra = {
        "input": {
            "path": str(args.input),
            "format": pf.format,
            "points": len(pf.points),
            "dropped_rows": int(pf.n_dropped),
        },
        "warnings": capture.current().summary(),
    }
    if args.drop_invalid and not args.quiet:
        print(f"{args.input}: dropped {pf.n_dropped} invalid rows", file=sys.stderr)
    files = write_fit(
        est,
        args.out,
        overwrite=args.overwrite,
        preview=not args.no_preview,
        points=pf.points,
        extra=extra,
        step=args.step,
        step_unit=args.step_unit,
        mesh_format=args.mesh_format,
    )
    if not args.quiet:
        _report(est, Path(args.out), files)
    return 0


def _check_dims(spec, points, path: str, refs, refs_path: str | None) -> None:
    # The estimator only knows the arrays; name the files at fault here.
    dim = points.shape[1]
    if spec is None:  # --model auto: curves in 2-D, surfaces in 3-D
        if dim not in (2, 3):
            raise InputError(f"{path}: --model auto expects 2-D or 3-D points, got {dim}-D")
    elif dim not in spec.point_dims:
        want = " or ".join(f"{d}-D" for d in spec.point_dims)
        raise InputError(f"{path}: model '{spec.name}' expects {want} points, got {dim}-D")
    if not (points.max(axis=0) > points.min(axis=0)).any():
        raise InputError(f"{path}: all points coincide")
    if refs is not None and refs.shape[1] != dim:
        raise InputError(
            f"{refs_path}: expected {dim}-D reference points like {path}, got {refs.shape[1]}-D"
        )


def _check_out(out: str, overwrite: bool) -> None:
    # Fail before the (long) fit rather than after it; staged_output checks again.
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        raise InputError(f"{out}: exists and is not empty; pass --overwrite")
    # The files are staged beside the folder, which is created with its missing parents:
    # the nearest existing ancestor of the parent must take a new folder.
    base = Path(os.path.abspath(path)).parent
    while not base.exists() and base != base.parent:
        base = base.parent
    if not base.is_dir():
        raise InputError(f"{out}: cannot be created: {base} is not a folder")
    try:
        probe = tempfile.mkdtemp(prefix=".mmcsa-probe-", dir=base)
    except OSError as exc:
        raise InputError(f"{out}: cannot be created in {base}: {exc.strerror or exc}") from None
    os.rmdir(probe)


#: A demo writes this file into its output folder: a later demo may replace what it finds
#: there, and nothing else (any other non-empty folder still needs --overwrite).
DEMO_MARKER = ".mmcsa-demo"


def _check_cache() -> None:
    # A kernel cache that others can write to is refused (exit 2) before any work.
    from mmcsa_sym.local.kernels import check_cache, compile_enabled

    if compile_enabled():
        with contextlib.suppress(OSError):  # cannot be created: interpreted, warned later
            check_cache()


def _cmd_demo(args: argparse.Namespace) -> int:
    from mmcsa_sym import capture
    from mmcsa_sym.bench.datasets import sphere_pair
    from mmcsa_sym.bench.metrics import label_accuracy, target_error
    from mmcsa_sym.io.results import write_fit

    est = _estimator(args, args.model)
    est._validate_params()
    # A demo may replace its own earlier output (recognised by its marker file).
    overwrite = args.overwrite or (Path(args.out) / DEMO_MARKER).is_file()
    _check_out(args.out, overwrite)
    _check_cache()
    data = sphere_pair(n=12000, noise_fraction=0.225, seed=0)
    est.fit(data.points)
    err = target_error(est.targets_, data, success=est.success_)
    correct = label_accuracy(est.labels_, data.side)
    extra = {
        "input": {"dataset": data.name, "params": data.params},
        "accuracy": {"err14": err, "labels_correct": correct},
        "warnings": capture.current().summary(),
    }
    files = write_fit(
        est,
        args.out,
        overwrite=overwrite,
        preview=not args.no_preview,
        points=data.points,
        extra=extra,
    )
    (Path(args.out) / DEMO_MARKER).write_text("written by mmcsa-sym demo; a rerun replaces it\n")
    if not args.quiet:
        print(
            f"demo: sphere pair, offset {data.offset:g}, noise {data.noise:g} "
            f"(22.5 % of the offset), {len(data.points)} points"
        )
        _report(est, Path(args.out), files)
        print(f"err (14) = {err:.3g}; labels correct: {100 * correct:.1f} %")
    return 0


def _cmd_models(args: argparse.Namespace) -> int:
    from mmcsa_sym.spec import builtin_model_names, load_model
    from mmcsa_sym.symbolic import build_model

    rows = []
    for name in builtin_model_names():
        spec = load_model(name)
        model = build_model(spec)
        fams = "+".join(c.family for c in spec.components)
        rows.append((name, spec.kind, str(spec.s), fams, " ".join(model.variable_names)))
    widths = [
        max(len(r[i]) for r in [*rows, ("name", "kind", "s", "families", "")]) for i in range(4)
    ]
    head = ("name", "kind", "s", "families", "decision variables")
    for row in [head, *rows]:
        print("  ".join(c.ljust(w) for c, w in zip(row[:4], widths, strict=True)) + "  " + row[4])
    return 0


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from mmcsa_sym.bench.reproduce import reproduce

    reproduce(args.out, quick=args.quick, verbose=not args.quiet, overwrite=args.overwrite)
    return 0


def _cmd_compile(args: argparse.Namespace) -> int:
    from mmcsa_sym.local.kernels import precompile

    sizes = None
    if args.sizes:
        try:
            sizes = [int(s) for s in args.sizes.split(",")]
        except ValueError:
            raise InputError(
                f"--sizes: expected comma-separated integers, got {args.sizes!r}"
            ) from None
    for line in precompile(args.models, sizes=sizes):
        print(line)
    return 0


COMMANDS = {
    "fit": _cmd_fit,
    "models": _cmd_models,
    "demo": _cmd_demo,
    "reproduce": _cmd_reproduce,
    "compile": _cmd_compile,
}


class Interrupted(KeyboardInterrupt):
    """A SIGTERM or SIGINT turned into an exception that unwinds like Ctrl-C.

    A subclass, not ``KeyboardInterrupt`` itself: CPython marks the process as killed by
    SIGINT (exit -2, whatever ``sys.exit`` says) when an exact ``KeyboardInterrupt``
    leaves any string ``exec``/``eval`` on its way up (``run_eval_code_obj``), and SymPy
    and ``dataclasses`` run such strings. The subclass is caught by every ``except
    KeyboardInterrupt`` and leaves that flag alone, so an interrupted run exits 130.
    """


# Whether a signal reached this run. An Interrupted raised inside the initialisation of a C
# extension module comes out as "ImportError: initialization failed", its cause lost; seen
# once in 20 SIGINTs under load, where the documented outcome is exit 130.
_signalled = {"hit": False}


def _terminate(signum: int, frame: object) -> None:
    # Unwind like Ctrl-C so that staged outputs are removed, not left half-written.
    _signalled["hit"] = True
    raise Interrupted


_INTERRUPTED = f"{PROG}: interrupted; no partial output was written"


def _quiet_unraisable(previous: Callable[[Any], object]) -> Callable[[Any], object]:
    """A ``sys.unraisablehook`` that drops the Interrupted of this run's signal.

    Raised where Python cannot raise (a weakref callback of the import lock, a lazy import
    0.6 s into a run under load), the exception is swallowed and its traceback printed; the
    run notices the signal all the same (``_signalled``) and writes nothing, so the
    traceback would only bury the one line the interrupted run prints. Everything else goes
    to ``previous``.
    """

    def hook(unraisable: Any) -> None:
        if isinstance(unraisable.exc_value, KeyboardInterrupt) and _signalled["hit"]:
            return
        previous(unraisable)

    return hook


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``mmcsa-sym``; returns the exit status."""
    for sig, previous in _EARLY_PREVIOUS.items():
        signal.signal(sig, previous)
    _EARLY_PREVIOUS.clear()
    if _EARLY:  # a signal held while the modules loaded
        print(_INTERRUPTED, file=sys.stderr)
        return 130
    try:
        return _main(argv)
    except KeyboardInterrupt:
        # A signal while the run was being wound up (an error reported, the handler put
        # back): the outputs are complete or untouched all the same. Without this, the
        # KeyboardInterrupt of a SIGTERM would end the process as if by SIGINT (exit -2).
        print(_INTERRUPTED, file=sys.stderr)
        return 130


def _main(argv: Sequence[str] | None) -> int:
    import signal

    from mmcsa_sym import capture

    previous = None
    previous_int = None
    previous_hook = sys.unraisablehook
    _signalled["hit"] = False
    sys.unraisablehook = _quiet_unraisable(previous_hook)
    try:
        previous = signal.signal(signal.SIGTERM, _terminate)
        # Ctrl-C the same way, unless SIGINT is ignored (a job in the background of a shell).
        if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            previous_int = signal.signal(signal.SIGINT, _terminate)
        args = build_parser().parse_args(argv)
        # Warnings are counted (summary.json), not printed: on exit 2 stderr holds one line.
        with capture.captured() as counts:
            status = COMMANDS[args.command](args)
        # mmcsa_sym's own warnings (a rebuilt cache entry, no compiler) are not numeric
        # noise: one line each, after the run, even with --quiet (which silences reports).
        for notice in counts.notices:
            print(f"{PROG}: warning: {notice}", file=sys.stderr)
        return status
    except InputError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # The reader of our output went away (e.g. `| head`): not an error of ours.
        sys.stdout = open(os.devnull, "w")  # silences the flush at exit
        return 0
    except KeyboardInterrupt:
        print(_INTERRUPTED, file=sys.stderr)
        return 130
    except Exception as exc:
        if _signalled["hit"]:
            # The signal's Interrupted was turned into another error on its way up (a C
            # extension's init, a library's broad except): the run was interrupted all the same.
            print(_INTERRUPTED, file=sys.stderr)
            return 130
        if os.environ.get("MMCSA_SYM_DEBUG"):
            raise
        print(
            f"{PROG}: internal error: {type(exc).__name__}: {exc} "
            "(set MMCSA_SYM_DEBUG=1 for a traceback)",
            file=sys.stderr,
        )
        return 1
    finally:
        sys.unraisablehook = previous_hook
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        if previous_int is not None:
            signal.signal(signal.SIGINT, previous_int)


if __name__ == "__main__":
    sys.exit(main())
