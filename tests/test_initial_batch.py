"""The batched initial guess and weights: invariant to padding and grouping, and right."""

from __future__ import annotations

import numpy as np
import pytest

from mmcsa_sym.initial import (
    _gram,
    _kmeans_1d_batch,
    initial_guess,
    initial_guesses,
    linear_in_parameters,
)
from mmcsa_sym.local.kernels import model_kernels
from mmcsa_sym.neighbourhoods import gauss_weights, inverse_square_weights, padded_weights
from mmcsa_sym.spec import builtin_model_names
from mmcsa_sym.symbolic import build_model

LINEAR = [n for n in builtin_model_names() if linear_in_parameters(build_model(n))]


def _rows(rng, dim: int, s: int, m: int = 7):
    """m noisy stacks of s sheets, 20-300 points each (uneven sizes, in a unit ball)."""
    out = []
    for _ in range(m):
        k = int(rng.integers(20, 300))
        q = rng.uniform(-1.0, 1.0, (k, dim))
        q[:, -1] = 0.15 * rng.integers(0, s, k) + 0.01 * rng.normal(size=k)
        tilt = rng.normal(size=dim) * 0.3
        tilt[-1] = 1.0
        basis = np.linalg.qr(np.column_stack([tilt, rng.normal(size=(dim, dim - 1))]))[0]
        out.append((q @ basis.T * 0.5, rng.uniform(0.1, 1.0, k)))
    return out


def _padded(rows, extra: int = 0):
    size = max(len(q) for q, _ in rows) + extra
    dim = rows[0][0].shape[1]
    q = np.zeros((len(rows), size, dim))
    w = np.zeros((len(rows), size))
    for j, (qj, wj) in enumerate(rows):
        q[j, : len(qj)], w[j, : len(wj)] = qj, wj
    return q, w


@pytest.mark.parametrize("name", LINEAR)
def test_batched_guesses_do_not_depend_on_padding_or_grouping(name, rng):
    model = build_model(name)
    kernels = model_kernels(model)
    rows = _rows(rng, model.dim, model.s)
    length = np.ones(len(rows))

    def guess(sel, extra=0):
        q, w = _padded([rows[j] for j in sel], extra)
        return initial_guesses(model, q, w, length=length[sel], kernels=kernels)

    rot, x0 = guess(np.arange(len(rows)))
    for j in range(len(rows)):
        for extra in (0, 1, 37, 300):
            r1, x1 = guess(np.array([j]), extra)
            assert np.array_equal(r1[0], rot[j]) and np.array_equal(x1[0], x0[j]), (j, extra)
    back = np.arange(len(rows))[::-1]
    r2, x2 = guess(back, 5)
    assert np.array_equal(r2, rot[back]) and np.array_equal(x2, x0[back])


@pytest.mark.parametrize("name", ["two-planes", "two-paraboloids", "four-parabolas"])
def test_batched_guess_agrees_with_the_one_row_guess(name, rng):
    model = build_model(name)
    kernels = model_kernels(model)
    rows = _rows(rng, model.dim, model.s)
    q, w = _padded(rows, 3)
    rot, x0 = initial_guesses(model, q, w, length=np.ones(len(rows)), kernels=kernels)
    for j, (qj, wj) in enumerate(rows):
        one = initial_guess(model, qj, wj)
        np.testing.assert_allclose(one.rotation, rot[j], rtol=0, atol=1e-10)
        np.testing.assert_allclose(one.x0, x0[j], rtol=0, atol=1e-8)


