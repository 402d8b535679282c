"""The C loops of the kernel library that are not kernels of the model (rho of (4), the Gauss
weights, the batched Cholesky solve) against their numpy references."""

import numpy as np
import pytest

from mmcsa_sym.local.kernels import model_kernels
from mmcsa_sym.local.stage import padded_rho_of, padded_weights_of
from mmcsa_sym.neighbourhoods import padded_rho, padded_weights


@pytest.fixture(scope="module")
def kernels():
    k = model_kernels("two-planes", compiled=True)
    if k.half_mean_distance(np.zeros((1, 2, 3)), np.array([2])) is None:
        pytest.skip("no C compiler: the numpy references are what runs")
    return k


def _padded(rng, m, size, dim, count):
    pts = rng.normal(size=(m, size, dim))
    for j in range(m):
        pts[j, count[j]:] = 0.0
    return pts


@pytest.mark.parametrize("dim", [2, 3])
def test_half_mean_distance_matches_pdist(kernels, dim):
    rng = np.random.default_rng(3)
    # Every remainder of the four-wide SIMD loop (counts 0-9) and full balls.
    count = np.concatenate([np.arange(10), rng.integers(150, 241, 20)])
    pts = _padded(rng, len(count), 240, dim, count)
    got = kernels.half_mean_distance(pts, count)
    want = padded_rho(pts, count)
    np.testing.assert_allclose(got, want, rtol=1e-14, atol=0)
    assert np.all(got[:2] == 0.0)
    # A row does not depend on its batch or on its padding.
    alone = kernels.half_mean_distance(pts[25:26, : count[25]], count[25:26])
    assert alone[0] == got[25]


def _rho_in_the_loops_order(pts: np.ndarray) -> float:
    """rho of one ball summed as the C loop sums it, in Python floats (IEEE doubles).

    For every point i, the distances to the points l < i in groups of four go to four partial
    sums (l mod 4 within each group), combined as (s0 + s2) + (s1 + s3); the rest are added
    one by one. The SSE2 loop (two lanes, twice) and the AVX2 loop (four lanes) both sum so.
    """
    import math

    k, dim = pts.shape
    total = 0.0
    for i in range(1, k):
        acc = [0.0, 0.0, 0.0, 0.0]
        lo = 0
        while lo + 4 <= i:
            for lane in range(4):
                s = 0.0
                for c in range(dim):
                    t = float(pts[i, c]) - float(pts[lo + lane, c])
                    s += t * t
                acc[lane] += math.sqrt(s)
            lo += 4
        row = (acc[0] + acc[2]) + (acc[1] + acc[3])
        for l_ in range(lo, i):
            s = 0.0
            for c in range(dim):
                t = float(pts[i, c]) - float(pts[l_, c])
                s += t * t
            row += math.sqrt(s)
        total += row
    return total / (k * (k - 1)) if k > 1 else 0.0


@pytest.mark.parametrize("dim", [2, 3])
def test_half_mean_distance_is_the_same_bits_on_every_simd_path(kernels, dim):
    # Whichever loop this processor runs (AVX2, SSE2 or plain C), rho is the sum in one fixed
    # order, so a fit does not depend on the machine's vector unit.
    rng = np.random.default_rng(5)
    count = np.array([0, 1, 2, 3, 4, 5, 7, 8, 9, 61, 130])
    pts = _padded(rng, len(count), 130, dim, count)
    got = kernels.half_mean_distance(pts, count)
    want = [_rho_in_the_loops_order(pts[j, : count[j]]) for j in range(len(count))]
    assert got.tolist() == want


def test_rho_of_large_balls_takes_the_subsample_rule(kernels):
    rng = np.random.default_rng(4)
    count = np.array([2500, 30])
    pts = _padded(rng, 2, 2500, 3, count)
    np.testing.assert_allclose(padded_rho_of("two-planes", pts, count), padded_rho(pts, count),
                               rtol=1e-14)  # fmt: skip


