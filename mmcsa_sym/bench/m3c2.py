"""The peer of the thickness map: M3C2 (Lague et al. 2013, py4dgeo) between the two sides.

M3C2 measures, at core points, the distance between two clouds along a local normal: the
difference of the mean positions of each cloud inside a cylinder of radius ``cyl_radius``
around the normal line, with a level of detection (95 % confidence) from the spread inside the
cylinders. Run between the points the fit labelled 0 and 1, at the reference points, it is a
thickness map of the same split, so the two can be compared point by point.

py4dgeo is a benchmark dependency (``pip install py4dgeo``); this module imports it lazily.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["m3c2_thickness"]


def m3c2_thickness(
    side0: np.ndarray,
    side1: np.ndarray,
    corepoints: np.ndarray,
    *,
    cyl_radius: float,
    normals: np.ndarray | None = None,
    normal_radii: tuple[float, ...] | None = None,
    max_distance: float,
) -> dict[str, Any]:
    """M3C2 distances from ``side0`` to ``side1`` at the core points.

    Parameters
    ----------
    side0, side1 : (n0, 3), (n1, 3) float
        The two epochs (here: the two sides of the wall).
    corepoints : (m, 3) float
    cyl_radius : float
        Radius of the projection cylinder.
    normals : (m, 3) float, optional
        Use these normals. Otherwise M3C2 estimates its own, multi-scale, from ``side0`` at
        ``normal_radii`` (py4dgeo orients them towards +z; a thickness is ``|distance|``).
    normal_radii : tuple of float, optional
        Scales of M3C2's own normal estimate.
    max_distance : float
        Largest distance searched along the normal.

    Returns
    -------
    dict with ``distance`` (m,), ``lodetection`` (m,) and ``normals`` (m, 3).
    """
    import py4dgeo

    py4dgeo.set_num_threads(1)
    e0 = py4dgeo.Epoch(np.ascontiguousarray(side0, dtype=float))
    e1 = py4dgeo.Epoch(np.ascontiguousarray(side1, dtype=float))
    core = np.ascontiguousarray(corepoints, dtype=float)
    kw: dict[str, Any] = {}
    if normals is not None:
        kw["corepoint_normals"] = np.ascontiguousarray(normals, dtype=float)
    else:
        kw["normal_radii"] = list(normal_radii or ())
    algo = py4dgeo.M3C2(epochs=(e0, e1), corepoints=core, cyl_radius=float(cyl_radius),
                        max_distance=float(max_distance), **kw)
    dist, unc = algo.run()
    used = np.asarray(algo.directions(), dtype=float)
    if used.shape[0] == 1:
        used = np.repeat(used, len(core), axis=0)
    return {"distance": np.asarray(dist, dtype=float),
            "lodetection": np.asarray(unc["lodetection"], dtype=float), "normals": used}