def test_kmeans_1d_batch_is_a_weighted_lloyd_fixed_point(rng):
    m, s = 40, 3
    values = np.zeros((m, 400))
    w = np.zeros((m, 400))
    for j in range(m):
        k = int(rng.integers(30, 400))
        values[j, :k] = rng.normal(size=k) + 4.0 * rng.integers(0, s, k)
        w[j, :k] = rng.uniform(0.1, 1.0, k)
    centres = _kmeans_1d_batch(values, w, s)
    assert np.all(np.diff(centres, axis=1) >= 0)
    for j in range(m):
        real = w[j] > 0
        v, wj = values[j, real], w[j, real]
        nearest = np.argmin(np.abs(v[:, None] - centres[j][None, :]), axis=1)
        for c in range(s):
            got = nearest == c
            if got.any():
                assert centres[j, c] == pytest.approx(np.average(v[got], weights=wj[got]),
                                                      abs=1e-12)  # fmt: skip
    # Three groups 4 apart with unit noise: the centres are near 0, 4 and 8.
    np.testing.assert_allclose(np.median(centres, axis=0), [0.0, 4.0, 8.0], atol=0.3)


@pytest.mark.parametrize(("p", "q"), [(1, 1), (1, 3), (3, 1), (3, 4)])
def test_gram_is_the_weighted_sum_of_outer_products(p, q, rng):
    a, b = rng.normal(size=(5, 50, p)), rng.normal(size=(5, 50, q))
    w = rng.uniform(size=(5, 50))
    np.testing.assert_allclose(_gram(a, b, w), np.einsum("mk,mkp,mkq->mpq", w, a, b),
                               rtol=1e-13, atol=1e-13)  # fmt: skip
    compiled = model_kernels(build_model("two-planes")).gram(a, b, w)
    assert compiled is not None and np.array_equal(compiled, _gram(a, b, w))


@pytest.mark.parametrize("compiled", [True, False])
def test_gram_does_not_depend_on_the_padding_or_the_batch(compiled, rng):
    # BLAS (numpy.matmul) blocks a sum over K by K: at K = 257 a row's sums came out
    # different from the same row padded to 300, and a fit on 2 workers from one on 1.
    kernels = model_kernels(build_model("two-planes")) if compiled else None
    m, k = 70, 150
    a, b = rng.normal(size=(m, k, 3)), rng.normal(size=(m, k, 4))
    w = rng.uniform(size=(m, k))
    ref = _gram(a, b, w, kernels)
    for size in (151, 200, 256, 257, 300, 513):
        pad = ((0, 0), (0, size - k), (0, 0))
        got = _gram(np.pad(a, pad), np.pad(b, pad), np.pad(w, pad[:2]), kernels)
        assert np.array_equal(got, ref), size
    for sel in (np.arange(3), np.arange(m)[::-1], np.array([69])):
        assert np.array_equal(_gram(a[sel], b[sel], w[sel], kernels), ref[sel])


@pytest.mark.parametrize("name", ["gauss", "inverse-square"])
def test_padded_weights_match_the_one_row_weights_and_ignore_padding(name, rng):
    one = {"gauss": gauss_weights, "inverse-square": inverse_square_weights}[name]
    counts = np.array([0, 1, 2, 17, 250, 3])
    pts = np.zeros((len(counts), 260, 3))
    for j, k in enumerate(counts):
        pts[j, :k] = rng.normal(size=(k, 3))
    pts[5, :3] = 0.5  # three coincident points: rho = 0, uniform weights
    centers = rng.normal(size=(len(counts), 3)) * 0.1
    w = padded_weights(name, pts, centers, counts)
    for j, k in enumerate(counts):
        np.testing.assert_allclose(w[j, :k], one(pts[j, :k], centers[j]), rtol=1e-14, atol=0)
        assert np.all(w[j, k:] == 0)
        if k:
            assert w[j, :k].sum() == pytest.approx(1.0, abs=1e-14)
        alone = padded_weights(name, pts[j : j + 1, : max(k, 1)], centers[j : j + 1], counts[j:j+1])
        assert np.array_equal(alone[0, :k], w[j, :k])
    np.testing.assert_allclose(w[5, :3], 1 / 3, rtol=1e-15)


