"""MMCSA keeps scikit-learn's estimator contract (issue 13), checked with scikit-learn itself."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.model_selection import GridSearchCV
from sklearn.pipeline import Pipeline
from sklearn.preprocessing import FunctionTransformer

from mmcsa_sym import MMCSA
from mmcsa_sym.bench.datasets import plane_pair
from mmcsa_sym.bench.metrics import label_accuracy, target_error
from mmcsa_sym.errors import FitError, InputError, NotFittedError
from mmcsa_sym.fitting import SheetFitError
from mmcsa_sym.params import PARAMETERS


@pytest.fixture(scope="module")
def data():
    return plane_pair(n=2000, noise_fraction=0.1, seed=3)


@pytest.fixture(scope="module")
def fitted(data):
    return MMCSA("two-planes", fit_sheets=True).fit(data.points, references=data.references)


def test_get_params_deep_and_shallow_are_every_parameter():
    est = MMCSA("auto", radius_factor=2.0, selection={"s_max": 2})
    names = [p.name for p in PARAMETERS]
    for deep in (True, False):
        params = est.get_params(deep=deep)
        assert list(params) == names
    assert est.get_params()["radius_factor"] == 2.0
    assert est.get_params()["selection"] == {"s_max": 2}
    assert MMCSA().get_params() == {p.name: p.default for p in PARAMETERS}


def test_set_params_returns_self_and_rejects_unknown_names():
    est = MMCSA()
    assert est.set_params(radius_factor=3.0, solver="ipopt") is est
    assert est.radius_factor == 3.0 and est.solver == "ipopt"
    with pytest.raises(InputError, match="Invalid parameter 'radii'"):
        est.set_params(radii=1.0)
    # Values are checked by fit, as in scikit-learn: set_params stores whatever it is given.
    est.set_params(radius_factor=-1.0)
    with pytest.raises(InputError, match="'radius_factor' parameter of MMCSA must be a number > 0"):
        est.fit(np.random.default_rng(0).normal(size=(50, 3)))


def test_clone_copies_parameters_not_fitted_state(fitted):
    twin = clone(fitted)
    assert type(twin) is MMCSA and twin is not fitted
    assert twin.get_params() == fitted.get_params()
    assert not hasattr(twin, "labels_") and hasattr(fitted, "labels_")
    custom = MMCSA("auto", selection={"s_max": 2, "families": ["plane"]}, nlpsol_opts={"a": 1})
    twin = clone(custom)
    assert twin.selection == custom.selection and twin.selection is not custom.selection


def test_repr_shows_the_parameters_that_differ_from_their_defaults():
    assert repr(MMCSA()) == "MMCSA()"
    assert repr(MMCSA("two-planes", radius_factor=2.5)) == "MMCSA()"
    assert repr(MMCSA("auto", refine=0, fallback=False)) == (
        "MMCSA(model='auto', refine=0, fallback=False)"
    )
    assert repr(MMCSA(thickness=0.02)) == "MMCSA(thickness=0.02)"


def test_not_fitted_error_before_fit():
    est = MMCSA()
    assert issubclass(NotFittedError, AttributeError) and issubclass(NotFittedError, ValueError)
    assert not issubclass(NotFittedError, InputError)
    with pytest.raises(NotFittedError, match="call fit first"):
        est.summary()
    for name in ("labels_", "targets_", "n_failed_", "nit_", "step_", "fallback_steps_"):
        with pytest.raises(NotFittedError, match="call fit first"):
            getattr(est, name)
        assert not hasattr(est, name)
    with pytest.raises(AttributeError) as info:
        est.no_such_attribute  # noqa: B018
    assert not isinstance(info.value, NotFittedError)


def test_fit_predict_is_fit_then_labels(data, fitted):
    labels = MMCSA("two-planes").fit_predict(data.points, references=data.references)
    np.testing.assert_array_equal(labels, fitted.labels_)
    assert label_accuracy(labels, data.side) > 0.99


def test_pickle_round_trip_keeps_the_fit(data, fitted):
    back = pickle.loads(pickle.dumps(fitted))
    assert back.get_params() == fitted.get_params()
    for name in ("labels_", "targets_", "normals_", "status_", "nit_", "step_"):
        np.testing.assert_array_equal(getattr(back, name), getattr(fitted, name))
    assert back.fallback_steps_ == fitted.fallback_steps_
    for a, b in zip(back.sheets_, fitted.sheets_, strict=True):
        np.testing.assert_array_equal(a.sample(), b.sample())
        np.testing.assert_array_equal(a.mesh.faces, b.mesh.faces)
        q = a.mesh.vertices[:50]
        np.testing.assert_array_equal(a.distance(q), b.distance(q))
    assert back.summary()["counts"] == fitted.summary()["counts"]


def test_fitted_attributes_are_documented(fitted):
    doc = MMCSA.__doc__
    attrs = [k for k in vars(fitted) if k.endswith("_") and not k.startswith("_")]
    assert "nit_" in attrs and "step_" in attrs and "fallback_steps_" in attrs
    for name in [*attrs, "n_failed_"]:
        assert f"\n    {name} :" in doc, name


def _translate(points, by):
    return points + by


def test_pipeline_runs_the_estimator_on_the_transformed_points(data):
    # scikit-learn passes y=None where fit takes references: automatic references here.
    shift = np.array([10.0, -3.0, 7.0])
    pipe = Pipeline(
        [
            ("shift", FunctionTransformer(_translate, kw_args={"by": shift})),
            ("mmcsa", MMCSA("two-planes", fit_sheets=False)),
        ]
    )
    labels = pipe.fit_predict(data.points)
    direct = MMCSA("two-planes", fit_sheets=False).fit(data.points + shift)
    np.testing.assert_array_equal(labels, direct.labels_)
    np.testing.assert_array_equal(pipe.named_steps["mmcsa"].targets_, direct.targets_)
    assert label_accuracy(labels, data.side) > 0.99
    np.testing.assert_array_equal(pipe.fit(data.points)[-1].labels_, labels)


def test_grid_search_over_radius_factor(data):
    # One split (train = test = the whole cloud), scored by the target error against the
    # truth: GridSearchCV must clone, set radius_factor, fit, score and refit the best,
    # with the scores of fits made here directly.
    everything = np.arange(len(data.points))
    grid = [1.0, 2.5, 5.0]

    def score(est, points=None, y=None):
        return -target_error(est.targets_, data, success=est.success_)

    search = GridSearchCV(
        MMCSA("two-planes", fit_sheets=False),
        {"radius_factor": grid},
        scoring=score,
        cv=[(everything, everything)],
    )
    search.fit(data.points, references=data.references)
    direct = [
        MMCSA("two-planes", radius_factor=r, fit_sheets=False).fit(
            data.points, references=data.references
        )
        for r in grid
    ]
    expected = [score(est) for est in direct]
    np.testing.assert_allclose(search.cv_results_["mean_test_score"], expected, rtol=1e-12)
    best = int(np.argmax(expected))
    assert search.best_params_ == {"radius_factor": grid[best]}
    assert isinstance(search.best_estimator_, MMCSA)
    np.testing.assert_array_equal(search.best_estimator_.labels_, direct[best].labels_)
    # Larger neighbourhoods average more of the noise away on flat walls.
    assert expected[2] > expected[0]


def test_a_sheet_fit_failure_is_not_bad_input():
    assert issubclass(SheetFitError, FitError) and not issubclass(SheetFitError, InputError)
    assert issubclass(SheetFitError, ValueError)
