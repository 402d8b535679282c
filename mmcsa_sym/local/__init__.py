"""The local stage: one local MMC/SA model per reference point.

Layers, each importing only those above it:

- :mod:`~mmcsa_sym.local.problem`: the contract (problem, result, :class:`Status`);
- :mod:`~mmcsa_sym.local.kernels`: code generation and the compiled-kernel cache (a leaf);
- :mod:`~mmcsa_sym.local.ipopt`, :mod:`~mmcsa_sym.local.newton`: the built-in backends;
- :mod:`~mmcsa_sym.local.registry`: backends by name;
- :mod:`~mmcsa_sym.local.stage`: the fallback chain, the chunks and the worker pool.
"""

from __future__ import annotations

from mmcsa_sym.local.problem import (
    STATUS_MESSAGES,
    SUCCESS_STATUSES,
    LocalProblem,
    ProblemResult,
    Status,
    padded_size,
)
from mmcsa_sym.local.registry import (
    backend_names,
    get_backend,
    register_backend,
    unregister_backend,
)
from mmcsa_sym.local.stage import (
    Chunk,
    LocalResult,
    LocalSolutions,
    LocalSolver,
    fallback_steps,
    make_chunks,
    map_chunks_of,
    process_map,
    solve_chunk,
    solve_local_models,
    solve_rows,
)

__all__ = [
    "STATUS_MESSAGES",
    "SUCCESS_STATUSES",
    "Chunk",
    "LocalProblem",
    "LocalResult",
    "LocalSolutions",
    "LocalSolver",
    "ProblemResult",
    "Status",
    "backend_names",
    "fallback_steps",
    "get_backend",
    "make_chunks",
    "map_chunks_of",
    "padded_size",
    "process_map",
    "register_backend",
    "solve_chunk",
    "solve_local_models",
    "solve_rows",
    "unregister_backend",
]