@pytest.mark.parametrize("name", ["1-paraboloid+2-planes", "1-paraboloid+3-planes"])
def test_distinct_orders_start_as_well_as_every_permutation(name, rng, monkeypatch):
    """Swapping free components of one family gives the same start: trying one order of each
    kind finds the best objective that all s! orders find."""
    from itertools import permutations

    import mmcsa_sym.initial as initial
    from mmcsa_sym.selection import candidate_models

    model = build_model(next(c for c in candidate_models("surface") if c.name == name))
    kernels = model_kernels(model)
    q, w = _padded(_rows(rng, 3, model.s, m=12))
    length = np.ones(len(q))
    lo = np.arange(len(q)) * q.shape[1]

    def best():
        rot, x0 = initial_guesses(model, q, w, length=length, kernels=kernels)
        qr = np.matmul(q, rot.transpose(0, 2, 1)).reshape(-1, 3)
        return kernels.value(lo, lo + q.shape[1], x0, qr, w.reshape(-1), length)

    assert len(initial._distinct_orders(model)) == model.s
    few = best()
    monkeypatch.setattr(initial, "_distinct_orders",
                        lambda m: [np.array(p) for p in permutations(range(m.s))])
    np.testing.assert_allclose(few, best(), rtol=1e-12, atol=0)


def _clustered_rows(rng, m, s, size=300, tilt=0.3):
    """Rows of s tilted planes' heights over [1, u, v], padded with zero weights."""
    design = np.zeros((m, size, 3))
    heights = np.zeros((m, size))
    w = np.zeros((m, size))
    for j in range(m):
        k = int(rng.integers(20, size))
        uv = rng.uniform(-1.0, 1.0, (k, 2))
        sheet = rng.integers(0, s, k)
        slope = rng.normal(scale=tilt, size=(s, 2))
        design[j, :k] = np.column_stack([np.ones(k), uv])
        heights[j, :k] = sheet + np.sum(uv * slope[sheet], axis=1) + rng.normal(0, 0.05, k)
        w[j, :k] = rng.uniform(0.1, 1.0, k)
    return design, heights, w


@pytest.mark.parametrize("s", [2, 3, 4])
def test_compiled_clustering_is_the_numpy_clustering(s, rng):
    # The C versions of the guess's 1-D k-means and k-planes (the kernel library) give the
    # numpy versions' results: the same centres to the last bit, up to the sign of a zero
    # (assert_array_equal counts -0.0 == 0.0; the same sums in the same
    # order) and the same clusters.
    from mmcsa_sym.initial import KMEANS_ITER, KPLANES_ITER, _cluster_sheets_batch

    kern = model_kernels("two-planes")
    assert kern.compiled
    design, heights, w = _clustered_rows(rng, 60, s)
    values = np.where(w > 0, heights, 0.0)
    centres = kern.kmeans_1d(values, w, s, KMEANS_ITER)
    np.testing.assert_array_equal(centres, _kmeans_1d_batch(values, w, s, KMEANS_ITER))
    init = np.argmin(np.abs(heights[:, :, None] - centres[:, None, :]), axis=2)
    clusters, singular = kern.kplanes(design, heights, w, init, s, KPLANES_ITER)
    assert not singular.any()
    reference = _cluster_sheets_batch(design, heights, w, init, s, KPLANES_ITER)
    real = w > 0
    np.testing.assert_array_equal(clusters[real], reference[real])
    # A row is clustered the same alone as in its batch.
    alone, _ = kern.kplanes(design[:1], heights[:1], w[:1], init[:1], s, KPLANES_ITER)
    np.testing.assert_array_equal(alone[0], clusters[0])


def test_compiled_kplanes_hands_back_a_singular_fit(rng):
    # Every point of one cluster on one line of the (u, v) plane: its normal equations are
    # singular, and the row is left to numpy's least-norm fit.
    from mmcsa_sym.initial import KPLANES_ITER

    design, heights, w = _clustered_rows(rng, 3, 2, size=80)
    design[1, :, 2] = design[1, :, 1]  # v = u: rank 2
    init = (heights > 0.5).astype(np.int64)
    _, singular = model_kernels("two-planes").kplanes(design, heights, w, init, 2, KPLANES_ITER)
    assert list(singular) == [False, True, False]