def _weights_case(rng):
    m, size = 40, 60
    count = rng.integers(1, size + 1, m)
    count[0] = 1
    pts = _padded(rng, m, size, 3, count)
    centers = 0.1 * rng.normal(size=(m, 3))
    rho = rng.uniform(0.3, 2.0, m)
    rho[3], rho[4] = 0.0, np.nan  # uniform weights
    normals = rng.normal(size=(m, 3))
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    normals[5] = np.nan  # the 3-D distance for this row
    return pts, centers, count, rho, normals


@pytest.mark.parametrize("tangential", [False, True])
@pytest.mark.parametrize("scaled", [False, True])
def test_gauss_weights_match_numpy(kernels, tangential, scaled):
    rng = np.random.default_rng(5)
    pts, centers, count, rho, normals = _weights_case(rng)
    normals = normals if tangential else None
    scale = rng.uniform(0.5, 2.0, len(count)) if scaled else None
    got = kernels.gauss_weights(pts, centers, count, rho, normals, scale)
    ref_pts = pts if scale is None else pts * scale[:, None, None]
    want = padded_weights("gauss", ref_pts, centers, count, rho=rho, normals=normals)
    # exp of the C library against numpy's: the last bits may differ.
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-300)
    real = np.arange(pts.shape[1])[None, :] < count[:, None]
    assert np.all(got[~real] == 0.0)
    np.testing.assert_allclose(got.sum(axis=1), 1.0, rtol=1e-14)
    assert np.all(got[3, : count[3]] == 1.0 / count[3])
    assert np.all(got[4, : count[4]] == 1.0 / count[4])
    if tangential:
        # Row 5's normal is not finite: its weights are those of the 3-D distance.
        plain = kernels.gauss_weights(pts[5:6], centers[5:6], count[5:6], rho[5:6],
                                      None, None if scale is None else scale[5:6])  # fmt: skip
        np.testing.assert_array_equal(got[5], plain[0])


def test_gauss_weights_of_an_empty_row_are_zero(kernels):
    w = kernels.gauss_weights(np.zeros((2, 3, 3)), np.zeros((2, 3)), np.array([0, 2]),
                              np.array([1.0, 1.0]))  # fmt: skip
    np.testing.assert_array_equal(w[0], 0.0)
    np.testing.assert_allclose(w[1], [0.5, 0.5, 0.0])


def test_padded_weights_of_without_the_library_is_numpy():
    rng = np.random.default_rng(6)
    pts, centers, count, rho, normals = _weights_case(rng)
    scale = rng.uniform(0.5, 2.0, len(count))
    got = padded_weights_of("two-planes", "gauss", pts, centers, count, rho, normals=normals,
                            scale=scale, compiled=False)  # fmt: skip
    want = padded_weights("gauss", pts * scale[:, None, None], centers, count, rho=rho,
                          normals=normals)  # fmt: skip
    np.testing.assert_array_equal(got, want)
    inv = padded_weights_of("two-planes", "inverse-square", pts, centers, count, rho)
    np.testing.assert_array_equal(inv, padded_weights("inverse-square", pts, centers, count,
                                                      rho=rho))  # fmt: skip


def test_cholesky_solve_matches_the_numpy_test_and_solve(kernels):
    from mmcsa_sym.local.newton import _EIG_FLOOR, _positive_definite

    rng = np.random.default_rng(7)
    m, k = 60, 5
    root = rng.normal(size=(m, k, k))
    a = root @ root.transpose(0, 2, 1) + 0.1 * np.eye(k)
    a[1] = -a[1]  # negative definite
    a[2] = np.diag([1.0, 1.0, 1e-14, 1.0, 1.0])  # below the margin
    a[3, 0, 0] = np.nan
    a[4] = np.diag([1.0, 1.0, 1.0, 1.0, -1e-3])  # indefinite in the last pivot
    v = rng.normal(size=(k, 2))
    a[5] = v @ v.T  # semidefinite, rank 2
    b = rng.normal(size=(m, k))
    ok, x = kernels.cholesky_solve(a, b, _EIG_FLOOR)
    np.testing.assert_array_equal(ok, _positive_definite(a))
    assert not ok[1:6].any() and ok[6:].all()
    np.testing.assert_allclose(x[ok], np.linalg.solve(a[ok], b[ok][:, :, None])[:, :, 0],
                               rtol=1e-10, atol=1e-12)  # fmt: skip
    assert np.all(np.isnan(x[~ok]))


