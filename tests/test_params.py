"""The parameter table (mmcsa_sym.params) is the single source of MMCSA's parameters (issue 13)."""

from __future__ import annotations

import inspect
from pathlib import Path

import numpy as np
import pytest

from mmcsa_sym import MMCSA, load_model
from mmcsa_sym.errors import InputError
from mmcsa_sym.params import PARAMETERS, PARAMS, describe, validate_params


def test_the_signature_of_mmcsa_is_the_table():
    sig = inspect.signature(MMCSA.__init__).parameters
    names = [n for n in sig if n != "self"]
    assert names == [p.name for p in PARAMETERS]
    for p in PARAMETERS:
        assert sig[p.name].default == p.default, p.name
        assert f"\n    {p.name} :" in MMCSA.__doc__, p.name  # documented
    assert set(MMCSA._parameter_constraints) == set(PARAMS)


def test_string_options_are_the_registries():
    from mmcsa_sym.estimator import EXECUTORS, SOLVERS
    from mmcsa_sym.initial import INIT_SCHEMES
    from mmcsa_sym.neighbourhoods import WEIGHTS

    assert set(PARAMS["weight"].constraints[0].options) == set(WEIGHTS)
    assert set(PARAMS["init"].constraints[0].options) == set(INIT_SCHEMES)
    from mmcsa_sym.local.registry import backend_names

    assert set(SOLVERS) == set(backend_names()) and set(EXECUTORS) == {"processes", "dask"}
    assert set(PARAMS["solver"].constraints[0].options) == set(backend_names())


def test_the_defaults_are_valid():
    validate_params({p.name: p.default for p in PARAMETERS})


GOOD = {
    "model": ["auto", Path("models/two-planes.toml"), load_model("two-lines")],
    "radius_factor": [0.5, 3, np.float32(2.0)],
    "refine": [0, 5, np.int64(2)],
    "max_neighbours": [16, 4096, None],
    "thickness": [0.1, "global", "local", None],
    "radius": [0.05, "adaptive", None],
    "fallback": [False, np.bool_(True)],
    "n_jobs": [1, 8],
    "executor": [None, "dask", "processes", map],
    "nlpsol_opts": [None, {"ipopt.max_iter": 5}],
    "selection": [None, {"s_max": 2}],
    "mesh_spacing": [None, 0.01],
    "min_thickness": [None, 1e-3],
    "mesh": [False, np.bool_(True)],
}
BAD = {
    "model": [3, None],
    "radius_factor": [0, -1.0, float("nan"), float("inf"), "2.5", True, None],
    "weight": ["gaussian", None],
    "solver": ["scipy"],
    "init": ["random"],
    "refine": [-1, 1.0, True],
    "max_neighbours": [15, 100.0],
    "spacing": [0.0, -0.1, "auto"],
    "thickness": [0, -1.0, "mean"],
    "radius": [0, -0.1, "lepski"],
    "fallback": [1, "yes", None],
    "n_jobs": [0, 2.0, None],
    "executor": ["threads", 3],
    "nlpsol_opts": [[("a", 1)], "max_iter=5"],
    "fit_sheets": [0],
    "progress": [None],
    "selection": ["auto"],
    "mesh_spacing": [0, "half"],
    "min_thickness": [-1e-3],
    "mesh": [1, None],
}


@pytest.mark.parametrize(("name", "value"), [(k, v) for k, vs in GOOD.items() for v in vs])
def test_validate_accepts(name, value):
    validate_params({name: value})


@pytest.mark.parametrize(("name", "value"), [(k, v) for k, vs in BAD.items() for v in vs])
def test_validate_rejects_with_one_wording(name, value):
    want = describe(PARAMS[name].constraints)
    with pytest.raises(InputError) as info:
        validate_params({name: value})
    assert str(info.value) == (
        f"The {name!r} parameter of MMCSA must be {want}. Got {value!r} instead."
    )


def test_fit_validates_with_the_table(rng):
    pts = rng.normal(size=(60, 3))
    with pytest.raises(InputError, match="'mesh_spacing' parameter of MMCSA must be a number > 0"):
        MMCSA(mesh_spacing=-1.0).fit(pts)
    with pytest.raises(InputError, match="'n_jobs' parameter of MMCSA must be an integer >= 1"):
        MMCSA(n_jobs=0).fit(pts)


def test_unknown_names_are_named():
    with pytest.raises(InputError, match="Invalid parameter 'radii' for estimator MMCSA"):
        validate_params({"radii": 1.0})
