"""The batched solver: agreement with IPOPT, fallback to IPOPT, identical results across workers."""

from __future__ import annotations

import itertools
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import FAMILIES, exact_neighbourhood, match_targets
from scipy.spatial import cKDTree

from mmcsa_sym.bench.datasets import plane_pair
from mmcsa_sym.initial import initial_guess
from mmcsa_sym.local import (
    LocalProblem,
    LocalSolver,
    Status,
    make_chunks,
    solve_chunk,
    solve_local_models,
    solve_rows,
)
from mmcsa_sym.local import newton as batch
from mmcsa_sym.local.kernels import Kernels, model_kernels
from mmcsa_sym.spec import builtin_model_names


def _cases(rng, families, n, noise, **kwargs):
    # One family for every sheet: sheets meet the normal line at their vertices
    # (zero slope), so the target set does not depend on which sheet is anchored
    # (as in test_solver). Mixed families fix the anchor and get random slopes.
    slope = 0.0 if len(set(families)) == 1 else 0.15
    out = []
    for _ in range(n):
        nb = exact_neighbourhood(rng, families, slope=slope, **kwargs)
        nb.exact = nb.targets
        nb.points = nb.points + rng.normal(scale=noise, size=nb.points.shape)
        out.append(nb)
    return out


def _batch(local, cases, **options):
    """The Newton backend alone (no IPOPT for what it defers): one result per case or None."""
    res = solve_rows(
        local.model,
        np.array([nb.reference for nb in cases]),
        [nb.points for nb in cases],
        [nb.weights for nb in cases],
        refine=local.refine,
        solver="newton",
        reference=None,
        options={"compiled": local.compiled, **options},
    )
    fields = ("x", "fun", "nit", "status", "normal", "offsets", "targets", "success")
    return [
        SimpleNamespace(**{f: getattr(res, f)[j] for f in fields}) if res.success[j] else None
        for j in range(len(cases))
    ]


def test_every_builtin_model_is_covered():
    assert set(builtin_model_names()) == set(FAMILIES)


@pytest.mark.parametrize("name", sorted(FAMILIES))
def test_batch_agrees_with_ipopt_on_every_builtin_model(name, rng):
    # Noise 1e-5 is 0.05 % of the sheet spacing. With four sheets of one family
    # any sheet can carry the anchor, and under noise each choice is its own
    # local minimum, a noise-sized step away from the others; which one a
    # solver reaches depends on its path (IPOPT needs 30-50 iterations there).
    # Only clean data makes that model well posed.
    noise = 0.0 if name == "four-parabolas" else 1e-5
    cases = _cases(rng, FAMILIES[name], 6, noise)
    local = LocalSolver(name)
    ipopt = [local.solve(nb.reference, nb.points, nb.weights) for nb in cases]
    batched = _batch(local, cases)
    # Well posed: IPOPT recovers the exact targets to the noise level.
    posed = [
        i
        for i, r in enumerate(ipopt)
        if r.success and match_targets(r.targets, cases[i].exact) < 1e-3
    ]
    assert len(posed) >= 5
    for i in posed:
        assert batched[i] is not None, i
        assert batched[i].success and batched[i].status == 0
        assert match_targets(batched[i].targets, ipopt[i].targets) < 1e-7, i
        assert abs(abs(batched[i].normal @ ipopt[i].normal) - 1) < 1e-9
        # The offsets evaluated for the whole batch are the model's own.
        length = np.max(np.linalg.norm(cases[i].points - cases[i].reference, axis=1))
        own = local.model.target_offsets(batched[i].x, length) * length
        np.testing.assert_array_equal(batched[i].offsets, own)


def test_space_curves_and_interpreted_kernels(rng):
    # Space curves are projected as in LocalSolver.solve; without a compiler the
    # same kernels run interpreted and give the same solutions.
    cases = _cases(rng, FAMILIES["two-parabolas"], 4, 1e-5, dim=3)
    local = LocalSolver("two-parabolas")
    fast = _batch(local, cases)
    slow = _batch(local, cases, kernels=Kernels(local.model, None))
    for nb, a, b in zip(cases, fast, slow, strict=True):
        r = local.solve(nb.reference, nb.points, nb.weights)
        assert a is not None and b is not None and a.targets.shape == (2, 3)
        assert match_targets(a.targets, r.targets) < 1e-7
        assert np.max(np.abs(a.targets - b.targets)) < 1e-12