@pytest.mark.parametrize("dim", [2, 3])
def test_weighted_cov_matches_numpy(kernels, dim):
    rng = np.random.default_rng(8)
    count = np.array([1, 2, 7, 60, 60])
    q = _padded(rng, len(count), 60, dim, count)
    w = np.where(np.arange(60)[None, :] < count[:, None], rng.uniform(0.0, 1.0, (5, 60)), 0.0)
    w[3, 5] = 0.0  # a zero weight inside a row
    got = kernels.weighted_cov(q, w, count)
    for j, k in enumerate(count):
        c = np.sum(w[j, :k, None] * q[j, :k], axis=0) / w[j, :k].sum()
        dq = q[j, :k] - c
        np.testing.assert_allclose(got[j], (dq * w[j, :k, None]).T @ dq, rtol=1e-13, atol=1e-15)
    assert kernels.weighted_cov(np.zeros((1, 2, 9)), np.ones((1, 2)), np.array([2])) is None


def test_power_sums_match_numpy(kernels):
    rng = np.random.default_rng(9)
    q = rng.normal(size=(50, 3))
    lo, hi = np.array([0, 10, 10, 30]), np.array([10, 10, 30, 50])  # one model of no points
    for w in (rng.uniform(size=50), rng.uniform(size=(50, 2))):
        ws = w if w.ndim == 1 else w.sum(axis=1)
        for power in (1, 2, 3):
            want = [np.sum(ws[a:b] * np.sum(q[a:b] ** 2, axis=1) ** power)
                    for a, b in zip(lo, hi, strict=True)]
            np.testing.assert_allclose(kernels.power_sums(lo, hi, q, w, power), want, rtol=1e-13)


def test_gauss_weights_check_their_shapes(kernels):
    pts, centers, count = np.zeros((2, 3, 3)), np.zeros((2, 3)), np.array([3, 2])
    with pytest.raises(ValueError, match="rho"):
        kernels.gauss_weights(pts, centers, count, None)
    with pytest.raises(ValueError, match="normals"):
        kernels.gauss_weights(pts, centers, count, np.ones(2), normals=np.ones(3))
    with pytest.raises(ValueError, match="count must be"):
        kernels.gauss_weights(pts, centers, np.array([4, 2]), np.ones(2))


def test_padded_weights_of_without_rho_takes_the_papers(kernels):
    rng = np.random.default_rng(10)
    pts, centers, count, _, _ = _weights_case(rng)
    got = padded_weights_of("two-planes", "gauss", pts, centers, count, None)
    np.testing.assert_allclose(got, padded_weights("gauss", pts, centers, count), rtol=1e-12)


def test_coinciding_neighbours_are_flagged_on_every_path():
    from mmcsa_sym.local.stage import _checks
    from mmcsa_sym.symbolic import build_model

    model = build_model("two-planes")
    rng = np.random.default_rng(12)
    m, k = 200, 30
    q = np.repeat(rng.uniform(-1, 1, (m, 1, 3)), k, axis=1)  # every row: one point k times
    w = rng.uniform(0.1, 1.0, (m, k))
    w /= w.sum(axis=1)[:, None]
    count, length = np.full(m, k), np.ones(m)
    for compiled in (False, None):
        status, detail = _checks(model, q, w, length, count, compiled)
        assert np.all(status >= 0) and set(detail) == {"the weighted neighbours coincide"}


