"""Local solver backends by name.

A backend is a callable ``backend(problem: LocalProblem) -> ProblemResult``
(see :mod:`mmcsa_sym.local.problem`). ``solver=`` accepts a registered name
or such a callable, as :func:`scipy.optimize.minimize` accepts a callable
``method``. A new backend is one module with that function plus one line in
:data:`_BUILTIN` (or a call of :func:`register_backend` from user code).

Worker processes are spawned and do not see names registered at run time in
the parent: pass the callable itself (a module-level function) to use a
custom backend with ``n_jobs > 1``.
"""

from __future__ import annotations

from collections.abc import Callable

from mmcsa_sym.local.ipopt import ipopt_backend
from mmcsa_sym.local.ipopt_block import ipopt_block_backend
from mmcsa_sym.local.newton import newton_backend
from mmcsa_sym.local.problem import LocalProblem, ProblemResult

__all__ = [
    "ALIASES",
    "REFERENCE",
    "Backend",
    "backend_names",
    "get_backend",
    "register_backend",
    "unregister_backend",
]

Backend = Callable[[LocalProblem], ProblemResult]

#: The backend that solves whatever another backend defers.
REFERENCE = "ipopt"

_BUILTIN: dict[str, Backend] = {
    "ipopt": ipopt_backend,
    "ipopt-block": ipopt_block_backend,
    "newton": newton_backend,
}
#: Other names of built-in backends ("batch" was the Newton backend's first name).
ALIASES = {"batch": "newton"}

_BACKENDS: dict[str, Backend] = dict(_BUILTIN)


def register_backend(name: str, backend: Backend, *, replace: bool = False) -> None:
    """Make ``backend`` available as ``solver=name``.

    Raises
    ------
    ValueError
        If ``name`` is taken (a built-in name or alias, or registered before
        without ``replace=True``), or ``backend`` is not callable.
    """
    if not callable(backend):
        raise ValueError(f"solver {name!r}: a backend must be callable, got {backend!r}")
    if name in _BUILTIN or name in ALIASES or (name in _BACKENDS and not replace):
        raise ValueError(f"solver {name!r} is already registered")
    _BACKENDS[name] = backend


def unregister_backend(name: str) -> None:
    """Remove a backend registered by :func:`register_backend`."""
    if name in _BUILTIN:
        raise ValueError(f"solver {name!r} is built in")
    _BACKENDS.pop(name, None)


def backend_names() -> list[str]:
    """Registered names and aliases, sorted."""
    return sorted({*_BACKENDS, *ALIASES})


def get_backend(solver: str | Backend) -> tuple[str, Backend]:
    """``(name, backend)`` of a registered name, an alias or a callable.

    Raises
    ------
    ValueError
        For an unknown name.
    """
    if callable(solver):
        return getattr(solver, "__name__", repr(solver)), solver
    name = ALIASES.get(solver, solver)
    if name not in _BACKENDS:
        raise ValueError(f"solver: unknown solver {solver!r} (one of {', '.join(backend_names())})")
    return name, _BACKENDS[name]
