"""Model specs: the TOML files that declare a local MMC/SA model.

A spec names the kind of the model (plane or space ``"curve"``, or ``"surface"``)
and an ordered list of components, one per curve or surface of the local model
(s = number of components). Each component is an explicit graph in the local
frame, ``h = g(t)`` for curves and ``h = g(u, v)`` for surfaces, given either by a
built-in family or by a custom expression. See README.md, "The model spec", and
docs/architecture.md, "How to add ...".

>>> spec = load_model("two-planes")
>>> spec.s, spec.kind, [c.family for c in spec.components]
(2, 'surface', ['plane', 'plane'])
"""

from __future__ import annotations

import cmath
import hashlib
import json
import keyword
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import sympy

from mmcsa_sym.errors import SpecError
from mmcsa_sym.expr import parse_expression

__all__ = [
    "FAMILIES",
    "Component",
    "Family",
    "ModelSpec",
    "builtin_model_names",
    "load_model",
    "parse_model",
]

KINDS = ("curve", "surface")
VARIABLES = {"curve": ("t",), "surface": ("u", "v")}


@dataclass(frozen=True)
class Family:
    """A built-in family of local graphs."""

    name: str
    kind: str
    expr: str
    params: tuple[str, ...]


FAMILIES: dict[str, Family] = {
    f.name: f
    for f in (
        Family("line", "curve", "b*t + c", ("b", "c")),
        Family("parabola", "curve", "a*t**2/2 + b*t + c", ("a", "b", "c")),
        Family("plane", "surface", "a*u + b*v + c", ("a", "b", "c")),
        Family(
            "paraboloid",
            "surface",
            "(a*u**2 + 2*b*u*v + c*v**2)/2 + d*u + e*v + f",
            ("a", "b", "c", "d", "e", "f"),
        ),
    )
}


@dataclass(frozen=True)
class Component:
    """One curve or surface of a local model.

    Attributes
    ----------
    family : str
        Built-in family name, or ``"custom"``.
    expr : str
        The graph ``g`` as text (for built-ins, the family's expression).
    params : tuple of str
        Parameter names as written in ``expr``.
    anchored : bool
        Whether this component passes through ``o_x`` with normal ``n``.
    expression : sympy.Expr
        ``expr`` parsed by the whitelist parser (real symbols).
    """

    family: str
    expr: str
    params: tuple[str, ...]
    anchored: bool
    expression: sympy.Expr = field(compare=False, repr=False)


