"""Triangle meshes of exactly known sheets (sphere, open tube, bowl with a folded rim), with
area-uniform samples of the true surface and the exact distance to it."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull, cKDTree


@dataclass
class Shape:
    vertices: np.ndarray  # (p, 3)
    faces: np.ndarray  # (f, 3), oriented so the normals point outwards
    normals: np.ndarray  # (p, 3) area-weighted vertex normals of the mesh
    spacing: float  # nominal edge length
    sample: Callable[[np.random.Generator, int], tuple[np.ndarray, np.ndarray]]  # points, normals
    distance: Callable[[np.ndarray], np.ndarray]  # unsigned distance to the true surface


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    fn = np.cross(b - a, c - a)  # length = twice the area: area weighting
    n = np.zeros_like(vertices)
    for i in range(3):
        np.add.at(n, faces[:, i], fn)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def _fibonacci(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = np.pi * (1 + 5**0.5) * i
    r = np.sqrt(1 - z * z)
    return np.c_[r * np.cos(phi), r * np.sin(phi), z]


def sphere(radius: float = 1.0, spacing: float = 0.1) -> Shape:
    n = round(4 * np.pi * radius**2 / (0.433 * spacing**2))  # equilateral triangle area
    v = radius * _fibonacci(n)
    faces = ConvexHull(v).simplices.copy()
    a, b, c = (v[faces[:, i]] for i in range(3))
    flip = np.einsum("ij,ij->i", np.cross(b - a, c - a), a) < 0
    faces[flip] = faces[flip][:, ::-1]

    def sample(rng, m):
        u = rng.normal(size=(m, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        return radius * u, u

    return Shape(v, faces, vertex_normals(v, faces), spacing, sample,
                 lambda p: np.abs(np.linalg.norm(p, axis=1) - radius))


def _grid_faces(rows: int, cols: int, periodic: bool) -> np.ndarray:
    """Triangles of a rows x cols vertex grid (index r * cols + c), columns wrapping if periodic."""
    out = []
    last = cols if periodic else cols - 1
    for r in range(rows - 1):
        for c in range(last):
            c2 = (c + 1) % cols
            a, b, cc, d = r * cols + c, r * cols + c2, (r + 1) * cols + c, (r + 1) * cols + c2
            out += [(a, b, d), (a, d, cc)]
    return np.array(out)


def tube(radius: float = 1.0, length: float = 3.0, spacing: float = 0.1) -> Shape:
    nt = round(2 * np.pi * radius / spacing)
    nz = round(length / spacing) + 1
    theta = np.linspace(0, 2 * np.pi, nt, endpoint=False)
    z = np.linspace(0, length, nz)
    zz, tt = np.meshgrid(z, theta, indexing="ij")
    v = np.c_[radius * np.cos(tt.ravel()), radius * np.sin(tt.ravel()), zz.ravel()]
    faces = _grid_faces(nz, nt, periodic=True)
    a, b, c = (v[faces[:, i]] for i in range(3))
    outward = np.c_[a[:, 0], a[:, 1], np.zeros(len(a))]
    flip = np.einsum("ij,ij->i", np.cross(b - a, c - a), outward) < 0
    faces[flip] = faces[flip][:, ::-1]

    def sample(rng, m):
        t = rng.uniform(0, 2 * np.pi, m)
        n = np.c_[np.cos(t), np.sin(t), np.zeros(m)]
        return np.c_[radius * n[:, :2], rng.uniform(0, length, m)], n

    def distance(p):
        radial = np.abs(np.hypot(p[:, 0], p[:, 1]) - radius)
        beyond = np.maximum(np.maximum(-p[:, 2], p[:, 2] - length), 0.0)
        return np.hypot(radial, beyond)

    return Shape(v, faces, vertex_normals(v, faces), spacing, sample, distance)


def bowl_profile(radius: float = 1.0, wall: float = 0.6, lip: float = 0.3,
                 drop: float = 0.3, n: int = 20000) -> np.ndarray:
    """(n, 2) points (r, z) along the profile, equally spaced in arc length.

    A quarter circle from the centre of the floor to a vertical wall, the wall, a rim that folds
    outwards over a half circle, and a skirt hanging down outside the wall.
    """
    phi = np.linspace(0, np.pi / 2, 400)
    floor = np.c_[radius * np.sin(phi), radius * (1 - np.cos(phi))]
    s = np.linspace(0, wall, 400)
    side = np.c_[np.full_like(s, radius), radius + s]
    psi = np.linspace(np.pi, 0, 400)
    rim = np.c_[radius + lip + lip * np.cos(psi), radius + wall + lip * np.sin(psi)]
    s = np.linspace(0, drop, 400)
    skirt = np.c_[np.full_like(s, radius + 2 * lip), radius + wall - s]
    pts = np.vstack([floor, side[1:], rim[1:], skirt[1:]])
    arc = np.r_[0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    t = np.linspace(0, arc[-1], n)
    return np.c_[np.interp(t, arc, pts[:, 0]), np.interp(t, arc, pts[:, 1])]


def bowl(spacing: float = 0.08, offset: float = 0.0) -> Shape:
    """Surface of revolution of :func:`bowl_profile` about the z axis (a cup with a lip).

    ``offset`` moves the profile along its outward normal: the other side of a wall of that
    thickness.
    """
    prof = bowl_profile()
    profile_normal = _profile_normals(prof)
    prof = prof + offset * profile_normal  # the floor's normal at the axis is (0, -1)
    arc = np.r_[0, np.cumsum(np.linalg.norm(np.diff(prof, axis=0), axis=1))]
    rings = np.arange(spacing, arc[-1] + 1e-9, spacing)
    rz = np.c_[np.interp(rings, arc, prof[:, 0]), np.interp(rings, arc, prof[:, 1])]
    nt = round(2 * np.pi * rz[:, 0].max() / spacing)
    theta = np.linspace(0, 2 * np.pi, nt, endpoint=False)
    rr, tt = np.meshgrid(np.arange(len(rz)), theta, indexing="ij")
    r, z = rz[rr.ravel(), 0], rz[rr.ravel(), 1]
    v = np.vstack([[0.0, 0.0, prof[0, 1]],
                   np.c_[r * np.cos(tt.ravel()), r * np.sin(tt.ravel()), z]])
    ring = _grid_faces(len(rz), nt, periodic=True) + 1
    fan = np.c_[np.zeros(nt, dtype=int), 1 + np.arange(nt), 1 + (np.arange(nt) + 1) % nt]
    faces = np.vstack([fan, ring])
    # Orient every triangle like the true normal at its centroid (out of the cup).
    a, b, c = (v[faces[:, i]] for i in range(3))
    cen = (a + b + c) / 3
    tree = cKDTree(prof)
    _, near = tree.query(np.c_[np.hypot(cen[:, 0], cen[:, 1]), cen[:, 2]])
    radial = cen[:, :2] / np.maximum(np.hypot(cen[:, 0], cen[:, 1]), 1e-12)[:, None]
    true_n = np.c_[profile_normal[near, 0:1] * radial, profile_normal[near, 1]]
    flip = np.einsum("ij,ij->i", np.cross(b - a, c - a), true_n) < 0
    faces[flip] = faces[flip][:, ::-1]

    # Area-uniform samples: profile points weighted by their ring radius.
    weights = prof[:, 0] / prof[:, 0].sum()

    def sample(rng, m):
        k = rng.choice(len(prof), size=m, p=weights)
        t = rng.uniform(0, 2 * np.pi, m)
        rad = np.c_[np.cos(t), np.sin(t)]
        pts = np.c_[prof[k, 0:1] * rad, prof[k, 1]]
        return pts, np.c_[profile_normal[k, 0:1] * rad, profile_normal[k, 1]]

    def distance(p):
        return tree.query(np.c_[np.hypot(p[:, 0], p[:, 1]), p[:, 2]])[0]

    return Shape(v, faces, vertex_normals(v, faces), spacing, sample, distance)


def _profile_normals(prof: np.ndarray) -> np.ndarray:
    """Unit normals (n, 2) of the profile in the (r, z) plane, pointing out of the cup."""
    tangent = np.gradient(prof, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    # Travelling from the floor centre outwards, the outside of the cup is on the right.
    return np.c_[tangent[:, 1], -tangent[:, 0]]