@pytest.mark.parametrize("name", ["two-planes", "two-paraboloids", "line-parabola", "two-lines"])
def test_batched_assignment_refit_agrees_with_ipopt(name, rng):
    # Noise 5 % of the spacing: points change sides, the refit moves the sheets.
    cases = _cases(rng, FAMILIES[name], 5, 1e-3)
    local = LocalSolver(name, refine=3)
    ipopt = [local.solve(nb.reference, nb.points, nb.weights) for nb in cases]
    plain = LocalSolver(name).solve(cases[0].reference, cases[0].points, cases[0].weights)
    assert np.max(np.abs(plain.targets - ipopt[0].targets)) > 1e-6  # the refit does something
    for b, r in zip(_batch(local, cases), ipopt, strict=True):
        assert r.success and b is not None
        assert match_targets(b.targets, r.targets) < 1e-7
        assert b.fun == pytest.approx(r.fun, rel=1e-9)  # objective (3) before the refit


def test_newton_stops_on_the_sphere_at_a_strict_minimum(rng):
    local = LocalSolver("two-paraboloids")
    kern = model_kernels(local.model)
    nb = _cases(rng, FAMILIES["two-paraboloids"], 1, 1e-4)[0]
    q, w, length, _, _ = local.prepare(nb.reference, nb.points, nb.weights)
    guess = initial_guess(local.model, q, w, length=length)
    qr = q @ guess.rotation.T
    res = batch.newton_sphere(kern, [0], [len(q)], qr, w, [length], guess.x0[None])
    assert res.converged[0] and res.error[0] <= batch.DEFAULT_TOL
    x = res.x[0]
    assert abs(np.linalg.norm(x[:3]) - 1) < 1e-15
    # First-order optimality on the sphere, measured independently by central
    # differences of f along tangent directions.
    f = lambda y: kern.value([0], [len(q)], y[None], qr, w, [length])[0]  # noqa: E731
    n = x[:3]
    tangents = [np.cross(n, e) for e in np.eye(3)]
    tangents = [np.concatenate([t / np.linalg.norm(t), np.zeros(len(x) - 3)]) for t in tangents]
    tangents += list(np.eye(len(x))[3:])
    h = 1e-6
    for t in tangents:

        def moved(s, t=t):
            y = x + s * t
            y[:3] /= np.linalg.norm(y[:3])
            return f(y)

        assert abs(moved(h) - moved(-h)) / (2 * h) < 1e-9 * max(1.0, abs(f(x)))
        assert moved(1e-3) > f(x) and moved(-1e-3) > f(x)  # a minimum, not a saddle


def _chunk(rng, name, n, noise):
    """A chunk of n well-posed neighbourhoods plus one with too few points."""
    cases = _cases(rng, FAMILIES[name], n, noise)
    cases.append(_cases(rng, FAMILIES[name], 1, noise, k=6)[0])  # status 5
    points = np.vstack([nb.points for nb in cases])
    counts = np.cumsum([0] + [len(nb.points) for nb in cases])
    index = [np.arange(a, b) for a, b in itertools.pairwise(counts)]
    refs = np.array([nb.reference for nb in cases])
    scale = np.array([np.max(np.linalg.norm(nb.points - nb.reference, axis=1)) for nb in cases])
    return make_chunks(points, refs, index, scale, 1)[0]


def test_references_the_batch_gives_up_on_are_solved_by_ipopt(rng):
    chunk = _chunk(rng, "two-paraboloids", 5, 1e-4)
    expected = solve_chunk("two-paraboloids", chunk, solver="ipopt")
    handed_back = []

    def one_step(problem: LocalProblem):
        # One Newton step cannot reach tol from the initial guess on noisy data.
        problem.options = {**problem.options, "max_iter": 1}
        out = batch.newton_backend(problem)
        handed_back.extend(np.flatnonzero(out.status == Status.DEFERRED).tolist())
        return out

    got = solve_chunk("two-paraboloids", chunk, solver=one_step)
    # Every well-posed reference point (the last has too few neighbours) was deferred.
    assert handed_back == list(range(len(chunk.references) - 1))
    np.testing.assert_array_equal(got.success, expected.success)
    np.testing.assert_array_equal(got.status, expected.status)
    np.testing.assert_array_equal(got.targets, expected.targets)  # the IPOPT path itself
    assert got.success[:-1].all() and got.status[-1] == 5


def test_batch_chunk_matches_ipopt_chunk(rng):
    chunk = _chunk(rng, "plane-paraboloid", 6, 1e-4)
    a = solve_chunk("plane-paraboloid", chunk, solver="ipopt")
    b = solve_chunk("plane-paraboloid", chunk, solver="batch")
    np.testing.assert_array_equal(a.success, b.success)
    np.testing.assert_array_equal(a.status, b.status)
    np.testing.assert_array_equal(a.step, b.step)
    np.testing.assert_allclose(b.targets[a.success], a.targets[a.success], rtol=0, atol=1e-7)
    assert a.messages == b.messages
    with pytest.raises(ValueError, match="unknown solver"):
        solve_chunk("plane-paraboloid", chunk, solver="no-such-solver")


