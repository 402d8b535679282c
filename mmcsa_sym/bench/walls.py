"""Thin walls of any shape with exact sides and exact thickness, for the surface tests.

Every generator returns a :class:`Wall`: the mixed, shuffled points, their true side, and the
exact geometry of both sides (distance to each side, the true thickness at any point of the
wall), so that a mesh, a target point or a thickness map can be scored.

Shapes: a sphere shell (closed, χ = 2), a tube open at both ends (χ = 0, two boundary loops),
a bent sheet (two flanges joined by a 90° bend), a deep bowl whose wall goes past the
equator so that it folds over any plane (inner and outer spheres off-centre, so the wall thins
from the bottom to the rim), and a flat wall whose thickness grows linearly from d to 2d.
Sheet 0 is always the inner (concave) side, or the lower one for flat walls. Noise is isotropic
Gaussian; ``density`` gives the ratio of points on sheet 0 to sheet 1 (scans rarely see both
sides equally).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["Wall", "bent_sheet", "bowl", "linear_wall", "sphere_shell", "tube"]

Array = np.ndarray


@dataclass(frozen=True, eq=False)
class Wall:
    """A generated mixed cloud and its exact geometry.

    Attributes
    ----------
    name : str
    points : (n, 3) float
    side : (n,) int
        True sheet of every point (0 inner / lower).
    thickness : float
        Nominal wall thickness d.
    noise : float
        Noise standard deviation.
    params : dict
    """

    name: str
    points: Array
    side: Array
    thickness: float
    noise: float
    params: dict[str, Any]
    _distance: Callable[[Array, int], Array] = field(repr=False)
    _thickness_at: Callable[[Array], Array] = field(repr=False)
    _sample: Callable[[int, int, np.random.Generator], Array] = field(repr=False)
    _side: Callable[[Array], Array] = field(repr=False)

    def distance(self, points: Array, sheet: int) -> Array:
        """(q,) unsigned distance of every point to true sheet ``sheet``."""
        return self._distance(np.asarray(points, dtype=float), int(sheet))

    def true_thickness(self, points: Array) -> Array:
        """(q,) the wall's true thickness at the points (measured along the wall's normal)."""
        return self._thickness_at(np.asarray(points, dtype=float))

    def side_of(self, points: Array) -> Array:
        """(q,) int: the side of the middle surface every point lies on (0 inner / lower),
        with the wall continued beyond its sampled part (so a mesh that overhangs the border of
        the data is still on its side)."""
        return self._side(np.asarray(points, dtype=float)).astype(int)

    def below_rim(self, points: Array, margin: float) -> Array:
        """Bowl only: (q,) bool, the points more than ``margin`` (a length along the inner
        sphere) below the rim."""
        u = points / np.linalg.norm(points, axis=1, keepdims=True)
        polar = np.degrees(np.arccos(np.clip(-u[:, 2], -1, 1)))
        return polar < self.params["rim_deg"] - np.degrees(margin / self.params["radius"])

    def sample_side(self, sheet: int, n: int, seed: int = 0) -> Array:
        """(n, 3) noise-free points spread evenly (by area) over the sampled part of a side."""
        return self._sample(int(sheet), int(n), np.random.default_rng(seed))


def _mix(rng, sides: list[Array], noise: float) -> tuple[Array, Array]:
    pts = np.concatenate(sides)
    side = np.concatenate([np.full(len(p), j) for j, p in enumerate(sides)])
    pts = pts + rng.normal(0.0, noise, pts.shape)
    perm = rng.permutation(len(pts))
    return pts[perm], side[perm]


def _split(n: int, density: float) -> tuple[int, int]:
    n0 = round(n * density / (1 + density))
    return n0, n - n0


def _unit_sphere(rng, m: int, cos_max: float = 1.0) -> Array:
    """(m, 3) uniform unit vectors with z ≤ cos_max."""
    z = rng.uniform(-1.0, cos_max, m)
    ph = rng.uniform(0, 2 * np.pi, m)
    r = np.sqrt(1 - z * z)
    return np.column_stack([r * np.cos(ph), r * np.sin(ph), z])


def sphere_shell(n: int = 60000, radius: float = 0.5, d: float = 0.02, noise: float = 0.1,
                 *, density: float = 1.0, seed: int = 0) -> Wall:
    """Spheres of radius R (sheet 0, inner) and R + d, centre 0; ``noise`` in units of d."""
    rng = np.random.default_rng(seed)
    radii = (radius, radius + d)

    def sample(j, m, g):
        return radii[j] * _unit_sphere(g, m)

    n0, n1 = _split(n, density)
    pts, side = _mix(rng, [sample(0, n0, rng), sample(1, n1, rng)], noise * d)
    return Wall("sphere-shell", pts, side, d, noise * d,
                {"n": n, "radius": radius, "d": d, "noise": noise * d, "density": density,
                 "seed": seed},
                lambda p, j: np.abs(np.linalg.norm(p, axis=1) - radii[j]),
                lambda p: np.full(len(p), d), sample,
                lambda p: np.linalg.norm(p, axis=1) > radius + d / 2)


def tube(n: int = 60000, radius: float = 0.3, length: float = 1.2, d: float = 0.02,
         noise: float = 0.1, *, density: float = 1.0, seed: int = 0) -> Wall:
    """A tube open at both ends: cylinders of radius R (inner) and R + d about z, |z| ≤ L/2."""
    rng = np.random.default_rng(seed)
    radii = (radius, radius + d)

    def sample(j, m, g):
        ph = g.uniform(0, 2 * np.pi, m)
        z = g.uniform(-length / 2, length / 2, m)
        return np.column_stack([radii[j] * np.cos(ph), radii[j] * np.sin(ph), z])

    def distance(p, j):
        # Distance to the finite cylinder's side (no caps): beyond the ends, to the rim circle.
        rho = np.hypot(p[:, 0], p[:, 1])
        over = np.maximum(np.abs(p[:, 2]) - length / 2, 0.0)
        return np.hypot(rho - radii[j], over)

    n0, n1 = _split(n, density)
    pts, side = _mix(rng, [sample(0, n0, rng), sample(1, n1, rng)], noise * d)
    return Wall("tube", pts, side, d, noise * d,
                {"n": n, "radius": radius, "length": length, "d": d, "noise": noise * d,
                 "density": density, "seed": seed},
                distance, lambda p: np.full(len(p), d), sample,
                lambda p: np.hypot(p[:, 0], p[:, 1]) > radius + d / 2)


def bowl(n: int = 60000, radius: float = 0.4, d: float = 0.02, noise: float = 0.15,
         *, shift: float = 0.5, rim_deg: float = 110.0, density: float = 3.0,
         seed: int = 0) -> Wall:
    """A deep bowl whose wall folds over: sphere caps past the equator, thinning to the rim.

    The inner side is the sphere of radius R about 0; the outer is the sphere of radius
    R + d(1 + shift) about (0, 0, shift·d), so the wall is about d(1 + shift·(1 − cos θ)) thick
    at polar angle θ from the bottom: d at the bottom, d(1 + shift) at the equator, thicker
    still at the rim. Both sides end on the cone of polar angle ``rim_deg`` from the bottom about 0
    (> 90°, so the wall folds back over the equator and is no height field over any plane).
    ``density`` is the ratio of points on the inner to the outer side.
    """
    rng = np.random.default_rng(seed)
    c = (np.zeros(3), np.array([0.0, 0.0, shift * d]))
    radii = (radius, radius + d * (1 + shift))
    cos_rim = np.cos(np.radians(rim_deg))  # polar angle from −z: direction z = −cos θ

    def sample(j, m, g):
        # Uniform on the cap of sphere j below the cone through 0 at polar angle rim_deg. The
        # cone's apex is the inner centre, so the caps of both sides end on the same cone.
        out = np.zeros((0, 3))
        while len(out) < m:
            u = _unit_sphere(g, 2 * m)
            p = c[j] + radii[j] * u
            dirn = p / np.linalg.norm(p, axis=1, keepdims=True)
            keep = -dirn[:, 2] >= cos_rim
            out = np.vstack([out, p[keep]])
        return out[:m]

    def distance(p, j):
        return np.abs(np.linalg.norm(p - c[j], axis=1) - radii[j])

    def thickness_at(p):
        # Along the inner sphere's normal (radial from 0): the outer sphere's radial distance.
        u = p / np.linalg.norm(p, axis=1, keepdims=True)
        b = u @ c[1]
        r_out = b + np.sqrt(b * b - c[1] @ c[1] + radii[1] ** 2)
        return r_out - radii[0]

    n0, n1 = _split(n, density)
    pts, side = _mix(rng, [sample(0, n0, rng), sample(1, n1, rng)], noise * d)
    return Wall("bowl", pts, side, d, noise * d,
                {"n": n, "radius": radius, "d": d, "shift": shift, "rim_deg": rim_deg,
                 "noise": noise * d, "density": density, "seed": seed},
                distance, thickness_at, sample,
                lambda p: distance(p, 1) < distance(p, 0))


def bent_sheet(n: int = 30000, bend_radius: float = 0.1, flange: float = 0.4, width: float = 0.5,
               d: float = 0.02, noise: float = 0.15, *, density: float = 3.0,
               seed: int = 0) -> Wall:
    """A sheet bent by 90°: a flange along −x, a quarter-circle bend, a flange up along +z.

    The middle profile in the xz-plane is z = 0 (x ≤ 0), the arc of radius R_b about
    (0, R_b), then x = R_b (z ≥ R_b); it is extruded along y (|y| ≤ width/2). Sheet j lies at
    the offset e_j = ∓d/2 away from the bend's centre, so sheet 0 is the inner (concave) side.
    """
    rng = np.random.default_rng(seed)
    Rb = bend_radius
    e = (-d / 2, d / 2)
    ctr = np.array([0.0, Rb])

    def sample(j, m, g):
        r = Rb + e[j]
        lengths = np.array([flange, np.pi / 2 * r, flange])
        s = g.uniform(0, lengths.sum(), m)
        xz = np.zeros((m, 2))
        a = s < lengths[0]
        xz[a] = np.column_stack([-flange + s[a], np.full(a.sum(), -e[j])])
        b = (s >= lengths[0]) & (s < lengths[0] + lengths[1])
        th = (s[b] - lengths[0]) / r
        xz[b] = ctr + r * np.column_stack([np.sin(th), -np.cos(th)])
        c = s >= lengths[0] + lengths[1]
        xz[c] = np.column_stack([np.full(c.sum(), r), Rb + s[c] - lengths[0] - lengths[1]])
        y = g.uniform(-width / 2, width / 2, m)
        return np.column_stack([xz[:, 0], y, xz[:, 1]])

    def profile(p, j):
        x, z = p[:, 0], p[:, 2]
        r = Rb + e[j]
        d1 = np.where(x <= 0, np.abs(z + e[j]), np.hypot(x, z + e[j]))
        d2 = np.where(z >= Rb, np.abs(x - r), np.hypot(x - r, z - Rb))
        vx, vz = x - ctr[0], z - ctr[1]
        d3 = np.where((vx >= 0) & (vz <= 0), np.abs(np.hypot(vx, vz) - r), np.inf)
        return np.minimum(np.minimum(d1, d2), d3)

    def distance(p, j):
        return np.hypot(profile(p, j), np.maximum(np.abs(p[:, 1]) - width / 2, 0.0))

    n0, n1 = _split(n, density)
    pts, side = _mix(rng, [sample(0, n0, rng), sample(1, n1, rng)], noise * d)
    return Wall("bent-sheet", pts, side, d, noise * d,
                {"n": n, "bend_radius": Rb, "flange": flange, "width": width, "d": d,
                 "noise": noise * d, "density": density, "seed": seed},
                distance, lambda p: np.full(len(p), d), sample,
                lambda p: profile(p, 1) < profile(p, 0))


def linear_wall(n: int = 40000, size: float = 1.0, d: float = 0.02, noise: float = 0.1,
                *, density: float = 1.0, seed: int = 0) -> Wall:
    """A flat wall whose thickness grows linearly from d (x = −size/2) to 2d (x = +size/2).

    Sheet 0 is z = 0; sheet 1 is the plane z = d (1.5 + x/size), tilted by d/size.
    """
    rng = np.random.default_rng(seed)
    slope = d / size

    def top(x):
        return d * 1.5 + slope * x

    def sample(j, m, g):
        xy = g.uniform(-size / 2, size / 2, (m, 2))
        z = np.zeros(m) if j == 0 else top(xy[:, 0])
        return np.column_stack([xy, z])

    nrm = np.hypot(1.0, slope)

    def distance(p, j):
        if j == 0:
            return np.abs(p[:, 2])
        return np.abs(p[:, 2] - top(p[:, 0])) / nrm

    n0, n1 = _split(n, density)
    pts, side = _mix(rng, [sample(0, n0, rng), sample(1, n1, rng)], noise * d)
    return Wall("linear-wall", pts, side, d, noise * d,
                {"n": n, "size": size, "d": d, "noise": noise * d, "density": density,
                 "seed": seed},
                distance, lambda p: top(p[:, 0]), sample,
                lambda p: p[:, 2] > top(p[:, 0]) / 2)
