"""The parameters of :class:`~mmcsa_sym.estimator.MMCSA`: one table for the API and the CLI.

:data:`PARAMETERS` is the single source of every parameter: its name, default,
constraints (scikit-learn's ``_parameter_constraints`` style), help text and
command-line flag. The estimator's ``__init__`` signature, its validation in
``fit``, ``get_params``/``set_params``, its repr and the options of
``mmcsa-sym fit`` and ``mmcsa-sym demo`` are all derived from it, so adding a
parameter is one row here plus its use in ``fit``.

A constraint is one of: an :class:`Interval`, a :class:`StrOptions`, ``None``
(the value None), ``"boolean"``, ``callable``, ``dict`` or a type (``str``,
:class:`os.PathLike`, :class:`~mmcsa_sym.spec.ModelSpec`). A value is valid if
it satisfies any constraint of its parameter.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mmcsa_sym.errors import InputError

__all__ = [
    "PARAMETERS",
    "PARAMS",
    "Backends",
    "Interval",
    "Param",
    "StrOptions",
    "add_cli_options",
    "cli_value",
    "defaults",
    "describe",
    "validate_params",
]


@dataclass(frozen=True)
class Interval:
    """Numbers of ``kind`` ("integer" or "real") from ``left`` to ``right`` (None: unbounded)."""

    kind: str
    left: float | None
    right: float | None
    closed: str = "left"  # "left", "right", "both" or "neither"

    def __contains__(self, value: object) -> bool:
        if isinstance(value, bool | np.bool_):
            return False
        if self.kind == "integer":
            if not isinstance(value, int | np.integer):
                return False
        elif not isinstance(value, int | float | np.integer | np.floating) or math.isnan(value):
            return False
        lo_ok = (
            self.left is None
            or value > self.left
            or (self.closed in ("left", "both") and value == self.left)
        )
        hi_ok = (
            self.right is None
            or value < self.right
            or (self.closed in ("right", "both") and value == self.right)
        )
        return bool(lo_ok and hi_ok) and not (self.kind == "real" and math.isinf(value))

    def __str__(self) -> str:
        what = "an integer" if self.kind == "integer" else "a number"
        parts = []
        if self.left is not None:
            op = ">=" if self.closed in ("left", "both") else ">"
            parts.append(f"{op} {self.left:g}")
        if self.right is not None:
            op = "<=" if self.closed in ("right", "both") else "<"
            parts.append(f"{op} {self.right:g}")
        return f"{what} {' and '.join(parts)}" if parts else what


@dataclass(frozen=True)
class StrOptions:
    """One of a fixed set of strings."""

    options: tuple[str, ...]

    def __contains__(self, value: object) -> bool:
        return isinstance(value, str) and value in self.options

    def __str__(self) -> str:
        return "one of " + ", ".join(repr(o) for o in self.options)


class Backends(StrOptions):
    """The names of the local-solver backends, read from :mod:`mmcsa_sym.local.registry`.

    Read when checked, so that a backend registered at run time is accepted.
    """

    def __init__(self) -> None:  # no fixed options
        pass

    @property
    def options(self) -> tuple[str, ...]:  # type: ignore[override]
        from mmcsa_sym.local.registry import backend_names

        return tuple(backend_names())


@dataclass(frozen=True)
class Param:
    """One parameter of the estimator.

    Attributes
    ----------
    name : str
        Keyword of ``MMCSA(...)``.
    default : object
        Default value (immutable: None stands for an empty dict).
    constraints : tuple
        Accepted values, see the module docstring.
    help : str
        One line for ``--help`` and the estimator's docstring.
    flags : tuple of str
        Command-line spellings; the first names the option in errors. Empty for
        a parameter the command line cannot express.
    metavar : str, optional
        Placeholder of the value in ``--help``.
    """

    name: str
    default: Any
    constraints: tuple
    help: str
    flags: tuple[str, ...] = field(default=())
    metavar: str | None = None

    @property
    def flag(self) -> str | None:
        return self.flags[0] if self.flags else None


def _flag(name: str) -> tuple[str, ...]:
    return ("--" + name.replace("_", "-"),)


_POSITIVE = Interval("real", 0, None, "neither")

# Every parameter of MMCSA, in the order of its signature. The string options
# mirror the registries they select from (neighbourhoods.WEIGHTS,
# initial.INIT_SCHEMES, the solver backends); tests/test_params.py checks that
# they agree.
PARAMETERS: tuple[Param, ...] = (
    Param(
        "model",
        "two-planes",
        (str, os.PathLike, "ModelSpec"),
        "built-in model name, TOML spec path, or 'auto' (chosen per reference point)",
        _flag("model"),
        "NAME|PATH",
    ),
    Param(
        "radius_factor",
        2.5,
        (_POSITIVE,),
        "neighbourhood radius over the local wall thickness (Sect. 4)",
        _flag("radius_factor"),
    ),
    Param(
        "radius",
        None,
        (_POSITIVE, StrOptions(("adaptive",)), None),
        "neighbourhood radius in world units, or 'adaptive': chosen per reference point as the "
        "least estimated mean squared error over 0.25-4 times the radius_factor radius "
        "(default: radius_factor times the thickness)",
        _flag("radius"),
        "R|adaptive",
    ),
    Param(
        "weight",
        "gauss",
        (StrOptions(("gauss", "inverse-square")),),
        "weights of the objective: eq. (4), or the paper's 1/|P - X|^2 fallback",
        _flag("weight"),
    ),
    Param(
        "solver",
        "batch",
        (Backends(), callable),
        "local solver backend: batched Newton with IPOPT fallback (batch, also called newton), "
        "IPOPT per model (ipopt), one block-diagonal IPOPT NLP per chunk (ipopt-block), or a "
        "registered backend; from Python also a backend callable",
        _flag("solver"),
    ),
    Param(
        "init",
        "cluster",
        (StrOptions(("cluster", "paper")),),
        "initial guess scheme of the local models",
        _flag("init"),
    ),
    Param(
        "refine",
        3,
        (Interval("integer", 0, None, "left"),),
        "rounds of assignment refit after each product solve (0: the paper's method)",
        _flag("refine"),
    ),
    Param(
        "max_neighbours",
        1024,
        (Interval("integer", 16, None, "left"), None),
        "largest neighbourhood of a local model (a random subsample beyond it); none: no limit",
        _flag("max_neighbours"),
    ),
    Param(
        "spacing",
        None,
        (_POSITIVE, None),
        "spacing of the automatic reference points in world units (default: from the thickness)",
        _flag("spacing"),
    ),
    Param(
        "thickness",
        None,
        (_POSITIVE, StrOptions(("global", "local")), None),
        "wall thickness in world units, or estimated once ('global', the default) "
        "or per reference point ('local')",
        _flag("thickness"),
        "T|global|local",
    ),
    Param(
        "fallback",
        True,
        ("boolean",),
        "retry a failed local model with inverse-square weights, then from the other side",
        _flag("fallback"),
    ),
    Param(
        "n_jobs",
        1,
        (Interval("integer", 1, None, "left"),),
        "worker processes for every stage (results do not depend on it)",
        ("--workers", "--jobs"),
        "N",
    ),
    Param(
        "executor",
        None,
        (StrOptions(("processes", "dask")), callable, None),
        "where the local solves run: worker processes, or dask (default: this process or "
        "--workers processes; from Python also a callable map(fn, args))",
        _flag("executor"),
    ),
    Param(
        "nlpsol_opts",
        None,
        (dict, None),
        "options passed to casadi.nlpsol (default: none; JSON on the command line, e.g. "
        "'{\"ipopt.max_iter\": 500}')",
        _flag("nlpsol_opts"),
        "JSON",
    ),
    Param(
        "fit_sheets",
        True,
        ("boolean",),
        "fit a B-spline curve or surface to every sheet",
        _flag("fit_sheets"),
    ),
    Param(
        "progress",
        False,
        ("boolean",),
        "show a progress bar over the local solves",
        _flag("progress"),
    ),
    Param(
        "selection",
        None,
        (dict, None),
        "options of model 'auto' (s_max, families, mixed, kind, score_weights, n_pool, "
        "bandwidth), JSON on the command line (default: none)",
        _flag("selection"),
        "JSON",
    ),
    Param(
        "mesh_spacing",
        None,
        (_POSITIVE, None),
        "vertex spacing of the sheet meshes in world units (default: half the median wall "
        "thickness)",
        _flag("mesh_spacing"),
    ),
    Param(
        "min_thickness",
        None,
        (_POSITIVE, None),
        "reference points whose wall is thinner than this (world units) are flagged in the "
        "summary and the figure (default: none flagged)",
        _flag("min_thickness"),
    ),
    Param(
        "mesh",
        True,
        ("boolean",),
        "build the triangle mesh (a polyline in 2-D) of every sheet; without it the sheet "
        "files hold no faces and a sheet that folds over gets no B-spline atlas",
        _flag("mesh"),
    ),
)

#: The rows of :data:`PARAMETERS` by name.
PARAMS: dict[str, Param] = {p.name: p for p in PARAMETERS}


def defaults() -> dict[str, Any]:
    """Default value of every parameter, by name."""
    return {p.name: p.default for p in PARAMETERS}


def _satisfies(value: Any, constraint: Any) -> bool:
    if constraint is None:
        return value is None
    if constraint == "boolean":
        return isinstance(value, bool | np.bool_)
    if constraint is callable:
        return callable(value)
    if constraint == "ModelSpec":
        from mmcsa_sym.spec import ModelSpec

        return isinstance(value, ModelSpec)
    if isinstance(constraint, type):
        return isinstance(value, constraint)
    return value in constraint


def _describe_one(constraint: Any) -> str:
    if constraint is None:
        return "None"
    if constraint == "boolean":
        return "a bool"
    if constraint is callable:
        return "a callable"
    if constraint == "ModelSpec":
        return "a ModelSpec"
    if constraint is dict:
        return "a dict"
    if constraint is str:
        return "a str"
    if constraint is os.PathLike:
        return "a path"
    return str(constraint)


def describe(constraints: Iterable) -> str:
    """The accepted values in words: ``"a number > 0 or None"``."""
    words = [_describe_one(c) for c in constraints]
    return words[0] if len(words) == 1 else ", ".join(words[:-1]) + " or " + words[-1]


def validate_params(params: dict[str, Any], owner: str = "MMCSA") -> None:
    """Check every value of ``params`` against its row of :data:`PARAMETERS`.

    Raises
    ------
    InputError
        With scikit-learn's wording: "The 'name' parameter of MMCSA must be ...
        Got ... instead."
    """
    for name, value in params.items():
        if name not in PARAMS:
            raise InputError(
                f"Invalid parameter {name!r} for estimator {owner}. "
                f"Valid parameters are: {sorted(PARAMS)!r}."
            )
        constraints = PARAMS[name].constraints
        if not any(_satisfies(value, c) for c in constraints):
            raise InputError(
                f"The {name!r} parameter of {owner} must be {describe(constraints)}. "
                f"Got {value!r} instead."
            )


# -- command line -----------------------------------------------------------------------------


def cli_value(param: Param) -> Callable[[str], Any]:
    """The argparse ``type`` of ``param``: text to a value that satisfies its constraints.

    "none" spells None; dicts are JSON. A text no constraint accepts is an
    ``argparse.ArgumentTypeError`` naming what would have been accepted.
    """
    constraints = [c for c in param.constraints if c is not callable]

    def parse(text: str) -> Any:
        for c in constraints:
            if c is None:
                if text.strip().lower() == "none":
                    return None
            elif isinstance(c, Interval):
                try:
                    value = int(text) if c.kind == "integer" else float(text)
                except ValueError:
                    continue
                if value in c:
                    return value
            elif isinstance(c, StrOptions):
                if text in c:
                    return text
            elif c is dict:
                try:
                    value = json.loads(text)
                except json.JSONDecodeError:
                    continue
                if isinstance(value, dict):
                    return value
            elif c in (str, os.PathLike):
                return text
        words = describe(constraints).replace("None", "none").replace("a dict", "a JSON object")
        raise argparse.ArgumentTypeError(f"expected {words}, got {text!r}")

    parse.__name__ = param.name  # argparse names the type in some messages
    return parse


def add_cli_options(
    parser: argparse.ArgumentParser,
    *,
    exclude: Iterable[str] = (),
    required: Iterable[str] = (),
) -> None:
    """Add one option per parameter to ``parser``, with the table's default and help.

    The value lands in ``args.<name>``. Booleans get ``--flag/--no-flag``.
    """
    exclude, required = set(exclude), set(required)
    for p in PARAMETERS:
        if p.name in exclude or not p.flags:
            continue
        kw: dict[str, Any] = {"dest": p.name, "help": p.help}
        if p.constraints == ("boolean",):
            kw["action"] = argparse.BooleanOptionalAction
        else:
            kw["type"] = cli_value(p)
            options = [c for c in p.constraints if isinstance(c, StrOptions)]
            if len(p.constraints) == 1 and options:
                kw.pop("type")
                kw["choices"] = list(options[0].options)
            elif p.metavar or options:
                kw["metavar"] = p.metavar or "{" + ",".join(options[0].options) + "}"
        if p.name in required:
            kw["required"] = True
        else:
            kw["default"] = p.default
            if p.default is not None:  # else the help says what None means
                kw["help"] += " (default: %(default)s)"
        parser.add_argument(*p.flags, **kw)
