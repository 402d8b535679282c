"""All local solves of a fit: fallback chain, chunking and parallel workers.

Every reference point is solved independently, so the work is split into
chunks of reference points. A chunk carries only the points its
neighbourhoods need (never the whole cloud), so the same chunks serve
process pools and distributed executors. Results do not depend on how the
work is split: each reference point is solved from the same data with the
same start, whatever the chunk or worker.

The fallback chain of a reference point (Sect. 5.1 of the paper and issue 6):

1. the requested weights (Gauss (4) by default);
2. inverse-square weights 1/|P - X|^2, the paper's remedy;
3. the requested weights again, started with the anchored component on the
   other side of the neighbourhood.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from mmcsa_sym.spec import ModelSpec, load_model

__all__ = [
    "Chunk",
    "LocalSolutions",
    "fallback_steps",
    "make_chunks",
    "solve_chunk",
    "solve_local_models",
]


@dataclass(frozen=True)
class Chunk:
    """The data of a contiguous block of reference points.

    Attributes
    ----------
    start : int
        Index of the first reference point of the chunk.
    references : (c, D) float
    points : (p, D) float
        The union of the chunk's neighbourhoods.
    index : list of (k_i,) int arrays
        Neighbour indices of each reference point into ``points``.
    scale : (c,) float
        Neighbourhood radius of each reference point (the normalising length).
    normals : (c, D) float or None
        Surface normal hints (see :meth:`LocalSolver.solve`).
    """

    start: int
    references: np.ndarray
    points: np.ndarray
    index: list[np.ndarray]
    scale: np.ndarray
    normals: np.ndarray | None = None


@dataclass
class LocalSolutions:
    """Results of the local solves of m reference points (component order, not oriented).

    Attributes
    ----------
    normals : (m, D) float
    origins : (m, D) float
        o_x of each reference point.
    targets : (m, s, D) float
        NaN where the local model failed.
    success : (m,) bool
    status : (m,) int
    nit : (m,) int
    fun : (m,) float
    step : (m,) int
        Index into :attr:`steps` of the fallback step that succeeded, -1 if none.
    messages : list of str
        Per reference point: the step that succeeded, or why every step failed.
    steps : list of str
        Names of the fallback steps.
    """

    normals: np.ndarray
    origins: np.ndarray
    targets: np.ndarray
    success: np.ndarray
    status: np.ndarray
    nit: np.ndarray
    fun: np.ndarray
    step: np.ndarray
    messages: list[str]
    steps: list[str] = field(default_factory=list)

    @classmethod
    def concatenate(cls, parts: Sequence[LocalSolutions]) -> LocalSolutions:
        """Join the solutions of consecutive chunks."""
        first = parts[0]
        return cls(
            **{
                name: np.concatenate([getattr(p, name) for p in parts])
                for name in (
                    "normals",
                    "origins",
                    "targets",
                    "success",
                    "status",
                    "nit",
                    "fun",
                    "step",
                )
            },
            messages=[m for p in parts for m in p.messages],
            steps=list(first.steps),
        )


def fallback_steps(weight: str, fallback: bool = True) -> list[tuple[str, str, int]]:
    """The fallback chain as (name, weight, side) triples."""
    steps = [(weight, weight, 1)]
    if fallback:
        if weight != "inverse-square":
            steps.append(("inverse-square", "inverse-square", 1))
        steps.append((f"{weight}, other side", weight, -1))
    return steps


def make_chunks(
    points: np.ndarray,
    references: np.ndarray,
    index: Sequence[np.ndarray],
    scale: np.ndarray,
    n_chunks: int,
    normals: np.ndarray | None = None,
) -> list[Chunk]:
    """Split the reference points into at most ``n_chunks`` contiguous chunks.

    Parameters
    ----------
    points : (n, D) float
    references : (m, D) float
    index : sequence of m (k_i,) int arrays
        Neighbour indices into ``points``.
    scale : (m,) float
    n_chunks : int
    normals : (m, D) float, optional
    """
    m = len(references)
    bounds = np.linspace(0, m, max(1, min(n_chunks, m)) + 1).round().astype(int)
    chunks = []
    for lo, hi in itertools.pairwise(bounds):
        if hi <= lo:
            continue
        used = np.unique(np.concatenate([index[i] for i in range(lo, hi)]))
        remap = np.full(len(points), -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        chunks.append(
            Chunk(
                start=int(lo),
                references=references[lo:hi],
                points=points[used],
                index=[remap[index[i]] for i in range(lo, hi)],
                scale=np.asarray(scale[lo:hi], dtype=float),
                normals=None if normals is None else normals[lo:hi],
            )
        )
    return chunks


def solve_chunk(
    spec: ModelSpec | str,
    chunk: Chunk,
    *,
    weight: str = "gauss",
    init: str = "cluster",
    refine: int = 0,
    fallback: bool = True,
    nlpsol_opts: dict | None = None,
    solver: str = "ipopt",
    progress: Callable[[int], None] | None = None,
) -> LocalSolutions:
    """Solve the local models of one chunk (runs in a worker process or in-process).

    Parameters
    ----------
    spec : ModelSpec or str
    chunk : Chunk
    weight : {"gauss", "inverse-square"}
    init : {"cluster", "paper"}
    refine : int
        Rounds of assignment refit after each product solve (0: off).
    fallback : bool
        Run the fallback chain on failure.
    nlpsol_opts : dict, optional
    solver : {"ipopt", "batch"}
        "batch" solves the first step of the chain for the whole chunk with the
        batched Newton method (:mod:`mmcsa_sym.batch`); IPOPT solves the
        reference points it hands back and the rest of the chain.
    progress : callable, optional
        Called with 1 after each reference point.
    """
    from mmcsa_sym.neighbourhoods import WEIGHTS
    from mmcsa_sym.solver import LocalSolver

    if solver not in ("ipopt", "batch"):
        raise ValueError(f"solver: unknown solver {solver!r}")
    spec = load_model(spec)
    local = LocalSolver(spec, nlpsol_opts=nlpsol_opts, init=init, refine=refine)
    steps = fallback_steps(weight, fallback)
    c = len(chunk.references)
    dim = chunk.references.shape[1]
    out = _empty(c, spec.s, dim, [name for name, _, _ in steps])
    batched = [None] * c
    if solver == "batch":
        from mmcsa_sym import batch

        _, wname, side = steps[0]
        nbs = [chunk.points[ix] for ix in chunk.index]
        batched = batch.solve_batch(
            local, chunk.references, nbs,
            [WEIGHTS[wname](nb, x) for nb, x in zip(nbs, chunk.references, strict=True)],
            scales=chunk.scale, side=side, normal_hints=chunk.normals,
        )  # fmt: skip
    for i in range(c):
        x_ref = chunk.references[i]
        nb = chunk.points[chunk.index[i]]
        reasons = []
        for j, (name, wname, side) in enumerate(steps):
            if j == 0 and batched[i] is not None:
                res = batched[i]
            else:
                w = WEIGHTS[wname](nb, x_ref)
                hint = None if chunk.normals is None else chunk.normals[i]
                try:
                    res = local.solve(
                        x_ref, nb, w, scale=chunk.scale[i], side=side, normal_hint=hint
                    )
                except Exception as exc:  # one failing model must not stop the run
                    res = local._failure(9, np.asarray(x_ref, dtype=float), None, _one_line(exc))
            # Status 5 ends the chain early (below); it must be recorded all the same.
            if res.success or res.status == 5 or j == len(steps) - 1:
                out.normals[i] = res.normal
                out.origins[i] = res.origin
                out.targets[i] = res.targets if res.success else np.nan
                out.success[i] = res.success
                out.status[i] = res.status
                out.nit[i] = res.nit
                out.fun[i] = res.fun
            if res.success:
                out.step[i] = j
                out.messages[i] = name
                break
            reasons.append(f"{name}: {res.message}")
            if res.status == 5:
                break  # no weighting can add the missing neighbours
        if not out.success[i]:
            out.messages[i] = "; ".join(reasons)
        if progress is not None:
            progress(1)
    return out


def _one_line(exc: Exception, limit: int = 300) -> str:
    """``Type: message`` on one line (CasADi's messages span several), shortened."""
    text = " ".join(f"{type(exc).__name__}: {exc}".split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _empty(m: int, s: int, dim: int, steps: list[str]) -> LocalSolutions:
    return LocalSolutions(
        normals=np.full((m, dim), np.nan),
        origins=np.full((m, dim), np.nan),
        targets=np.full((m, s, dim), np.nan),
        success=np.zeros(m, dtype=bool),
        status=np.full(m, -1, dtype=np.int64),
        nit=np.zeros(m, dtype=np.int64),
        fun=np.full(m, np.nan),
        step=np.full(m, -1, dtype=np.int64),
        messages=[""] * m,
        steps=steps,
    )


def _solve_chunk_star(args: tuple) -> LocalSolutions:
    spec, chunk, kwargs = args
    if not kwargs.get("count_warnings"):
        return solve_chunk(spec, chunk, **kwargs)
    kwargs = {k: v for k, v in kwargs.items() if k != "count_warnings"}
    from mmcsa_sym import capture

    # The driver counts warnings (mmcsa_sym.capture): so does this worker, for the driver.
    with capture.captured() as counts:
        out = solve_chunk(spec, chunk, **kwargs)
    out.warnings = counts
    return out


def solve_local_models(
    spec: ModelSpec | str,
    points: np.ndarray,
    references: np.ndarray,
    index: Sequence[np.ndarray],
    scale: np.ndarray,
    *,
    weight: str = "gauss",
    init: str = "cluster",
    refine: int = 0,
    fallback: bool = True,
    nlpsol_opts: dict | None = None,
    solver: str = "ipopt",
    n_jobs: int = 1,
    progress: bool = False,
    map_chunks: Callable | None = None,
    normals: np.ndarray | None = None,
) -> LocalSolutions:
    """Solve the local model at every reference point.

    Parameters
    ----------
    spec : ModelSpec or str
    points : (n, D) float
    references : (m, D) float
    index : sequence of m (k_i,) int arrays
        Neighbours of each reference point, as indices into ``points``.
    scale : (m,) float
        Radius of each neighbourhood.
    n_jobs : int
        Worker processes (1: in this process). Results are identical for any value.
    progress : bool
        Show a tqdm progress bar over the reference points.
    map_chunks : callable, optional
        ``map_chunks(function, iterable_of_args) -> iterable of results`` in order;
        an executor hook (e.g. dask). Overrides ``n_jobs``.
    normals : (m, D) float, optional
        Surface normal hints at the reference points.

    Returns
    -------
    LocalSolutions
    """
    spec = load_model(spec)
    kwargs = {
        "weight": weight,
        "init": init,
        "refine": refine,
        "fallback": fallback,
        "nlpsol_opts": nlpsol_opts,
        "solver": solver,
    }
    m = len(references)
    if m == 0:
        return _empty(
            0, spec.s, points.shape[1], [n for n, _, _ in fallback_steps(weight, fallback)]
        )
    bar = _progress_bar(m, progress)
    try:
        if map_chunks is None and n_jobs == 1:
            chunk = make_chunks(points, references, index, scale, 1, normals)[0]
            return solve_chunk(spec, chunk, progress=bar.update if bar else None, **kwargs)
        # Several chunks per worker keep the pool busy when chunks differ in cost.
        n_chunks = max(1, n_jobs) * 4 if map_chunks is None else max(1, min(m, 64))
        chunks = make_chunks(points, references, index, scale, n_chunks, normals)
        from mmcsa_sym import capture

        # count_warnings: only while the driver counts them (the command line does).
        shipped = {**kwargs, "count_warnings": True} if capture.active() else kwargs
        args = [(spec, ch, shipped) for ch in chunks]
        if map_chunks is None:
            map_chunks = _process_map(n_jobs)
        parts = []
        for part in map_chunks(_solve_chunk_star, args):
            capture.merge(getattr(part, "warnings", None))
            parts.append(part)
            if bar:
                bar.update(len(part.success))
        return LocalSolutions.concatenate(parts)
    finally:
        if bar:
            bar.close()


def _process_map(n_jobs: int) -> Callable[[Callable, Iterable], Iterable]:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    def run(fn: Callable, args: Iterable) -> Iterable:
        # spawn: CasADi and IPOPT keep native state that is not fork-safe.
        with ProcessPoolExecutor(max_workers=n_jobs, mp_context=mp.get_context("spawn")) as pool:
            yield from pool.map(fn, args)

    return run


def _progress_bar(total: int, enabled: bool):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, unit="model", desc="local solves", leave=False)