def test_the_padded_loops_refuse_counts_beyond_their_rows(kernels):
    pts, count = np.zeros((2, 3, 3)), np.array([3, 4])
    with pytest.raises(ValueError, match="half_mean_distance: count must be"):
        kernels.half_mean_distance(pts, count)
    with pytest.raises(ValueError, match="weighted_cov: count must be"):
        kernels.weighted_cov(pts, np.ones((2, 3)), count)


@pytest.mark.parametrize("name", ["two-planes", "four-parabolas", "plane-paraboloid"])
def test_nearest_sheets_are_nearest_column_of_the_residuals(name):
    # The refit's assignment in one C pass (residuals and the nearest sheet of each point)
    # against the residuals kernel and initial.nearest_column, compiled and interpreted; ties
    # and NaN residuals take the first sheet, as np.argmin of the magnitudes.
    from mmcsa_sym.initial import nearest_column

    rng = np.random.default_rng(8)
    compiled = model_kernels(name, compiled=True)
    model = compiled.model
    m, size, d = 9, 40, model.dim
    count = np.array([0, 1, 5, 40, 39, 17, 40, 2, 33])
    q = rng.normal(size=(m * size, d)) * 0.3
    q[3 * size + 2] = np.nan  # a NaN point: every residual NaN, sheet 0
    x = rng.normal(size=(m, model.n_variables))
    x[8, -1] = np.nan  # the last sheet's residuals NaN: that sheet, as np.argmin
    x[4, : model.dim] = 0.0  # a row whose normal vanishes
    x[6] = x[6].round(0)  # integer parameters: ties between sheets
    q[6 * size : 7 * size] = q[6 * size : 7 * size].round(0)
    lo = np.arange(m, dtype=np.int64) * size
    hi = lo + count
    length = rng.uniform(0.5, 2.0, m)
    # One reference for both paths, from the compiled residuals (the interpreted path's
    # fallback takes its own, interpreted ones).
    want = np.full((m, size), -1, dtype=np.int64)
    want[np.arange(size)[None, :] < count[:, None]] = nearest_column(
        compiled.residuals(lo, hi, x, q, length))
    assert np.all(want[8, : count[8]] == model.s - 1)
    for kernels in (compiled, model_kernels(name, compiled=False)):
        np.testing.assert_array_equal(kernels.nearest_sheets(lo, hi, x, q, length, size), want)
    with pytest.raises(ValueError, match="more than size"):
        compiled.nearest_sheets(lo, hi, x, q, length, 30)


def test_sheet_weights_are_the_weights_of_each_sheets_points():
    rng = np.random.default_rng(9)
    assign = rng.integers(-1, 4, (7, 30))
    w = rng.random((7, 30))
    w[0, 0] = -0.0
    for compiled in (True, False):
        got = model_kernels("four-parabolas", compiled=compiled).sheet_weights(assign, w)
        want = np.where(assign[:, :, None] == np.arange(4), w[:, :, None], 0.0)
        np.testing.assert_array_equal(got, want)
        assert np.signbit(got).sum() == np.signbit(want).sum()


