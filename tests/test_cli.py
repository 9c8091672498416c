"""The console script driven as a user drives it: ``python -m perfect_control ...`` in a subprocess.

Each subprocess costs an interpreter start and the package import, so one call
checks several things (exit code, printed text, every file written, parsed
back). Many small variants of bad options run in-process through ``main``,
which is the same code path minus the interpreter start.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import subprocess
import sys
import sysconfig
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from perfect_control import PerfectControl, paper_example, simulate
from perfect_control.cli.main import main, parse_controller_spec
from perfect_control.io.plant_files import load_plant
from perfect_control.io.results import read_trajectory

HAVE_QP = importlib.util.find_spec("perfect_control.qp.one_step") is not None
HAVE_MPC = importlib.util.find_spec("perfect_control.mpc.controller") is not None
needs_qp = pytest.mark.skipif(not HAVE_QP, reason="perfect_control.qp.one_step (OneStepQP) is not in this tree")
needs_mpc = pytest.mark.skipif(not (HAVE_QP and HAVE_MPC), reason="OneStepQP / MPC are not in this tree")

#: The trajectory files hold 17 significant digits: the law's run reads back bit for bit.
#: Against an independent run in this process the only difference would be the platform's
#: BLAS ordering in one product: 1e-14 covers it for these O(10) numbers.
RUN_TOL = 1e-14
#: Deadbeat outputs of the paper's examples: exact zeros up to rounding (as in the core tests).
DEADBEAT_TOL = 1e-12
#: OSQP-based controllers keep their bounds to the solver's primal tolerance (the package's
#: accurate defaults are far below this).
BOUND_TOL = 1e-6


def cli(*args, cwd=None) -> subprocess.CompletedProcess:
    env = {**os.environ, "MPLBACKEND": "Agg"}
    return subprocess.run(
        [sys.executable, "-m", "perfect_control", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd,
        env=env,
        timeout=300,
    )


def assert_image(path: Path, min_side: int = 200) -> None:
    """A non-empty PNG: right header, a real size, not one flat colour."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", path
    img = mpimg.imread(path)
    assert img.shape[0] >= min_side and img.shape[1] >= min_side and img.std() > 0.01, path


# ----------------------------------------------------------------------------- help and listing
SUBCOMMANDS = ["examples", "solvers", "diagnose", "simulate", "compare", "reproduce-paper"]