def test_kmeans_1d_with_a_zero_weight_inside_a_row():
    # A zero weight before the row's last real point (not padding at its end) must not hide
    # a real point's value: the clusters {1, 2} and {10, 11} have means 1.5 and 10.5.
    values = np.array([[0.0, 1.0, 2.0, 10.0, 11.0]])
    w = np.array([[0.0, 1.0, 1.0, 1.0, 1.0]])
    np.testing.assert_allclose(_kmeans_1d_batch(values, w, 2), [[1.5, 10.5]])
    np.testing.assert_allclose(model_kernels("two-planes").kmeans_1d(values, w, 2, 50),
                               [[1.5, 10.5]])  # fmt: skip


@pytest.mark.parametrize("s", [2, 3, 5])
def test_compiled_kmeans_1d_is_the_numpy_kmeans_to_the_last_bit(s):
    # The C loop sorts only the weighted values, merges two runs from both ends at once and
    # counts by binary search where the values are finite and the weights >= 0; anything
    # else takes the plain passes. Both must give numpy's centres bit for bit: ties (values
    # rounded to one decimal), zero weights inside a row, padding, rows of 1..300 points (odd
    # lengths, powers of two), and rows with an infinite value, a NaN weight or a negative weight.
    rng = np.random.default_rng(5)
    m, size = 90, 300
    values = rng.normal(size=(m, size)).round(1) + 3.0 * rng.integers(0, s, (m, size))
    w = rng.uniform(0.1, 1.0, (m, size))
    counts = np.concatenate([[1, 2, 3, 4, 7, 8, 16, 31, 32, 33, 64, 128, 255, 256, 257, 300],
                             rng.integers(1, size + 1, m - 16)])  # fmt: skip
    for j, k in enumerate(counts):
        w[j, k:] = 0.0
        values[j, k:] = 0.0
    w[::5, 3] = 0.0  # a zero weight inside the row
    w[4::9, ::4] = w[4::9, :1]  # equal weights
    values[17, 5] = np.inf
    w[18, 2] = np.nan
    w[19, 6] = -0.5
    got = model_kernels("two-planes").kmeans_1d(values, w, s, 50)
    with np.errstate(invalid="ignore"):
        want = _kmeans_1d_batch(values, w, s, 50)
    np.testing.assert_array_equal(got, want)
    assert np.isfinite(got[20:]).all()  # the rows above take the plain passes


def test_handed_back_rows_do_not_depend_on_each_other(rng):
    # Rows whose k-planes fit is singular are redone by numpy one at a time: redone
    # together, numpy's least-norm fallback for the whole call would change the others.
    from mmcsa_sym.initial import initial_guesses

    model = build_model("two-planes")
    kern = model_kernels(model)
    m, size = 6, 40
    q = np.zeros((m, size, 3))
    w = np.zeros((m, size))
    for j in range(m):
        # points on an integer grid with two heights: collinear clusters in some rows
        k = int(rng.integers(12, size))
        grid = rng.integers(-2, 3, size=(k, 2)).astype(float) / 4
        if j % 2:
            grid[:, 1] = grid[:, 0]  # every point on one line of the tangent plane
        q[j, :k] = np.column_stack([grid, 0.1 * rng.integers(0, 2, k) - 0.05])
        w[j, :k] = 1.0 / k
    length = np.ones(m)
    _, together = initial_guesses(model, q, w, length=length, kernels=kern)
    for j in range(m):
        _, alone = initial_guesses(model, q[j : j + 1], w[j : j + 1], length=length[:1],
                                   kernels=kern)  # fmt: skip
        np.testing.assert_array_equal(alone[0], together[j])


@pytest.mark.parametrize("s", [1, 2, 3, 4])
def test_nearest_column_is_argmin_of_abs(s):
    from mmcsa_sym.initial import nearest_column

    rng = np.random.default_rng(11)
    a = rng.normal(size=(2000, s)).round(1)  # many ties
    a[::7, 0] = np.nan
    a[::11, -1] = np.nan
    a[::13] = np.nan
    a[::17, 0] = -a[::17, -1]  # equal magnitudes: the first wins
    np.testing.assert_array_equal(nearest_column(a), np.argmin(np.abs(a), axis=-1))
    b = a.reshape(40, 50, s)
    np.testing.assert_array_equal(nearest_column(b), np.argmin(np.abs(b), axis=-1))


