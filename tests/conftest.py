"""Shared fixtures and synthetic local neighbourhoods with exactly known targets."""

from __future__ import annotations

import os
import signal
import tempfile
from dataclasses import dataclass

# Under pytest-xdist every worker is a process of its own: one BLAS thread each, or the
# workers' OpenBLAS threads spin against each other on a 2-core machine (measured: 45 % more
# CPU time for the same suite). Set before numpy is first imported, and inherited by the CLI
# subprocesses the tests start.
_WORKER = os.environ.get("PYTEST_XDIST_WORKER")
if _WORKER is not None:
    for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

# Generated solvers compile into a cache folder of this test session, not the user's. The
# xdist workers of one run share it (the cache is safe for concurrent processes, see
# test_kernel_cache.py), so each kernel is compiled once per run, not once per worker.
if _WORKER is not None and os.environ.get("PYTEST_XDIST_TESTRUNUID"):
    _cache = os.path.join(tempfile.gettempdir(),
                          f"mmcsa-sym-test-cache-{os.environ['PYTEST_XDIST_TESTRUNUID']}")
    os.makedirs(_cache, exist_ok=True)
    os.environ.setdefault("MMCSA_SYM_CACHE", _cache)
os.environ.setdefault("MMCSA_SYM_CACHE", tempfile.mkdtemp(prefix="mmcsa-sym-test-cache-"))
# Worker processes for any number of reference points (the default keeps clouds of fewer than
# 2,048 in one process, which would leave the tests' pools unexercised); inherited by the CLI
# subprocesses. tests/test_parallel.py checks the default rule itself.
os.environ.setdefault("MMCSA_SYM_POOL_MIN_MODELS", "0")

# Started in the background of a shell (`pytest &`, some CI runners), this process inherits
# SIGINT ignored, and so would every CLI it starts: the interruption tests would then
# measure nothing. Python's own handler again (children get the default at exec).
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

SEED = 20140719  # the paper's publication date; every test derives its RNG from it


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(SEED)