def test_batch_results_do_not_depend_on_grouping(rng):
    local = LocalSolver("four-parabolas", refine=2)
    cases = _cases(rng, FAMILIES["four-parabolas"], 9, 1e-3)
    for nb, k in zip(cases, rng.integers(0, 60, len(cases)), strict=True):
        nb.points, nb.weights = nb.points[k:], nb.weights[k:]  # unequal sizes
    whole = _batch(local, cases)
    parts = _batch(local, cases, block=4)
    single = [_batch(local, [nb])[0] for nb in cases]
    for a, b, c in zip(whole, parts, single, strict=True):
        assert (a is None) == (b is None) == (c is None)
        if a is not None:
            assert np.array_equal(a.targets, b.targets) and np.array_equal(a.targets, c.targets)
            assert a.nit == b.nit == c.nit


@pytest.mark.parametrize("solver", [pytest.param("ipopt", marks=pytest.mark.slow), "batch"])
def test_results_are_bit_identical_for_one_and_two_workers(solver):
    data = plane_pair(n=3000, noise_fraction=0.225, grid=3, seed=4)
    tree = cKDTree(data.points)
    _, index = tree.query(data.references, k=120)
    index = list(index)
    scale = np.array([np.max(np.linalg.norm(data.points[i] - r, axis=1))
                      for i, r in zip(index, data.references, strict=True)])  # fmt: skip
    runs = [
        solve_local_models(
            "two-planes",
            data.points,
            data.references,
            index,
            scale,
            solver=solver,
            refine=2,
            n_jobs=jobs,
        )
        for jobs in (1, 2)
    ]
    one, two = runs
    assert one.success.all()
    for field in ("targets", "normals", "origins", "fun", "nit", "status", "step"):
        np.testing.assert_array_equal(getattr(one, field), getattr(two, field))


def _mirrored_planes(rng, k=100, d=0.2):
    """Points of z = ±d/2 in mirrored pairs (x, y, ±d/2) and (−x, −y, ±d/2), in units of L."""
    xy = rng.uniform(-0.7, 0.7, (k, 2))
    xy = np.vstack([xy, -xy])
    q = np.vstack([np.column_stack([xy, np.full(2 * k, h)]) for h in (-d / 2, d / 2)])
    return q, np.full(len(q), 1.0 / len(q))


@pytest.mark.parametrize(
    ("model", "x", "converged"),
    [
        # Both planes in the middle: a KKT point (every odd moment of the heights vanishes)
        # with negative curvature along c_2 - xi, a saddle, left to IPOPT.
        ("two-planes", [0, 0, 1, 0, 0, 0, 0], False),
        # Three planes, two on the sides and one among no points: f = 0, a global minimum in a
        # flat valley (the third plane moves freely), which the batch now vouches for.
        ("3-planes", [0, 0, 1, -0.1, 0, 0, 0.2, 0, 0, 0.5], True),
    ],
)
def test_newton_vouches_for_flat_minima_but_not_for_saddles(rng, model, x, converged):
    from mmcsa_sym.selection import candidate_models
    from mmcsa_sym.spec import load_model
    from mmcsa_sym.symbolic import build_model

    spec = ([c for c in candidate_models("surface") if c.name == model] or [None])[0]
    kern = model_kernels(build_model(spec or load_model(model)))
    q, w = _mirrored_planes(rng)
    x = np.array(x, dtype=float)[None]
    args = ([0], [len(q)], x, q, w, [1.0])
    f, g, _ = kern.derivatives(*args)
    g[0, 2] = 0.0  # along n = e_z: the constraint's gradient takes it (the multiplier)
    assert np.max(np.abs(g)) < 1e-15  # a KKT point of min f s.t. n.n = 1
    res = batch.newton_sphere(kern, [0], [len(q)], q, w, [1.0], x, max_iter=0)
    assert bool(res.converged[0]) is converged
    if converged:
        assert f[0] < 1e-30


@pytest.mark.parametrize(("power", "vouched"), [(4, True), (3, False)])
def test_the_null_space_probe_tells_a_valley_from_a_degenerate_saddle(power, vouched):
    """f = 1 + t^power along the one null direction of the reduced Hessian (the 3rd reduced
    coordinate, a parameter): t^4 rises both ways, t^3 falls one way (a degenerate saddle)."""
    from types import SimpleNamespace

    def value(rows, x):
        f = 1.0 + x[:, 3] ** power
        return f, np.abs(f)

    bound = SimpleNamespace(value=value)
    x = np.array([[0.0, 0.0, 1.0, 0.0, 0.0]])
    tan = np.array([[[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]])
    evals = np.array([[1.0, 1.0, 0.0, 1.0]])
    ok = batch._rises_along_null_space(
        bound, np.array([0]), x, np.array([1.0]), np.array([1.0]), np.array([1.0]), tan, evals,
        np.eye(4)[None], np.array([1e-12]), 3)
    assert bool(ok[0]) is vouched