def _without_linear_c(monkeypatch):
    """Make initial_guesses take its numpy passes (the C split and least squares refuse)."""
    from mmcsa_sym.local.kernels import Kernels

    monkeypatch.setattr(Kernels, "linear_split", lambda self, *a: None)
    monkeypatch.setattr(Kernels, "linear_fit", lambda self, *a: None)


@pytest.mark.parametrize("name", LINEAR)
def test_compiled_guess_is_the_numpy_guess(name, rng, monkeypatch):
    # The split among the sheets and the per-sheet least squares in C (one pass over each
    # row's points, the Jacobian from the graph kernel) against the numpy passes (the
    # Jacobian as differences of residuals): the same fit to rounding.
    model = build_model(name)
    kernels = model_kernels(model)
    assert kernels.compiled
    rows = _rows(rng, model.dim, model.s, m=24)
    q, w = _padded(rows, 7)
    length = rng.uniform(0.5, 2.0, len(rows))
    for side in (1, -1):
        rot, x0 = initial_guesses(model, q, w, length=length, side=side, kernels=kernels)
        with monkeypatch.context() as mp:
            _without_linear_c(mp)
            rot_np, x_np = initial_guesses(model, q, w, length=length, side=side,
                                           kernels=kernels)  # fmt: skip
        np.testing.assert_array_equal(rot, rot_np)
        np.testing.assert_allclose(x0, x_np, rtol=0, atol=1e-12)


def test_compiled_split_is_the_numpy_split(rng):
    from mmcsa_sym.initial import KMEANS_ITER, KPLANES_ITER, _split_rows
    from mmcsa_sym.symbolic import frame_vectors

    kernels = model_kernels("two-planes")
    rows = _rows(rng, 3, 3, m=30)
    q, w = _padded(rows, 5)
    rot = np.linalg.qr(rng.normal(size=(len(rows), 3, 3)))[0]
    frame = np.array(frame_vectors(np.eye(3)[-1]))
    qr, design, assign, redo = kernels.linear_split(q, w, rot, frame, 3, KMEANS_ITER,
                                                    KPLANES_ITER)  # fmt: skip
    qr_np, design_np, assign_np = _split_rows(q, w, rot, frame, 3, None)  # numpy alone
    assert not redo.any()
    np.testing.assert_allclose(qr, qr_np, rtol=0, atol=1e-15)
    np.testing.assert_allclose(design, design_np, rtol=0, atol=1e-15)
    real = w > 0
    np.testing.assert_array_equal(assign[real], assign_np[real])