def random_rotation(rng: np.random.Generator, d: int) -> np.ndarray:
    """A random proper rotation (d, d)."""
    q, r = np.linalg.qr(rng.normal(size=(d, d)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def gauss_weights(points: np.ndarray, center: np.ndarray) -> np.ndarray:
    """Eq. (4) with rho = half the mean distance to X (independent of the package's version)."""
    d2 = np.sum((points - center) ** 2, axis=1)
    rho = 0.5 * np.mean(np.sqrt(d2))
    w = np.exp(-d2 / rho**2)
    return w / w.sum()


# True local graphs per family: h = g(c) in a frame whose origin is the foot point
# of X on the anchored sheet and whose last axis is its normal. Anchored sheets
# are given with zero offset and slope so that the model represents them exactly.
def _graph(family: str, coeffs: np.ndarray):
    if family == "line":
        b, c = coeffs
        return lambda t: b * t[:, 0] + c
    if family == "parabola":
        a, b, c = coeffs
        return lambda t: a * t[:, 0] ** 2 / 2 + b * t[:, 0] + c
    if family == "cubic":
        a, b, c, d = coeffs
        return lambda t: a * t[:, 0] ** 2 / 2 + b * t[:, 0] + c + d * t[:, 0] ** 3
    if family == "plane":
        a, b, c = coeffs
        return lambda t: a * t[:, 0] + b * t[:, 1] + c
    if family == "paraboloid":
        a, b, c, d, e, f = coeffs
        return lambda t: (
            (a * t[:, 0] ** 2 + 2 * b * t[:, 0] * t[:, 1] + c * t[:, 1] ** 2) / 2
            + d * t[:, 0]
            + e * t[:, 1]
            + f
        )
    raise KeyError(family)


#: The families of the true sheets of every built-in model, for exact_neighbourhood.
FAMILIES = {
    "two-lines": ["line", "line"],
    "two-parabolas": ["parabola", "parabola"],
    "line-parabola": ["line", "parabola"],
    "four-parabolas": ["parabola"] * 4,
    "two-planes": ["plane", "plane"],
    "two-paraboloids": ["paraboloid", "paraboloid"],
    "plane-paraboloid": ["plane", "paraboloid"],
    "mpa-curve": ["parabola"],
    "mpa-surface": ["paraboloid"],
    "two-cubics": ["cubic", "cubic"],
}

_N_COEFFS = {"line": 2, "parabola": 3, "cubic": 4, "plane": 3, "paraboloid": 6}
_OFFSET_INDEX = {"line": 1, "parabola": 2, "cubic": 2, "plane": 2, "paraboloid": 5}
_LINEAR_INDEX = {"line": [0], "parabola": [1], "cubic": [1], "plane": [0, 1], "paraboloid": [3, 4]}


@dataclass
class Neighbourhood:
    reference: np.ndarray  # (D,)
    points: np.ndarray  # (k, D)
    weights: np.ndarray  # (k,)
    targets: np.ndarray  # (s, D) exact target points, component order
    normal: np.ndarray  # (D,)
    side: np.ndarray  # (k,) true component of each point


def exact_neighbourhood(
    rng: np.random.Generator,
    families: list[str],
    *,
    k: int = 200,
    radius: float = 0.05,
    spacing: float = 0.02,
    dim: int | None = None,
    curvature: float = 4.0,
    slope: float = 0.15,
) -> Neighbourhood:
    """Clean samples of s sheets of the given families, in a random pose.

    The anchored (first) sheet passes through the foot point of X with the
    frame's normal; the others have random slopes and curvatures and offsets
    spaced by ``spacing`` along the normal. The exact targets are the
    intersections of the normal line with every sheet.
    """
    s = len(families)
    surf = families[0] in ("plane", "paraboloid")
    nc = 2 if surf else 1
    D = dim or nc + 1
    graphs, offsets = [], []
    for j, fam in enumerate(families):
        coeffs = np.zeros(_N_COEFFS[fam])
        if fam in ("parabola", "cubic"):
            coeffs[0] = rng.uniform(-curvature, curvature)
        if fam == "cubic":
            coeffs[3] = rng.uniform(-curvature, curvature) * 5
        if fam == "paraboloid":
            coeffs[:3] = rng.uniform(-curvature, curvature, 3) * np.array([1, 0.3, 1])
        if j > 0:
            coeffs[_LINEAR_INDEX[fam]] = rng.uniform(-slope, slope, len(_LINEAR_INDEX[fam]))
            coeffs[_OFFSET_INDEX[fam]] = j * spacing
        graphs.append(_graph(fam, coeffs))
        offsets.append(coeffs[_OFFSET_INDEX[fam]] if j > 0 else 0.0)
    # Reference point: above the anchored sheet, within the wall.
    xi = 0.3 * spacing
    side = np.arange(k) % s
    rng.shuffle(side)
    c = rng.uniform(-1, 1, size=(k, nc)) * radius
    h = np.empty(k)
    for j in range(s):
        m = side == j
        h[m] = graphs[j](c[m])
    local = np.column_stack([c, h])
    ref_local = np.zeros(nc + 1)
    ref_local[-1] = xi
    targets_local = np.zeros((s, nc + 1))
    targets_local[:, -1] = offsets
    normal_local = np.zeros(nc + 1)
    normal_local[-1] = 1.0
    if D > nc + 1:
        # Space curve: embed the plane curve in 3-D.
        pad = lambda a: np.column_stack([a, np.zeros(len(a))])  # noqa: E731
        local, ref_local = pad(local), np.append(ref_local, 0.0)
        targets_local, normal_local = pad(targets_local), np.append(normal_local, 0.0)
    rot = random_rotation(rng, D)
    shift = rng.uniform(-1, 1, D)
    pts = local @ rot.T + shift
    ref = ref_local @ rot.T + shift
    return Neighbourhood(
        reference=ref,
        points=pts,
        weights=gauss_weights(pts, ref),
        targets=targets_local @ rot.T + shift,
        normal=normal_local @ rot.T,
        side=side,
    )


def match_targets(found: np.ndarray, truth: np.ndarray) -> float:
    """Largest distance between found and true targets, matching as sets (s! orders)."""
    from itertools import permutations

    s = len(truth)
    return min(max(np.linalg.norm(found[list(p)] - truth, axis=1)) for p in permutations(range(s)))