@dataclass(frozen=True)
class ModelSpec:
    """A validated, immutable local model.

    Attributes
    ----------
    name : str
    kind : {"curve", "surface"}
    components : tuple of Component
        In declaration order; exactly one is anchored.
    description : str
    source : str
        The file the spec came from (for messages).
    """

    name: str
    kind: str
    components: tuple[Component, ...]
    description: str = ""
    source: str = field(default="<memory>", compare=False)

    @property
    def s(self) -> int:
        """Number of curves/surfaces in the local model."""
        return len(self.components)

    @property
    def variables(self) -> tuple[str, ...]:
        """Local tangent coordinates: ``("t",)`` or ``("u", "v")``."""
        return VARIABLES[self.kind]

    @property
    def local_dim(self) -> int:
        """Dimension of the local model's own frame: 2 for curves, 3 for surfaces."""
        return len(self.variables) + 1

    @property
    def point_dims(self) -> tuple[int, ...]:
        """Accepted dimensions of input points (space curves are projected, Sect. 4)."""
        return (2, 3) if self.kind == "curve" else (3,)

    @property
    def anchor(self) -> int:
        """Index of the anchored component."""
        return next(i for i, c in enumerate(self.components) if c.anchored)

    def canonical(self) -> dict[str, Any]:
        """A JSON-able description of everything that defines the model's maths."""
        return {
            "kind": self.kind,
            "components": [
                {"expr": c.expr, "params": list(c.params), "anchored": c.anchored}
                for c in self.components
            ],
        }

    @property
    def digest(self) -> str:
        """SHA-256 of :meth:`canonical`; the key of generated-solver caches."""
        text = json.dumps(self.canonical(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()


_TOP_KEYS = {"name", "kind", "description", "component"}
_COMPONENT_KEYS = {"family", "expr", "params", "anchored"}


def _models_dir() -> Path:
    """Folder of the built-in specs, inside the wheel or in a source checkout."""
    packaged = resources.files("mmcsa_sym") / "models"
    if packaged.is_dir():
        return Path(str(packaged))
    return Path(__file__).resolve().parent.parent / "models"


def builtin_model_names() -> list[str]:
    """Names of the built-in specs, sorted."""
    return sorted(p.stem for p in _models_dir().glob("*.toml"))


def load_model(name_or_path: str | Path | ModelSpec) -> ModelSpec:
    """Load and validate a model spec.

    Parameters
    ----------
    name_or_path : str or path-like or ModelSpec
        A built-in name (see :func:`builtin_model_names`), or the path of a
        TOML file. A ``ModelSpec`` is returned unchanged.

    Returns
    -------
    ModelSpec

    Raises
    ------
    SpecError
        With a one-line message naming the file and the key at fault.
    """
    if isinstance(name_or_path, ModelSpec):
        return name_or_path
    if not isinstance(name_or_path, str | Path):
        raise SpecError(f"model: expected a name or a path, got {type(name_or_path).__name__}")
    text = str(name_or_path)
    path = Path(text)
    builtin = _models_dir() / f"{text}.toml"
    if path.suffix != ".toml" and "/" not in text and builtin.is_file():
        path = builtin
    elif not path.is_file():
        if path.suffix == ".toml" or "/" in text or path.exists():
            what = "is a directory" if path.is_dir() else "no such file"
            raise SpecError(f"{text}: {what}")
        names = ", ".join(builtin_model_names())
        raise SpecError(f"model '{text}': not a built-in model (built-in: {names}) nor a file")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise SpecError(f"{path}: cannot read: {exc.strerror or exc}") from None
    key = (str(path), raw)
    if key in _PARSED:
        return _PARSED[key]
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise SpecError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{path}: not valid TOML: {exc}") from None
    spec = parse_model(data, source=str(path), default_name=path.stem)
    if len(_PARSED) >= 256:
        _PARSED.clear()
    _PARSED[key] = spec
    return spec


#: Specs parsed in this process, by file and content: parsing the SymPy expressions takes
#: milliseconds, and the local stage loads its model for every chunk.
_PARSED: dict[tuple[str, bytes], ModelSpec] = {}


def parse_model(
    data: dict[str, Any], *, source: str = "<memory>", default_name: str = "model"
) -> ModelSpec:
    """Validate a spec already read into a dictionary (the TOML document).

    Parameters
    ----------
    data : dict
        The TOML document.
    source : str
        Where it came from, used as the prefix of every error message.
    default_name : str
        Name used when the document has no ``name`` key.
    """
    if not isinstance(data, dict):
        raise SpecError(f"{source}: the spec must be a TOML table")
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise SpecError(
            f"{source}: unknown key '{unknown[0]}' (allowed: {', '.join(sorted(_TOP_KEYS))})"
        )
    name = data.get("name", default_name)
    if not isinstance(name, str) or not name.strip():
        raise SpecError(f"{source}: key 'name' must be a non-empty string")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise SpecError(f"{source}: key 'description' must be a string")
    if "kind" not in data:
        raise SpecError(f"{source}: missing key 'kind' (one of: {', '.join(KINDS)})")
    kind = data["kind"]
    if kind not in KINDS:
        raise SpecError(f"{source}: key 'kind' must be one of {', '.join(KINDS)}, got {kind!r}")
    raw_components = data.get("component")
    if raw_components is None:
        raise SpecError(f"{source}: no [[component]] table: a model needs at least one component")
    if not isinstance(raw_components, list) or not all(isinstance(c, dict) for c in raw_components):
        raise SpecError(f"{source}: key 'component' must be an array of tables ([[component]])")
    if not raw_components:
        raise SpecError(f"{source}: zero components: a model needs at least one [[component]]")
    components = tuple(_parse_component(c, i, kind, source) for i, c in enumerate(raw_components))
    anchored = [i for i, c in enumerate(components) if c.anchored]
    if len(anchored) != 1:
        where = ", ".join(f"component[{i}]" for i in anchored) or "none"
        raise SpecError(
            f"{source}: exactly one component must be anchored (it carries o_x), found {where}"
        )
    return ModelSpec(
        name=name, kind=kind, components=components, description=description, source=source
    )


def _parse_component(raw: dict[str, Any], index: int, kind: str, source: str) -> Component:
    where = f"{source}: component[{index}]"
    unknown = sorted(set(raw) - _COMPONENT_KEYS)
    if unknown:
        raise SpecError(
            f"{where}: unknown key '{unknown[0]}' (allowed: {', '.join(sorted(_COMPONENT_KEYS))})"
        )
    anchored = raw.get("anchored", index == 0)
    if not isinstance(anchored, bool):
        raise SpecError(f"{where}.anchored: must be true or false")
    family = raw.get("family", "custom" if "expr" in raw else None)
    if family is None:
        raise SpecError(f"{where}: needs 'family' ({', '.join(FAMILIES)}) or 'expr' and 'params'")
    if not isinstance(family, str):
        raise SpecError(f"{where}.family: must be a string")
    if family != "custom":
        if family not in FAMILIES:
            allowed = ", ".join(f.name for f in FAMILIES.values() if f.kind == kind)
            raise SpecError(
                f"{where}.family: unknown family '{family}' (for a {kind}: {allowed}, "
                "or give 'expr' and 'params')"
            )
        fam = FAMILIES[family]
        if fam.kind != kind:
            allowed = ", ".join(f.name for f in FAMILIES.values() if f.kind == kind)
            raise SpecError(
                f"{where}.family: '{family}' is a {fam.kind} family but the model is a "
                f"{kind} (use: {allowed})"
            )
        for key in ("expr", "params"):
            if key in raw:
                raise SpecError(f"{where}.{key}: not allowed with the built-in family '{family}'")
        expr, params = fam.expr, fam.params
    else:
        expr, params = raw.get("expr"), raw.get("params")
        if not isinstance(expr, str):
            raise SpecError(f"{where}.expr: missing or not a string")
        if params is None:
            raise SpecError(f"{where}.params: missing (list the parameter names used in expr)")
        if not isinstance(params, list) or not all(isinstance(p, str) for p in params):
            raise SpecError(f"{where}.params: must be a list of strings")
        params = tuple(params)
        variables = VARIABLES[kind]
        for p in params:
            if not p.isidentifier() or keyword.iskeyword(p) or p.startswith("_"):
                raise SpecError(f"{where}.params: '{p}' is not a valid parameter name")
            if p in variables:
                raise SpecError(
                    f"{where}.params: '{p}' is a coordinate of a {kind}, not a parameter"
                )
        duplicated = sorted({p for p in params if params.count(p) > 1})
        if duplicated:
            raise SpecError(f"{where}.params: '{duplicated[0]}' is declared twice")
    expression = parse_expression(expr, VARIABLES[kind], params, where=f"{where}.expr")
    used = {s.name for s in expression.free_symbols}
    extra = [p for p in params if p not in used]
    if extra:
        raise SpecError(f"{where}.params: parameter '{extra[0]}' is declared but not used in expr")
    _check_at_anchor(expression, VARIABLES[kind], tuple(params), f"{where}.expr")
    return Component(
        family=family, expr=expr, params=tuple(params), anchored=anchored, expression=expression
    )


# Parameter values for the check at the anchor point: generic (no small integer, no value
# that cancels a usual singularity), so that a finite value there holds for almost every value.
def _generic_value(k: int) -> sympy.Float:
    return sympy.Float(0.6180339887498949 + 0.1414213562373095 * (k + 1))


def _finite(value: sympy.Expr) -> bool:
    try:
        z = complex(value.evalf())
    except (TypeError, ValueError, ZeroDivisionError, OverflowError):
        return False
    return cmath.isfinite(z)


def _check_at_anchor(
    expression: sympy.Expr, variables: tuple[str, ...], params: tuple[str, ...], where: str
) -> None:
    """The graph, its gradient and its Hessian must be finite at the anchor point (0).

    The local model evaluates every component and its first and second derivatives
    (in the coordinates and the parameters) around t = 0 (u = v = 0): a graph that
    is singular there fails in the middle of a fit, so it is refused at load time.
    """
    coords = [sympy.Symbol(c, real=True) for c in variables]
    syms = [sympy.Symbol(p, real=True) for p in params]
    at = {c: sympy.Integer(0) for c in coords}
    at.update({p: _generic_value(k) for k, p in enumerate(syms)})
    point = " = ".join(variables) + " = 0"
    if not _finite(expression.xreplace(at)):
        raise SpecError(f"{where}: singular at {point} (the anchor point)")
    variables_all = coords + syms
    for i, a in enumerate(variables_all):
        da = sympy.diff(expression, a)
        if not _finite(da.xreplace(at)):
            raise SpecError(
                f"{where}: not differentiable at {point} (the anchor point): d/d{a} is not finite"
            )
        for b in variables_all[i:]:
            if not _finite(sympy.diff(da, b).xreplace(at)):
                raise SpecError(
                    f"{where}: not twice differentiable at {point} (the anchor point): "
                    f"d2/d{a}d{b} is not finite"
                )
