"""STEP files of a sheet's B-spline patches, through OpenCASCADE (the ``cad`` extra).

Every :class:`~mmcsa_sym.atlas.SurfacePatch` becomes one face on a ``B_SPLINE_SURFACE``: the
height field h(a, b) of the patch written exactly as a tensor B-spline in space (same knots;
control point (i, j) = origin + ξ_i e_u + η_j e_v + c_ij n with ξ, η the Greville abscissae,
which reproduce the linear plane coordinates). The face is trimmed to the convex hull of its
chart in the plane, so a CAD program does not show the spline where it only extrapolates. Its
parameters are the patch's plane coordinates (a, b). Every
:class:`~mmcsa_sym.atlas.CurvePatch` becomes one edge on a ``B_SPLINE_CURVE`` (periodic where the
curve closes; plane curves at z = 0). Coordinates are written as they are, labelled with the
length unit given (millimetres unless told), so the numbers in the file are the input's.

The binding is the ``cadquery-ocp`` wheel (``import OCP``, version 8 or later, whose arrays live in
``OCP.collections``); it is large, so it is an optional extra:
``pip install "mmcsa_sym[cad]"``.
"""

from __future__ import annotations

import os
import tempfile
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from mmcsa_sym.errors import InputError
from mmcsa_sym.io.writers import atomic_write

__all__ = [
    "CAD_MISSING",
    "CadUnavailableError",
    "cad_available",
    "check_unit",
    "read_step_faces",
    "require_cad",
    "step_shape",
    "write_step",
]

CAD_MISSING = 'writing STEP needs the cad extra: pip install "mmcsa_sym[cad]"'

# STEP length units OpenCASCADE knows by name.
_UNITS = ("MM", "CM", "M", "KM", "INCH", "FT", "MI", "UM", "NM", "MIL", "UIN")


_QUIET = False


class CadUnavailableError(InputError):
    """The OpenCASCADE binding (the ``cad`` extra) is not installed."""


def _ocp() -> Any:
    try:
        import OCP.OCP as ocp  # the compiled module; OCP's subpackages re-export it
    except ImportError:
        raise CadUnavailableError(CAD_MISSING) from None
    global _QUIET
    if not _QUIET:
        # OpenCASCADE prints transfer statistics on stdout; keep only its failures.
        for printer in ocp.Message.Message.DefaultMessenger_s().Printers():
            printer.SetTraceLevel(ocp.Message.Message_Fail)
        _QUIET = True
    if not hasattr(ocp, "collections"):
        raise CadUnavailableError(
            "the installed OCP is too old (no OCP.collections); " + CAD_MISSING.split(": ")[1]
            + " --upgrade"
        )
    return ocp


def check_unit(unit: str) -> str:
    """The STEP length unit ``unit`` in upper case; InputError if OpenCASCADE does not know it."""
    name = str(unit).upper()
    if name not in _UNITS:
        raise InputError(f"unit: expected one of {', '.join(_UNITS)}, got {unit!r}")
    return name


def require_cad() -> None:
    """Raise :class:`CadUnavailableError` (one line: what to install) unless STEP can be written."""
    _ocp()


def cad_available() -> bool:
    """Whether STEP files can be written here."""
    try:
        _ocp()
    except CadUnavailableError:
        return False
    return True


def write_step(
    path: str | PathLike,
    patches: list,
    *,
    unit: str = "MM",
    name: str | None = None,
) -> Path:
    """Write the patches of one sheet as a STEP file (AP214), atomically.

    Parameters
    ----------
    path : path-like
        The ``.step`` file to write; it appears whole or not at all.
    patches : list of SurfacePatch or CurvePatch
        One face (or edge) each.
    unit : str
        Length unit the coordinates are in (``"MM"``, ``"M"``, ``"INCH"``, ...); the numbers are
        written unchanged.
    name : str, optional
        Product name in the file header (default: the file's stem).

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    CadUnavailableError
        The ``cad`` extra is not installed (one line saying what to install).
    InputError
        No patches, an unknown unit, or a patch OpenCASCADE rejects.
    """
    path = Path(path)
    unit = check_unit(unit)
    if not patches:
        raise InputError(f"{path}: no patches to write")
    ocp = _ocp()
    shape = step_shape(patches)
    writer = ocp.STEPControl.STEPControl_Writer()  # registers the STEP settings below
    static = ocp.Interface.Interface_Static
    # Same unit on both sides of the conversion: the coordinates are written as they are.
    for key, value in (("xstep.cascade.unit", unit), ("write.step.unit", unit),
                       ("write.step.schema", "AP214IS"),
                       ("write.step.product.name", name or path.stem)):
        static.SetCVal_s(key, value)
    if writer.Transfer(shape, ocp.STEPControl.STEPControl_AsIs) != \
            ocp.IFSelect.IFSelect_RetDone:
        raise InputError(f"{path}: OpenCASCADE could not convert the patches to STEP")
    # OpenCASCADE writes to a file name, so write next to the target and copy through
    # atomic_write, which does the fsync-and-rename like every other writer.
    with tempfile.TemporaryDirectory(prefix=".step.", dir=path.parent if path.parent.is_dir()
                                     else None) as tmp:
        scratch = os.path.join(tmp, "out.step")
        if writer.Write(scratch) != ocp.IFSelect.IFSelect_RetDone:
            raise InputError(f"{path}: OpenCASCADE could not write the STEP file")
        data = Path(scratch).read_bytes()
    with atomic_write(path, "wb") as fh:
        fh.write(data)
    return path