def test_a_singular_compiled_fit_is_redone_by_numpy(rng, monkeypatch):
    # Row 1 has 38 points on one sheet and 2 on the other, which side = -1 makes the
    # anchored one: its plane fit is singular in C, and that row alone gets numpy's fit (the
    # others keep the C one).
    import mmcsa_sym.initial as initial

    model = build_model("two-planes")
    kernels = model_kernels(model)
    rows = _rows(rng, 3, 2, m=4)
    uv = rng.uniform(-0.5, 0.5, (40, 2))
    z = np.where(np.arange(40) < 38, -0.15, 0.0) + 1e-3 * rng.normal(size=40)
    rows[1] = (np.column_stack([uv, z]), np.ones(40))
    q, w = _padded(rows)
    calls = []
    real_fit = initial._fit_order

    def spy(*args, **kwargs):
        out = real_fit(*args, **kwargs)
        calls.append(out)
        return out

    monkeypatch.setattr(initial, "_fit_order", spy)
    _, x0 = initial_guesses(model, q, w, length=np.ones(4), side=-1, kernels=kernels)
    assert len(calls) == 1 and calls[0].shape == (1, model.n_variables)
    np.testing.assert_array_equal(x0[1], calls[0][0])
    # The other rows as numpy fits them. (Not row 1: its fit is singular to rounding, and the
    # rounding of its split's coordinates, C's or numpy's, decides its digits.)
    _without_linear_c(monkeypatch)
    _, x_np = initial_guesses(model, q, w, length=np.ones(4), side=-1, kernels=kernels)
    np.testing.assert_allclose(x0[[0, 2, 3]], x_np[[0, 2, 3]], rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", ["two-planes", "two-paraboloids", "plane-paraboloid"])
def test_compiled_least_squares_with_empty_clusters_are_numpys(name, rng):
    # The membership rule: a sheet whose cluster has no weight fits every point. Row 0 leaves
    # the anchored cluster empty, row 1 another one, row 2 has no real point at all (its fit is
    # singular and handed back), row 3 is whole.
    from mmcsa_sym.initial import RIDGE_ITER, _fit_order, _ksum
    from mmcsa_sym.symbolic import frame_vectors

    model = build_model(name)
    kernels = model_kernels(model)
    s, d = model.s, model.dim
    rows = _rows(rng, d, s, m=4)
    q, w = _padded(rows)
    w[2] = 0.0
    m, size, _ = q.shape
    frame = np.array(frame_vectors(np.eye(d)[-1]))
    design = np.concatenate([np.ones((m, size, 1)), np.matmul(q, frame.T)], axis=2)
    assign = (q[:, :, -1] > np.median(q[:, :, -1], axis=1, keepdims=True)).astype(np.int64)
    assign[0] = 1  # cluster 0 (the anchored sheet's) empty
    assign[1] = 0  # cluster 1 empty
    length = np.ones(m)
    for order in ([0, 1], [1, 0]):
        order = np.array(order)
        x0, redo = kernels.linear_fit(design, q, w, assign, order, frame, length, 1e-8,
                                      RIDGE_ITER)  # fmt: skip
        assert list(redo) == [False, False, True, False]
        members = assign[:, :, None] == np.arange(s)
        members = members | (_ksum(members * w[:, :, None]) <= 0)[:, None, :]
        ref = _fit_order(model, design, q[:, :, -1], q, w, members, order, frame, length,
                         kernels, 1e-8)  # fmt: skip
        np.testing.assert_allclose(x0[[0, 1, 3]], ref[[0, 1, 3]], rtol=0, atol=1e-12)


def test_compiled_kplanes_counts_only_weighted_points(rng):
    # Cluster 1 holds two real points and many of zero weight: too small for a plane
    # (3 coefficients) in C as in numpy, so the row keeps its initial split.
    from mmcsa_sym.initial import KPLANES_ITER, _cluster_sheets_batch

    design, heights, w = _clustered_rows(rng, 1, 2, size=60)
    k = int(np.count_nonzero(w[0]))
    init = np.zeros((1, 60), dtype=np.int64)
    init[0, :2] = 1
    init[0, k:] = 1  # the padding
    clusters, _ = model_kernels("two-planes").kplanes(design, heights, w, init, 2, KPLANES_ITER)
    np.testing.assert_array_equal(clusters, init)
    np.testing.assert_array_equal(_cluster_sheets_batch(design, heights, w, init, 2), init)


def test_compiled_kplanes_refuses_clusters_out_of_range(rng):
    design, heights, w = _clustered_rows(rng, 2, 2, size=30)
    init = np.zeros((2, 30), dtype=np.int64)
    init[1, 3] = 2
    with pytest.raises(ValueError, match=r"clusters 0\.\.1"):
        model_kernels("two-planes").kplanes(design, heights, w, init, 2, 20)


def test_gram_of_an_empty_batch():
    a, b, w = np.zeros((0, 5, 3)), np.zeros((0, 5, 4)), np.zeros((0, 5))
    assert _gram(a, b, w).shape == (0, 3, 4)
    assert _gram(np.zeros((2, 0, 3)), np.zeros((2, 0, 4)), np.zeros((2, 0))).shape == (2, 3, 4)