def test_prepare_is_the_numpy_preparation_to_the_last_bit():
    # The fused C pass of stage._prepare_padded against its numpy passes: q, w and L equal
    # bit for bit, with padding that holds garbage, a row without points, a row whose
    # weights sum to 0, a NaN point, coincident points (L = 0) and given scales.
    from mmcsa_sym.local.stage import _prepare_padded

    rng = np.random.default_rng(12)
    m, size, dim = 8, 30, 3
    points = rng.normal(size=(m, size, dim)) * 10.0 ** rng.integers(-6, 6, (m, 1, 1))
    refs = rng.normal(size=(m, dim))
    weights = rng.random((m, size))
    count = np.array([0, 1, 30, 17, 29, 5, 12, 30])
    weights[3] = 0.0
    points[4, 7, 1] = np.nan
    points[5] = refs[5]
    model = model_kernels("two-planes", compiled=True).model
    for scales in (None, rng.uniform(0.5, 2.0, m)):
        with np.errstate(invalid="ignore"):
            got, _, _ = _prepare_padded(model, refs, points, weights, count, scales, None)
            want, _, _ = _prepare_padded(model, refs, points, weights, count, scales, False)
        for a, b in ((got.q, want.q), (got.w, want.w), (got.length, want.length)):
            np.testing.assert_array_equal(a, b)
            assert np.array_equal(np.signbit(a), np.signbit(b))
        if scales is None:
            assert np.isnan(want.length[4]) and want.length[5] == 0.0


@pytest.mark.parametrize("name", ["two-planes", "four-parabolas"])
def test_sheet_counts_count_each_sheets_nearest_weighted_points(name):
    # The thin-sheet check's counts, in C and without the library, against numpy on the
    # compiled residuals: ties within the tolerance count for every tied sheet, NaN residuals
    # and unweighted points for none.
    rng = np.random.default_rng(13)
    kernels = model_kernels(name, compiled=True)
    model = kernels.model
    m, size = 7, 50
    count = np.array([0, 3, 50, 49, 20, 50, 11])
    q = rng.normal(size=(m * size, model.dim)) * 0.3
    w = rng.random(m * size)
    w[::4] = 0.0
    w[3 * size : 4 * size] = 0.0  # a model without weighted points
    q[2 * size + 5] = np.nan
    x = rng.normal(size=(m, model.n_variables))
    # The last two sheets coincide (two planes: the second's own parameters 0): ties.
    last, before = model.param_slices[-1], model.param_slices[-2]
    x[5, last] = x[5, before] if before.stop > before.start else 0.0
    lo = np.arange(m, dtype=np.int64) * size
    hi = lo + count
    length = np.ones(m)
    tol = 1e-9
    r = np.abs(kernels.residuals(lo, hi, x, q, length))
    owner = np.repeat(np.arange(m), count)
    wl = np.concatenate([w[lo[j] : hi[j]] for j in range(m)]) > 0
    with np.errstate(invalid="ignore"):
        low = np.min(r, axis=1)  # NaN where a residual is
        near = (r <= (low + tol)[:, None]) & wl[:, None]
    want = np.stack([np.bincount(owner[near[:, i]], minlength=m) for i in range(model.s)], 1)
    want_live = np.bincount(owner[wl], minlength=m) > 0
    assert not want_live[3] and want[5, -1] == want[5, -2] > 0
    for path in (kernels, model_kernels(name, compiled=False)):  # C, and its numpy fallback
        counts, live = path.sheet_counts(lo, hi, x, q, w, length, tol)
        np.testing.assert_array_equal(counts, want)
        np.testing.assert_array_equal(live, want_live)


def test_centred_cov_is_the_numpy_guess_moments_to_the_last_bit():
    from mmcsa_sym.initial import _gram, _ksum

    rng = np.random.default_rng(14)
    kernels = model_kernels("two-planes", compiled=True)
    q = rng.normal(size=(9, 40, 3)) * 10.0 ** rng.integers(-5, 5, (9, 1, 1))
    w = rng.random((9, 40))
    w[:, 31:] = 0.0  # padding
    w[2] = 0.0  # no weight: divided by 1
    w[3, ::3] = 0.0
    centroid, cov = kernels.centred_cov(q, w)
    wsum = _ksum(w)
    wn = w / np.where(wsum > 0, wsum, 1.0)[:, None]
    want_c = _ksum(wn[:, :, None] * q)
    dq = q - want_c[:, None, :]
    np.testing.assert_array_equal(centroid, want_c)
    np.testing.assert_array_equal(cov, _gram(dq, dq, wn, kernels))
