"""The surface stage's relabelling: rounds on the balls' points only give every point's labels."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from mmcsa_sym.bench.datasets import plane_pair
from mmcsa_sym.jets import fit_jets
from mmcsa_sym.neighbourhoods import padded_weights
from mmcsa_sym.surfaces import jet_labels, sheet_surfaces


def _relabel_every_point(points, labels, references, normals, targets, index, weights, radius,
                         rounds=10):  # fmt: skip
    """The loop as it was: every point relabelled in every round."""
    ok_t = np.isfinite(targets).all(axis=2)
    jets = fit_jets(points, labels, references, normals, index, weights, 2, radius, present=ok_t)
    wall = float(np.nanmedian(np.diff(np.einsum("isd,id->is", targets, normals), axis=1)))
    for _ in range(rounds):
        sigma = float(np.nanmedian(jets.sigma))
        new = jet_labels(jets, points, labels, radius, max_offset=0.5 * wall + 4.0 * sigma)
        if np.array_equal(new, labels):
            break
        labels = new
        jets = fit_jets(points, labels, references, normals, index, weights, 2, radius,
                        present=ok_t)  # fmt: skip
    return labels


def test_relabelling_the_balls_points_gives_the_labels_of_relabelling_every_point(rng):
    data = plane_pair(n=6000, noise_fraction=0.35, grid=5, seed=11)
    points = data.points
    refs = data.references
    m = len(refs)
    normals = np.tile([0.0, 0.0, 1.0], (m, 1))
    half = 0.5 * data.offset
    targets = refs[:, None, :] + np.array([-half, half])[None, :, None] * normals[:, None, :]
    radius = np.full(m, 0.2)
    balls = cKDTree(points).query_ball_point(refs, radius)
    # Thinned balls: most points are in no ball's index, as with max_neighbours on a big cloud.
    index = np.full((m, 80), -1)
    for i, b in enumerate(balls):
        pick = rng.choice(b, size=min(80, len(b)), replace=False)
        index[i, : len(pick)] = np.sort(pick)
    count = np.count_nonzero(index >= 0, axis=1)
    weights = padded_weights("gauss", points[np.maximum(index, 0)], refs, count)
    assert np.unique(index[index >= 0]).size < 0.6 * len(points)
    # Start from the labels of the side a point is on, with 10 % flipped: work for the rounds.
    labels = (points[:, 2] > refs[0, 2]).astype(np.int64)  # the references are midway
    flip = rng.random(len(points)) < 0.1
    labels[flip] = 1 - labels[flip]
    want = _relabel_every_point(points, labels.copy(), refs, normals, targets, index, weights,
                                radius)  # fmt: skip
    got = sheet_surfaces(points, labels.copy(), refs, normals, targets, index, weights,
                         np.full(m, 0.03), radius, kind="surface", degree=1, spacing=None,
                         center=np.zeros(3), scale=1.0, mesh=False)  # fmt: skip
    assert np.array_equal(got.labels, want)
    assert np.mean(got.labels == data.side) > 0.9  # and the rounds did their work