def step_shape(patches: list) -> Any:
    """A ``TopoDS_Compound`` with one face per surface patch and one edge per curve patch."""
    ocp = _ocp()
    builder = ocp.BRep.BRep_Builder()
    compound = ocp.TopoDS.TopoDS_Compound()
    builder.MakeCompound(compound)
    for k, patch in enumerate(patches):
        if getattr(patch, "kind", None) == "surface":
            builder.Add(compound, _face(ocp, patch, k))
        elif getattr(patch, "kind", None) == "curve":
            builder.Add(compound, _edge(ocp, patch, k))
        else:
            raise InputError(f"patch {k}: expected a SurfacePatch or CurvePatch, got "
                             f"{type(patch).__name__}")
    return compound


def surface_poles(patch) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray], tuple[int, int]]:
    """Control points (nu, nv, 3), knot vectors and degrees of a patch as a B-spline in space."""
    s = patch.surface
    (tx, ty), (kx, ky) = s.spline.t, s.spline.k
    c = np.asarray(s.spline.c)
    gx = np.array([tx[i + 1:i + kx + 1].mean() for i in range(len(tx) - kx - 1)])
    gy = np.array([ty[j + 1:j + ky + 1].mean() for j in range(len(ty) - ky - 1)])
    f = s.frame
    poles = (s.origin + gx[:, None, None] * f[0] + gy[None, :, None] * f[1]
             + c[..., None] * f[2])
    return poles, (tx, ty), (kx, ky)


def _knots(ocp: Any, t: np.ndarray) -> tuple[Any, Any]:
    values, mults = np.unique(t, return_counts=True)
    kn = ocp.collections.Array1_double(1, len(values))
    mu = ocp.collections.Array1_int(1, len(values))
    for i, (v, m) in enumerate(zip(values, mults, strict=True)):
        kn.SetValue(i + 1, float(v))
        mu.SetValue(i + 1, int(m))
    return kn, mu


def _face(ocp: Any, patch, k: int) -> Any:
    poles, (tx, ty), (kx, ky) = surface_poles(patch)
    nu, nv = poles.shape[:2]
    arr = ocp.collections.Array2_gp_Pnt(1, nu, 1, nv)
    for i in range(nu):
        for j in range(nv):
            arr.SetValue(i + 1, j + 1, ocp.gp.gp_Pnt(*map(float, poles[i, j])))
    (ku, mu), (kv, mv) = _knots(ocp, tx), _knots(ocp, ty)
    surface = ocp.Geom.Geom_BSplineSurface(arr, ku, kv, mu, mv, int(kx), int(ky))
    loop = _trim_loop(patch)
    pts = ocp.collections.Array1_gp_Pnt2d(1, len(loop))
    for i, (a, b) in enumerate(loop):
        pts.SetValue(i + 1, ocp.gp.gp_Pnt2d(float(a), float(b)))
    # The boundary: one closed degree-1 B-spline in the parameter plane (chord-length knots).
    chord = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(loop, axis=0), axis=1))]
    kn, mu = _knots(ocp, np.r_[chord[0], chord, chord[-1]])
    edge2d = ocp.Geom2d.Geom2d_BSplineCurve(pts, kn, mu, 1)
    make_edge = ocp.BRepBuilderAPI.BRepBuilderAPI_MakeEdge(edge2d, surface)
    if not make_edge.IsDone():
        raise InputError(f"patch {k}: OpenCASCADE rejected the boundary of the face")
    wire = ocp.BRepBuilderAPI.BRepBuilderAPI_MakeWire(make_edge.Edge()).Wire()
    make_face = ocp.BRepBuilderAPI.BRepBuilderAPI_MakeFace(surface, wire, True)
    if not make_face.IsDone():
        raise InputError(f"patch {k}: OpenCASCADE rejected the face")
    face = make_face.Face()
    ocp.BRepLib.BRepLib.BuildCurves3d_s(face)
    return face


