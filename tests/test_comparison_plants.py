"""The comparison programs take a plant file (``--plant FILE``): each runs on it alone, in a few steps."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import pytest  # noqa: E402

from perfect_control.io.plant_files import load_plant, plant_to_toml  # noqa: E402

COMPARISONS = Path(__file__).resolve().parents[1] / "comparisons"


def _program(name: str):
    spec = importlib.util.spec_from_file_location(f"comparison_{name}", COMPARISONS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def plant_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("plant") / "my-plant.toml"
    path.write_text(plant_to_toml(load_plant("paper-b")).replace('name = "paper-b"', 'name = "my-plant"'))
    return path


@pytest.mark.parametrize(
    ("name", "options"),
    [
        ("mpc_horizon", ["--steps", "6", "--horizons", "1,3"]),
        ("input_constraints", ["--steps", "6"]),
        ("qp_vs_analytic", ["--solvers", "osqp", "--quick"]),
        ("robustness", ["--quick"]),
        ("inverses", ["--steps", "20"]),
    ],
)
def test_each_comparison_runs_on_a_plant_file(name, options, plant_file, tmp_path, capsys):
    code = _program(name).main(["--plant", str(plant_file), "--out", str(tmp_path), *options])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "my-plant" in out
    assert "paper-a" not in out and "slow-random" not in out  # the plant of the file alone
    assert any(tmp_path.glob("*.csv"))


@pytest.mark.parametrize("name", ["mpc_horizon", "input_constraints", "qp_vs_analytic", "robustness", "inverses"])
def test_a_bad_plant_file_is_bad_input(name, tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("A = [[1.0]]\n")
    assert _program(name).main(["--plant", str(bad), "--out", str(tmp_path)]) == 2
    assert "--plant" in capsys.readouterr().err


def test_mpc_horizon_cost_counts_from_d():
    """J of the horizon study leaves out y(0..d-1): the law's J is its input cost alone when it is deadbeat."""
    from perfect_control import paper_example
    from perfect_control.mpc.relations import compare_horizons

    plant, x0 = paper_example("C")
    study = compare_horizons(plant, x0, [2], 8, Q=1.0, R=0.1, R_delta=0.0)
    law = study.row("law")
    assert law.output_cost <= 1e-20
    assert law.cost == pytest.approx(0.1 * law.energy, rel=1e-12)


def test_robustness_quick_run_checks_its_closed_forms(tmp_path, capsys):
    """The quick study passes its checks, and they include each closed form on each kind of plant."""
    code = _program("robustness").main(["--quick", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert code == 0, out
    for row in (
        "paper-a / law M^+ ",  # d = 1: the issue's ||C A||_F^2
        "state noise gain (Monte Carlo, i.i.d. samples) = ||C A||_F^2",
        "paper-c / law LS inverse",
        "scalar mismatch: poles = roots of lambda^d = -delta mu^d",
        "wide n=ny=2<nu=3 / law H-inverse",
        "wide n=ny=2<nu=3 / law sigma-inverse",
        "output noise gain (Monte Carlo, i.i.d. samples) = ||C A^3 C^+||_F^2",
        "noise gain (Monte Carlo, run means) = Lyapunov",
        "quadruple tank (NMP) / law M^+",
    ):
        assert row in out, row
    assert {p.name for p in tmp_path.iterdir()} >= {"robustness.csv", "robustness.md", "robustness.png"}


def test_inverses_run_checks_every_kind_of_claim(tmp_path, capsys):
    """The default study passes its checks; they include each independent computation on each kind of plant."""
    code = _program("inverses").main(["--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert code == 0, out
    for row in (
        "paper B / least energy",  # Theorem 2: the law's energy, ||B^+ A x(d-1)||^2
        "Theorem 2: = ||B^+ A x(d-1)||^2 = the law's",
        "quadruple tank (NMP) / stabilising X",
        "C B square and invertible: the law's radius",
        "stable where no inverse is",
        "wide (4,3,2), M^+ unstable / zero-placing X",
        "eig((I - B X C) A) (numpy) = fixed + placed",
        "rollout energy (655 steps) = minimum_energy(...).energy",
        "spends at least the least energy",
    ):
        assert row in out, row
    assert {p.name for p in tmp_path.iterdir()} >= {"inverses.csv", "inverses.md", "inverses.png"}