@pytest.mark.parametrize("command", [None, *SUBCOMMANDS])
def test_every_help_shows_an_example(command, capsys):
    argv = ["--help"] if command is None else [command, "--help"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "examples:" in text and "perfect-control " in text.split("examples:", 1)[1]


def test_module_help_and_console_script(tmp_path):
    out = cli("--help")
    assert out.returncode == 0 and "exit codes: 0 success, 1" in out.stdout
    for command in SUBCOMMANDS:
        assert command in out.stdout
    script = Path(sysconfig.get_path("scripts")) / ("perfect-control.exe" if os.name == "nt" else "perfect-control")
    if not script.exists():
        pytest.skip("the console script is not installed next to this interpreter")
    res = subprocess.run([str(script), "examples"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "paper-c" in res.stdout


def test_examples_lists_builtins_and_prints_an_editable_plant_file(tmp_path):
    out = cli("examples")
    assert out.returncode == 0 and out.stderr == ""
    lines = [line.split()[0] for line in out.stdout.splitlines() if line.startswith("  paper-")]
    assert lines == ["paper-a", "paper-b", "paper-c"]
    res = cli("examples", "--toml", "paper-c")
    assert res.returncode == 0
    path = tmp_path / "mine.toml"
    path.write_text(res.stdout)
    spec = load_plant(path)
    plant, x0 = paper_example("C")
    np.testing.assert_array_equal(spec.plant.B, plant.B)
    np.testing.assert_array_equal(spec.x0, x0)
    assert spec.plant.delay == 3


# ----------------------------------------------------------------------------- diagnose
def test_diagnose_prints_the_table_and_json_matches_numpy(tmp_path):
    out = cli("diagnose", "paper-c")
    assert out.returncode == 0
    for words in ("rank B, rank C, rank CB", "singular values of CB", "non-full rank", "Theorem 2", "deadbeat"):
        assert words in out.stdout
    res = cli("diagnose", "paper-b", "--json")
    assert res.returncode == 0
    doc = json.loads(res.stdout)
    plant, _ = paper_example("B")
    M = plant.C @ plant.B
    assert doc["rank_CB"] == np.linalg.matrix_rank(M) == 2
    np.testing.assert_allclose(doc["singular_values_CB"], np.linalg.svd(M, compute_uv=False), rtol=1e-12, atol=1e-15)
    assert doc["theorem_conditions"] is True and doc["deadbeat_steps"] == 2
    assert len(doc["closed_loop_poles"]) == plant.n + (plant.delay - 1) * plant.nu


# ----------------------------------------------------------------------------- simulate
def test_simulate_law_writes_a_csv_that_matches_the_library_and_a_figure(tmp_path):
    out = cli(
        "simulate",
        "paper-c",
        "--controller",
        "law",
        "--steps",
        9,
        "--out",
        "run.csv",
        "--plot",
        "run.png",
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr
    assert "wrote run.csv" in out.stdout and "wrote run.png" in out.stdout
    assert out.stderr == ""  # no progress bar when stderr is not a terminal
    with open(tmp_path / "run.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 10 and list(rows[0])[:4] == ["k", "x1", "x2", "u1"]
    plant, x0 = paper_example("C")
    expected = simulate(plant, PerfectControl(plant), x0, 9)
    y = np.array([[float(r[f"y{i}"]) for i in (1, 2, 3)] for r in rows])
    u = np.array([[float(r[f"u{i}"]) for i in (1, 2, 3, 4)] for r in rows[:-1]])
    np.testing.assert_allclose(y, expected.y, atol=RUN_TOL)
    np.testing.assert_allclose(u, expected.u, atol=RUN_TOL)
    assert np.abs(y[plant.delay :]).max() <= DEADBEAT_TOL  # the paper: zero from k = d on
    assert_image(tmp_path / "run.png")


def test_simulate_a_plant_file_with_a_reference_to_json_and_svg(tmp_path):
    plant_file = tmp_path / "rig.json"
    plant_file.write_text(
        json.dumps({"name": "rig", "delay": 2, "A": [[0.5, 0.1], [0.0, 0.3]], "B": [[1.0], [0.5]], "C": [[1.0, 0.0]]})
    )
    out = cli(
        "simulate", plant_file, "--steps", 6, "--x0", "1", "-2", "--y-ref", "0.5", "--out", tmp_path / "o" / "run.json",
        "--plot", tmp_path / "o" / "run.svg", "--progress",
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "6/6" in out.stderr and "[" in out.stderr  # --progress forces the bar
    traj, meta = read_trajectory(tmp_path / "o" / "run.json")
    assert meta["plant"] == "rig" and meta["controller"] == "law" and meta["y_ref"] == [0.5]
    assert traj.delay == 2
    np.testing.assert_array_equal(traj.x[0], [1.0, -2.0])
    # full rank, ny = nu = 1: the output reaches the reference exactly from k = d on
    np.testing.assert_allclose(traj.y[2:, 0], 0.5, atol=DEADBEAT_TOL)
    assert b"<svg" in (tmp_path / "o" / "run.svg").read_bytes()[:1000]


@needs_qp
def test_simulate_bounded_qp_keeps_its_bounds(tmp_path):
    out = cli(
        "simulate", "paper-c", "--controller", "qp:osqp", "--steps", 8, "--u-min", "-0.05", "--u-max", "0.05",
        "--out", tmp_path / "qp.csv",
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    traj, _ = read_trajectory(tmp_path / "qp.csv", delay=3)
    assert np.abs(traj.u).max() <= 0.05 + BOUND_TOL
    assert np.abs(traj.u).max() >= 0.05 - BOUND_TOL  # the bounds are active (the law needs |u| = 0.106)


@needs_mpc
def test_a_solver_failure_gives_exit_code_1(tmp_path):
    # hard output bounds that no bounded input can meet: an infeasible MPC problem at step 0
    infeasible = ["--u-min", "-0.01", "--u-max", "0.01", "--y-max", "-100", "--hard-output-bounds", "--steps", 4]
    out = cli("simulate", "paper-c", "--controller", "mpc:3", *infeasible, "--out", tmp_path / "r.csv")
    assert out.returncode == 1
    assert "solver failure at step 0 of mpc:3" in out.stderr and "Traceback" not in out.stderr
    assert not (tmp_path / "r.csv").exists()
    res = cli("compare", "paper-c", "--controllers", "law,qp:osqp,mpc:3", *infeasible)
    assert res.returncode == 1
    assert "rejected" in res.stdout and "not as expected: mpc:3" in res.stderr


# ----------------------------------------------------------------------------- compare
@needs_mpc
def test_compare_writes_the_agreement_report_and_figures(tmp_path):
    out = cli(
        "compare", "paper-c", "--controllers", "law,qp:osqp,qp:qpsolvers:daqp,mpc:5", "--steps", 10,
        "--out", "r.csv", "--out", "r.json", "--out", "r.md", "--plot", "runs.png", "--plot-agreement", "agree.png",
        cwd=tmp_path,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "Agreement with 'law'" in out.stdout
    with open(tmp_path / "r.csv", newline="") as fh:
        rows = {r["controller"]: r for r in csv.DictReader(fh)}
    assert set(rows) == {"qp:osqp", "qp:qpsolvers:daqp", "mpc:5"}  # the law is the reference, not a row
    for name in ("qp:osqp", "qp:qpsolvers:daqp"):
        assert rows[name]["verdict"] == "agrees" and float(rows[name]["max_du"]) <= 1e-7  # the exact QP's tolerance
    assert rows["mpc:5"]["verdict"] == "disagrees"  # MPC with R_delta > 0 is not the law, and says so
    doc = json.loads((tmp_path / "r.json").read_text())
    assert {r["controller"]: r["result"] for r in doc["rows"]} == {n: "pass" for n in rows}
    assert "| qp:osqp |" in (tmp_path / "r.md").read_text()
    assert_image(tmp_path / "runs.png")
    assert_image(tmp_path / "agree.png")


@needs_qp
def test_least_squares_qp_is_not_minimum_norm_and_that_is_expected(tmp_path):
    out = cli("compare", "paper-c", "--controllers", "law,qp:osqp", "--formulation", "least-squares", "--steps", 6)
    assert out.returncode == 0, out.stderr
    assert "not minimum-norm" in out.stdout and "same cost" in out.stdout


# ----------------------------------------------------------------------------- reproduce-paper
def test_reproduce_paper_writes_six_figures_and_the_summary(tmp_path):
    out = cli("reproduce-paper", "--out", tmp_path / "figs", "--steps", 8, "--progress")
    assert out.returncode == 0, out.stderr
    figs = sorted((tmp_path / "figs").glob("fig*.png"))
    assert [f.name.split("_")[0] for f in figs] == [f"fig{i}" for i in range(1, 7)]
    for f in figs:
        assert_image(f)
    assert "6/6" in out.stderr
    with open(tmp_path / "figs" / "summary.csv", newline="") as fh:
        summary = list(csv.DictReader(fh))
    assert all(float(r["zero_ref_max_output"]) <= DEADBEAT_TOL for r in summary)


# ----------------------------------------------------------------------------- bad input
BASE = {"A": [[1.0, 0.0], [0.0, 1.0]], "B": [[1.0], [2.0]], "C": [[1.0, 0.0]], "delay": 1}
BAD_PLANTS = [
    # (case, file name, contents or None for no file, words that must appear in the one line)
    ("wrong shape", "p.json", json.dumps({**BASE, "B": [[1.0], [2.0], [3.0]]}), ["field 'B'", "shape"]),
    ("missing key", "p.json", json.dumps({k: v for k, v in BASE.items() if k != "C"}), ["field 'C'", "missing"]),
    (
        "non-number",
        "p.toml",
        'delay = 1\nA = [[1, 0], [0, "x"]]\nB = [[1], [2]]\nC = [[1, 0]]\n',
        ["field 'A'", "A[1][1]"],
    ),
    ("malformed TOML", "p.toml", "delay = 1\nA = [[1, 0], [0, 1]\nB = 1\n", ["malformed TOML", "line 3"]),
    ("malformed JSON", "p.json", '{"delay": 1, "A": [[1, 0], [0, 1]],', ["malformed JSON", "line 1"]),
    ("missing file", "absent.toml", None, ["no such file"]),
]


@pytest.mark.parametrize("case,name,contents,words", BAD_PLANTS, ids=[c[0] for c in BAD_PLANTS])
def test_bad_plant_files_give_one_line_and_exit_code_2(tmp_path, case, name, contents, words):
    path = tmp_path / name
    if contents is not None:
        path.write_text(contents)
    out = cli("simulate", path, "--steps", 3, "--out", tmp_path / "run.csv")
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in out.stderr, out.stderr
    assert str(path) in lines[0]
    for w in words:
        assert w in lines[0]
    assert not (tmp_path / "run.csv").exists()


def test_debug_shows_the_traceback(tmp_path):
    path = tmp_path / "p.json"
    path.write_text(json.dumps({**BASE, "B": [[1.0], [2.0], [3.0]]}))
    out = cli("diagnose", path, "--debug")
    assert out.returncode == 2
    assert "Traceback" in out.stderr and "PlantFileError" in out.stderr
    assert out.stderr.strip().splitlines()[-1].endswith("transpose it if you wrote it the other way.")


BAD_OPTIONS = [
    (["simulate", "paper-c", "--controller", "pid"], "'pid' is not a controller"),
    (["simulate", "paper-c", "--controller", "mpc:0"], "horizon N >= 1"),
    (["simulate", "paper-c", "--steps", "0"], "whole number >= 1"),
    (["simulate", "paper-c", "--steps", "2.5"], "whole number >= 1"),
    (["simulate", "paper-c", "--y-ref", "1", "2"], "expected 1 number or 3 numbers (ny = 3), got 2"),
    (["simulate", "paper-c", "--y-ref", "one"], "'one' is not a number"),
    (["simulate", "paper-c", "--x0", "1"], "expected 2 numbers (n = 2), got 1"),
    (["simulate", "paper-c", "--out", "run.xlsx"], "must end in .csv, .json"),
    (["simulate", "paper-c", "--plot", "run.bmp"], "must end in .png, .pdf, .svg"),
    (["simulate", "paper-c", "--u-max", "1"], "law cannot honour --u-max"),
    (["simulate", "paper-c", "--controller", "qp", "--y-max", "1"], "qp takes only --u-min/--u-max"),
    (["simulate", "paper-c", "--controller", "mpc:5", "--u-min", "1", "--u-max", "-1"], "swap them"),
    (["compare", "paper-c", "--controllers", "law,law"], "names a controller twice"),
    (["compare", "paper-c", "--controllers", "law"], "needs a controller besides the law"),
    (["diagnose", "paper-q"], "built-in plants are paper-a, paper-b, paper-c"),
    (["frobnicate"], "invalid choice"),
    ([], "required"),
    (["reproduce-paper", "--level", "nan"], "argument --level: expected a finite number, got 'nan'"),
    (["diagnose", "paper-c", "--tol", "inf"], "argument --tol: expected a finite number"),
    (["simulate", "paper-c", "--controller", "mpc:3", "--R", "nan"], "argument --R: expected a finite number"),
    (["simulate", "paper-c", "--steps", "-3"], "argument --steps: expected a whole number >= 1, got '-3'"),
    (["simulate", "paper-c", "--x0", "-1e-3"], "--x0: expected 2 numbers (n = 2), got 1"),
    (["diagnose", "."], ".: is a folder, not a plant file"),
]


@pytest.mark.parametrize("argv,words", BAD_OPTIONS, ids=[" ".join(a) or "(nothing)" for a, _ in BAD_OPTIONS])
def test_bad_options_are_one_line_with_exit_code_2(argv, words, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and words in err, err
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_a_missing_controller_module_is_reported_not_faked(monkeypatch, capsys, tmp_path):
    # As when OneStepQP / MPC are not part of an installation: None in sys.modules makes the import fail.
    monkeypatch.setitem(sys.modules, "perfect_control.qp.one_step", None)
    monkeypatch.setitem(sys.modules, "perfect_control.mpc.controller", None)
    for spec in ("qp:osqp", "mpc:10"):
        assert main(["simulate", "paper-c", "--controller", spec, "--out", str(tmp_path / "r.csv")]) == 2
        err = capsys.readouterr().err
        assert f"controller '{spec}' is not available yet" in err
    assert not (tmp_path / "r.csv").exists()


def test_controller_specs_parse_as_documented():
    assert parse_controller_spec("law").kind == "law"
    qp = parse_controller_spec("qp:qpsolvers:daqp")
    assert (qp.kind, qp.solver) == ("qp", "qpsolvers:daqp")
    assert parse_controller_spec("qp").solver is None
    mpc = parse_controller_spec("mpc:20:casadi:osqp")
    assert (mpc.kind, mpc.horizon, mpc.solver) == ("mpc", 20, "casadi:osqp")


# ----------------------------------------------------------------------------- negative numbers
NEGATIVE = [
    # (options, what the run's JSON metadata must hold); argparse read each of these as an option before
    (["--controller", "qp", "--u-min", "-1e-3"], {"bounds": {"u_min": [-1e-3] * 4}}),
    (["--controller", "qp", "--u-max", "1e-3"], {"bounds": {"u_max": [1e-3] * 4}}),
    (
        ["--controller", "qp", "--u-min", "-inf", "-1e-3", "-.5", "-2", "--u-max", "1"],
        {"bounds": {"u_min": [-np.inf, -1e-3, -0.5, -2.0], "u_max": [1.0] * 4}},
    ),
    (["--x0", "-1e-3", "2"], {"x0": [-1e-3, 2.0]}),
    (["--x0", "-1e-3,-2E+1"], {"x0": [-1e-3, -20.0]}),
    (["--y-ref", "-1", "0", "1"], {"y_ref": [-1.0, 0.0, 1.0]}),
    (
        ["--controller", "mpc:3", "--du-min", "-1e-2", "--du-max", "1e-2", "--y-min", "-1e3"],
        {"bounds": {"du_min": [-1e-2] * 4, "du_max": [1e-2] * 4, "y_min": [-1e3] * 3}},
    ),
]


@pytest.mark.parametrize("options,expected", NEGATIVE, ids=[" ".join(o) for o, _ in NEGATIVE])
def test_negative_numbers_are_values_of_numeric_options(options, expected, tmp_path, capsys):
    if any(o.startswith(("qp", "mpc")) for o in options) and not HAVE_MPC:
        pytest.skip("OneStepQP / MPC are not in this tree")
    out = tmp_path / "run.json"
    assert main(["simulate", "paper-c", *options, "--steps", "2", "--out", str(out)]) == 0, capsys.readouterr().err
    meta = json.loads(out.read_text())["metadata"]
    for key, value in expected.items():
        got = {k: meta[key][k] for k in value} if key == "bounds" else meta[key]
        assert got == value, (key, got)


def test_every_numeric_option_takes_a_negative_number():
    from perfect_control.cli.inputs import attach_numbers
    from perfect_control.cli.parser import NUMBER_LISTS, NUMBER_OPTIONS, build_parser

    parser = build_parser()
    subparsers = next(a for a in parser._actions if a.choices and "simulate" in a.choices).choices
    numeric = set()
    for sub in subparsers.values():
        for action in sub._actions:
            takes_numbers = action.type is not None and action.type.__name__ in ("finite_float", "positive_int")
            if takes_numbers or (action.nargs == "+" and action.metavar in ("X", "Y", "U", "DU")):
                numeric.update(o for o in action.option_strings if o.startswith("--"))
    assert numeric == NUMBER_LISTS | NUMBER_OPTIONS  # every numeric option is handled, and nothing else
    for option in sorted(NUMBER_OPTIONS - {"--steps"}):
        command = "reproduce-paper" if option == "--level" else "diagnose" if option == "--tol" else "simulate"
        plant = [] if command == "reproduce-paper" else ["paper-c"]
        args = parser.parse_args([command, *plant, option, "-1e-3"])
        assert getattr(args, option[2:].replace("-", "_")) == -1e-3
    args = parser.parse_args(["simulate", "--x0", "-1e-3", "2", "paper-c", "--y-ref", "-1", "--steps", "3"])
    assert (args.x0, args.plant, args.y_ref, args.steps) == (["-1e-3,2"], "paper-c", ["-1"], 3)
    words = ["--x0", "-1", "x", "--level", "-1", "-2", "--", "--x0", "-1"]  # one value for --level; none after --
    attached = attach_numbers(words, NUMBER_LISTS, NUMBER_OPTIONS)
    assert attached == ["--x0=-1", "x", "--level=-1", "-2", "--", "--x0", "-1"]


# ----------------------------------------------------------------------------- failures in the loop
@needs_qp
def test_a_solver_library_raising_mid_run_is_one_line_and_exit_code_1(monkeypatch, capsys, tmp_path):
    from perfect_control.solvers.osqp_solver import OSQPSolver

    real, calls = OSQPSolver._run, []

    def broken(self, *args, **kwargs):
        calls.append(1)
        if len(calls) > 3:
            raise ValueError("osqp: workspace not initialised")  # as a library's own exception
        return real(self, *args, **kwargs)

    monkeypatch.setattr(OSQPSolver, "_run", broken)
    out = tmp_path / "run.csv"
    assert main(["simulate", "paper-c", "--controller", "qp:osqp", "--steps", "10", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert "solver failure at step" in err and "ValueError" in err and "workspace not initialised" in err
    assert "_Counted" not in err and not out.exists()
    rows = {}
    for progress in ([], ["--progress"]):  # compare files the exception itself, the same with a progress bar
        calls.clear()
        report = tmp_path / f"report{len(progress)}.csv"
        argv = ["compare", "paper-c", "--controllers", "law,qp:osqp", "--steps", "10", "--out", str(report)]
        assert main([*argv, *progress]) == 1
        with open(report, newline="") as fh:
            rows[len(progress)] = next(csv.DictReader(fh))
    assert rows[0]["verdict"] == rows[1]["verdict"] == "failed"
    assert rows[0]["message"] == rows[1]["message"] and "ValueError" in rows[0]["message"]


def test_a_diverging_run_says_at_which_step(tmp_path, capsys):
    path = tmp_path / "unstable.toml"
    path.write_text("delay = 1\nA = [[1e30, 0.0], [0.0, 1e30]]\nB = [[1.0], [0.0]]\nC = [[1.0, 0.0]]\nx0 = [1, 1]\n")
    assert main(["simulate", str(path), "--steps", "30"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "RuntimeWarning" not in err, err
    assert "diverged" in err and "non-finite at step 11" in err and "PerfectControl" in err
    assert "_Counted" not in err  # no private class names in messages


@needs_qp
def test_normal_equations_on_an_ill_conditioned_plant_are_expected_to_lose_accuracy(tmp_path):
    """cond(CB) = 1e4: the bound of M'M u = M'r exceeds the tolerance, which the expectation names."""
    from conftest import near_singular_plant

    from perfect_control.io.plant_files import PlantSpec, plant_to_toml
    from perfect_control.solvers import available_solvers

    solver = next((s for s in ("casadi:qpoases", "qpsolvers:clarabel") if s in available_solvers()), None)
    if solver is None:
        pytest.skip("no solver that accepts the near-singular normal equations is installed")
    plant = near_singular_plant()
    path = tmp_path / "near.toml"
    path.write_text(plant_to_toml(PlantSpec(plant, np.ones(plant.n), {})))
    args = ("compare", path, "--controllers", f"law,qp:{solver}", "--formulation", "normal-equations")
    out = cli(*args, "--steps", 6, "--y-ref", "1,1,1")
    assert out.returncode == 0, out.stderr
    assert "formulation loses accuracy: bound" in out.stdout
    assert "= law, or formulation loses accuracy" in out.stdout
