"""CLI-API parity: the options of ``fit`` and ``demo`` are the estimator's parameter table."""

from __future__ import annotations

import argparse

import pytest

from mmcsa_sym.cli import _estimator, build_parser, main
from mmcsa_sym.params import PARAMETERS


def _subparser(name: str) -> argparse.ArgumentParser:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[name]


def _actions(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    return {a.dest: a for a in parser._actions}


def test_every_parameter_has_a_flag():
    assert all(p.flags for p in PARAMETERS)


@pytest.mark.parametrize("command", ["fit", "demo"])
def test_every_parameter_is_a_flag_with_the_same_default_and_help(command):
    sub = _subparser(command)
    actions = _actions(sub)
    for p in PARAMETERS:
        action = actions[p.name]
        assert set(p.flags) <= set(action.option_strings), p.name
        assert p.help in action.help, p.name
        if command == "fit" and p.name == "model":
            assert action.required  # fit names its model; demo has the default
        else:
            assert action.default == p.default, p.name
    defaults = vars(sub.parse_args([] if command == "demo" else ["x.xyz", "--model", "m"]))
    for p in PARAMETERS:
        if not (command == "fit" and p.name == "model"):
            assert defaults[p.name] == p.default, p.name


def test_workers_and_jobs_are_one_option():
    sub = _subparser("fit")
    action = _actions(sub)["n_jobs"]
    assert {"--workers", "--jobs"} <= set(action.option_strings)
    for flag in ("--workers", "--jobs"):
        args = sub.parse_args(["x.xyz", "--model", "m", flag, "3"])
        assert args.n_jobs == 3


def test_the_flags_reach_the_estimator():
    argv = [
        "x.xyz", "--model", "two-lines", "--radius-factor", "3.5", "--weight", "inverse-square",
        "--solver", "ipopt", "--init", "paper", "--refine", "0", "--max-neighbours", "none",
        "--spacing", "0.1", "--thickness", "local", "--radius", "adaptive",
        "--no-fallback", "--jobs", "2",
        "--executor", "processes", "--nlpsol-opts", '{"ipopt.max_iter": 7}', "--no-fit-sheets",
        "--progress", "--mesh-spacing", "0.01", "--min-thickness", "0.002", "--no-mesh",
    ]  # fmt: skip
    args = _subparser("fit").parse_args(argv)
    got = _estimator(args, args.model).get_params()
    assert got == {
        "model": "two-lines",
        "radius_factor": 3.5,
        "weight": "inverse-square",
        "solver": "ipopt",
        "init": "paper",
        "refine": 0,
        "max_neighbours": None,
        "spacing": 0.1,
        "thickness": "local",
        "radius": "adaptive",
        "fallback": False,
        "n_jobs": 2,
        "executor": "processes",
        "nlpsol_opts": {"ipopt.max_iter": 7},
        "fit_sheets": False,
        "progress": True,
        "selection": None,
        "mesh_spacing": 0.01,
        "min_thickness": 0.002,
        "mesh": False,
    }
    quiet = _subparser("fit").parse_args([*argv, "--quiet"])
    assert _estimator(quiet, "two-lines").progress is False


def test_selection_json_and_shortcuts_merge():
    args = _subparser("fit").parse_args(
        ["x.xyz", "--model", "auto", "--selection", '{"n_pool": 3, "s_max": 3}', "--s-max", "2"]
    )
    assert _estimator(args, "auto").selection == {"n_pool": 3, "s_max": 2}


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (["--thickness", "thick"], ["--thickness", "'global', 'local' or none", "'thick'"]),
        (["--jobs", "0"], ["--workers/--jobs", "an integer >= 1"]),
        (["--nlpsol-opts", "{a"], ["--nlpsol-opts", "a JSON object"]),
        (["--selection", '{"s_max": 2}'], ["--selection", "only meaningful with --model auto"]),
        (["--max-neighbours", "8"], ["--max-neighbours", "an integer >= 16 or none"]),
    ],
)
def test_bad_values_are_one_line_naming_the_flag(tmp_path, capsys, argv, words):
    cloud = tmp_path / "c.xyz"
    cloud.write_text("0 0 0\n1 0 0\n0 1 0\n1 1 1\n")
    argv = ["fit", str(cloud), "--model", "two-planes", "--out", str(tmp_path / "o"), *argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    for w in words:
        assert w in err
    assert not (tmp_path / "o").exists()