def _trim_loop(patch) -> np.ndarray:
    """Closed counter-clockwise polygon (n + 1, 2) in plane coordinates around the chart."""
    s = patch.surface
    b = s.bounds
    g = s.support.shape[0]
    a_, b_ = np.meshgrid(np.linspace(b[0], b[1], g), np.linspace(b[2], b[3], g), indexing="ij")
    nodes = np.c_[a_.ravel(), b_.ravel()][s.support.ravel()]
    try:
        hull = ConvexHull(nodes)
        loop = nodes[hull.vertices]  # counter-clockwise in 2-D
    except (QhullError, ValueError):
        loop = np.array([[b[0], b[2]], [b[1], b[2]], [b[1], b[3]], [b[0], b[3]]])
    return np.vstack([loop, loop[:1]])


def _edge(ocp: Any, patch, k: int) -> Any:
    spl = patch.curve.spline
    t, c, deg = np.asarray(spl.t), np.asarray(spl.c), int(spl.k)
    if c.shape[1] == 2:
        c = np.c_[c, np.zeros(len(c))]
    if patch.closed:
        # SciPy's periodic spline repeats its first deg coefficients at the end and carries deg
        # knots on either side of [t[deg], t[n]]; OpenCASCADE wants one period of each.
        n = len(c)
        knots = t[deg:n + 1]
        c = c[: n - deg]
        kn, mu = _knots(ocp, knots)
        mu.SetValue(1, 1)
        mu.SetValue(mu.Length(), 1)
    else:
        kn, mu = _knots(ocp, t)
    arr = ocp.collections.Array1_gp_Pnt(1, len(c))
    for i, p in enumerate(c):
        arr.SetValue(i + 1, ocp.gp.gp_Pnt(*map(float, p)))
    curve = ocp.Geom.Geom_BSplineCurve(arr, kn, mu, deg, bool(patch.closed))
    make = ocp.BRepBuilderAPI.BRepBuilderAPI_MakeEdge(curve)
    if not make.IsDone():
        raise InputError(f"patch {k}: OpenCASCADE rejected the curve")
    return make.Edge()


def read_step_faces(path: str | PathLike, *, unit: str = "MM") -> tuple[list, list]:
    """Read a STEP file back: its faces' surfaces and its edges' curves (OpenCASCADE handles).

    Coordinates are converted to ``unit`` (give the unit the file was written in to get the
    numbers back unchanged).

    Returns
    -------
    surfaces : list
        ``(surface, is_bspline)`` per face, surface a ``Geom_Surface`` handle.
    curves : list
        ``(curve, is_bspline)`` per edge that lies on no face.
    """
    ocp = _ocp()
    unit = check_unit(unit)
    reader = ocp.STEPControl.STEPControl_Reader()
    ocp.Interface.Interface_Static.SetCVal_s("xstep.cascade.unit", unit)
    if reader.ReadFile(str(path)) != ocp.IFSelect.IFSelect_RetDone:
        raise InputError(f"{path}: not a readable STEP file")
    reader.TransferRoots()
    shape = reader.OneShape()
    top, tool = ocp.TopAbs, ocp.BRep.BRep_Tool
    surfaces = []
    exp = ocp.TopExp.TopExp_Explorer(shape, top.TopAbs_FACE)
    while exp.More():
        face = ocp.TopoDS.TopoDS.Face(exp.Current())
        surf = tool.Surface_s(face)
        kind = ocp.GeomAdaptor.GeomAdaptor_Surface(surf).GetType()
        surfaces.append((surf, kind == ocp.GeomAbs.GeomAbs_BSplineSurface))
        exp.Next()
    curves = []
    exp = ocp.TopExp.TopExp_Explorer(shape, top.TopAbs_EDGE, top.TopAbs_FACE)
    while exp.More():
        edge = ocp.TopoDS.TopoDS.Edge(exp.Current())
        curve = tool.Curve_s(edge, 0.0, 0.0)
        kind = ocp.GeomAdaptor.GeomAdaptor_Curve(curve).GetType()
        curves.append((curve, kind == ocp.GeomAbs.GeomAbs_BSplineCurve))
        exp.Next()
    return surfaces, curves
