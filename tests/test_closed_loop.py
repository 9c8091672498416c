"""Closed-loop metrics of the law-vs-MPC comparison: each metric against a hand computation, bound violations
measured for controllers that ignore the bounds, the report, the CLI table and files, the channel figure."""

from __future__ import annotations

import csv
import json

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from perfect_control import MPC, OneStepQP, PerfectControl, Plant, compare_runs, paper_example, simulate  # noqa: E402
from perfect_control.analysis.closed_loop import (  # noqa: E402
    closed_loop_metrics,
    controller_settings,
    honoured_bounds,
    settings_text,
    settling_band,
)
from perfect_control.cli.main import main  # noqa: E402
from perfect_control.core.simulate import Trajectory  # noqa: E402
from perfect_control.plotting import controller_style, plot_channels  # noqa: E402


def _short(y_last: float = 0.0, dt=None) -> tuple[Plant, Trajectory]:
    """d = 2, one input, one output, four steps, written out by hand (the plant only gives the sizes and d)."""
    plant = Plant([[0.5]], [[1.0]], [[1.0]], 2)
    y = np.array([[1.0], [0.5], [0.2], [0.05], [y_last]])
    traj = Trajectory(
        x=y.copy(),
        u=np.array([[1.0], [-2.0], [0.5], [0.0]]),
        y=y,
        y_ref=np.zeros((5, 1)),
        u_history=np.array([[0.3]]),
        delay=2,
        dt=dt,
    )
    return plant, traj


def test_cost_energy_and_peaks_by_hand():
    plant, traj = _short()
    m = closed_loop_metrics(traj, plant, Q=2.0, R=0.5, R_delta=0.25)
    # output from k = d = 2: 2 (0.2^2 + 0.05^2 + 0) ; input 0.5 (1 + 4 + 0.25 + 0)
    # rates from u(-1) = 0.3: 0.7, -2.5 - 0.5 = -3, 2.5, -0.5 -> 0.25 (0.49 + 9 + 6.25 + 0.25)
    assert m.output_cost == pytest.approx(0.085, abs=1e-15)
    assert m.input_cost == pytest.approx(2.625, abs=1e-15)
    assert m.rate_cost == pytest.approx(3.9975, abs=1e-15)
    assert m.cost == pytest.approx(0.085 + 2.625 + 3.9975, abs=1e-14)
    assert m.energy == pytest.approx(5.25, abs=1e-15)
    assert m.peak_u == 2.0 and m.peak_du == pytest.approx(3.0, abs=1e-15)
    plain = closed_loop_metrics(traj, plant)  # default weights: the output cost from k = d alone
    assert plain.cost == plain.output_cost == pytest.approx(0.0425, abs=1e-15)


def test_bound_violations_by_hand_and_outputs_before_d_not_counted():
    plant, traj = _short()
    bounds = {"u_min": -1.0, "u_max": 1.5, "du_min": -2.5, "du_max": 2.0, "y_max": 0.1}
    m = closed_loop_metrics(traj, plant, bounds=bounds)
    assert m.u_violation == pytest.approx(1.0)  # u(1) = -2 below -1
    assert m.du_violation == pytest.approx(0.5)  # du(1) = -3 below -2.5, du(2) = 2.5 above 2
    assert m.y_violation == pytest.approx(0.1)  # y(2) = 0.2 above 0.1; y(0) = 1 is before d and not counted
    assert m.violation_steps == 2  # steps 1 and 2
    assert closed_loop_metrics(traj, plant).u_violation == 0.0  # no bounds, no violation


def test_settling_in_steps_and_seconds_and_the_steady_offset():
    plant, traj = _short(dt=0.5)
    m = closed_loop_metrics(traj, plant, band=0.1)
    assert m.settling_step == 3 and m.settling_time == pytest.approx(1.5)  # |e| = 1, .5, .2, .05, 0
    assert m.band == 0.1 and m.steady_offset == 0.0  # the last 10 % of 5 samples: one sample, e = 0
    assert settling_band(traj) == pytest.approx(0.02)  # 2 % of max(|y_ref|, |e(0)|) = 2 % of 1
    assert closed_loop_metrics(traj, plant).settling_step == 4
    plant, late = _short(y_last=0.03)
    m = closed_loop_metrics(late, plant)  # the run ends outside the band 0.02
    assert m.settling_step is None and m.settling_time is None and m.steady_offset == pytest.approx(0.03)
    plant, no_dt = _short()
    assert closed_loop_metrics(no_dt, plant, band=0.1).settling_time is None


def test_steady_offset_is_the_mean_over_outputs_and_the_last_tenth():
    plant = Plant(np.eye(2) * 0.5, np.eye(2), np.eye(2), 1)
    T = 19  # 20 samples: the last 2
    y = np.zeros((T + 1, 2))
    y[-2:] = [[0.1, -0.3], [0.2, 0.0]]
    traj = Trajectory(y.copy(), np.zeros((T, 2)), y, np.zeros((T + 1, 2)), np.zeros((0, 2)), 1)
    assert closed_loop_metrics(traj, plant).steady_offset == pytest.approx((0.1 + 0.3 + 0.2 + 0.0) / 4)


def test_settings_and_the_bounds_each_controller_honours():
    plant, _ = paper_example("C")
    law = controller_settings(PerfectControl(plant))
    qp = controller_settings(OneStepQP(plant, u_min=-1, u_max=1))
    free_qp = controller_settings(OneStepQP(plant))
    mpc = controller_settings(MPC(plant, 4, R=1e-3, R_delta=0.0, u_max=1.0, du_min=-0.5))
    assert honoured_bounds(law) == () and honoured_bounds(free_qp) == ()
    assert honoured_bounds(qp) == ("u_min", "u_max")
    assert honoured_bounds(mpc) == ("u_max", "du_min")
    assert "no bounds" in settings_text(law)
    text = settings_text(mpc)
    assert "horizon=4" in text and "R=0.001 I" in text and "R_delta=0" in text and "u_max=1" in text
    assert "y_min" not in text  # absent bounds are left out


def test_compare_runs_measures_every_run_against_the_bounds_given():
    plant, x0 = paper_example("C")
    b = 0.05
    bounds = {"u_min": -b, "u_max": b}
    controllers = {
        "qp": OneStepQP(plant, u_min=-b, u_max=b, solver="qpsolvers:daqp"),
        "free qp": OneStepQP(plant, solver="qpsolvers:daqp"),
        "mpc": MPC(plant, 5, R=1e-3, R_delta=0.0, u_min=-b, u_max=b),
    }
    report = compare_runs(plant, controllers, x0, 8, bounds=bounds, cost_weights={"R": 1e-3})
    assert [m.controller for m in report.closed_loop] == ["law", "qp", "free qp", "mpc"]
    law = report.metrics("law")
    assert law.ignored_bounds == ("u_min", "u_max") and report.metrics("free qp").ignored_bounds == law.ignored_bounds
    assert report.metrics("qp").ignored_bounds == () and report.metrics("mpc").ignored_bounds == ()
    assert law.u_violation > 0.05 and law.violation_steps >= 1  # the law leaves the box and is measured there
    assert report.metrics("qp").u_violation <= 1e-7 and report.metrics("mpc").u_violation <= 1e-7
    own = closed_loop_metrics(simulate(plant, PerfectControl(plant), x0, 8), plant, R=1e-3, bounds=bounds)
    assert law.cost == pytest.approx(own.cost, rel=1e-12) and law.u_violation == pytest.approx(own.u_violation)
    assert np.isfinite(law.time_per_step) and law.time_per_step > 0
    text = str(report)
    assert "closed loop" in text and "ignores" in text and "u_min,u_max" in text and "settings of mpc" in text
    assert "R = 0.001" in text  # the weights of J are stated
    assert "Closed loop" in report.to_markdown()
    assert compare_runs(plant, controllers, x0, 4, mode="along").closed_loop == ()


def test_cli_compare_prints_and_writes_the_closed_loop_table(tmp_path, capsys):
    code = main(
        ["compare", "paper-c", "--controllers", "law,qp:qpsolvers:daqp,mpc:4", "--steps", "6", "--u-min", "-0.05",
         "--u-max", "0.05", "--R", "0.001", "--R-delta", "0", "--out", str(tmp_path / "r.csv"),
         "--out", str(tmp_path / "r.json"), "--plot", str(tmp_path / "runs.png")]
    )  # fmt: skip
    out = capsys.readouterr().out
    assert code == 0
    assert "J (k>=d)" in out and "settings of mpc:4: horizon=4" in out
    law_line = next(line for line in out.splitlines() if line.startswith("law ") and "u_min,u_max" in line)
    assert "u " in law_line  # the law's input-bound violation is in its row
    with open(tmp_path / "r-closed-loop.csv", newline="") as fh:
        rows = {r["controller"]: r for r in csv.DictReader(fh)}
    assert set(rows) == {"law", "qp:qpsolvers:daqp", "mpc:4"} and rows["law"]["ignored_bounds"] == "u_min;u_max"
    doc = json.loads((tmp_path / "r.json").read_text())
    mpc = next(m for m in doc["closed_loop"] if m["controller"] == "mpc:4")
    assert mpc["settings"]["horizon"] == 4 and doc["cost_weights"] == {"R": 0.001, "R_delta": 0.0}
    assert (tmp_path / "runs.png").stat().st_size > 1000


def test_channel_figure_one_panel_per_channel_distinct_styles_legend_apart():
    plant, x0 = paper_example("C")
    runs = {
        "law": simulate(plant, PerfectControl(plant), x0, 6, y_ref=np.ones(3)),
        "mpc": simulate(plant, MPC(plant, 3, R=1e-3, R_delta=0.0), x0, 6, y_ref=np.ones(3)),
    }
    fig = plot_channels(runs, bounds={"u_max": 2.0})
    *channels, legend_ax = fig.axes
    assert len(channels) == 2 * max(plant.ny, plant.nu)
    assert sum(ax.get_visible() for ax in channels) == plant.ny + plant.nu
    assert legend_ax.get_legend() is not None and not any(ax.get_legend() for ax in channels)
    labels = [t.get_text() for t in legend_ax.get_legend().get_texts()]
    assert labels[:3] == ["law", "mpc", "y_ref"] and "bound given" in labels
    styles = {controller_style(i) for i in range(20)}
    assert len(styles) == 20  # colour and line style pairs stay distinct
    y1 = channels[0]
    assert len(y1.lines) >= 3  # two runs and the reference


def test_mpc_settings_in_the_plan_and_in_simulate_output_and_json(tmp_path, capsys):
    plant, x0 = paper_example("C")
    mpc = MPC(plant, 3, R=0.01, R_delta=0.0, u_max=1.0)
    plan = mpc.plan(x0)
    assert plan.settings == mpc.settings() and plan.settings["horizon"] == 3 and plan.settings["u_max"] == [1.0] * 4
    out = tmp_path / "s.json"
    code = main(["simulate", "paper-c", "--controller", "mpc:3", "--R", "0.01", "--steps", "4", "--out", str(out)])
    assert code == 0
    assert "settings of mpc:3: horizon=3" in capsys.readouterr().out
    meta = json.loads(out.read_text())["metadata"]
    assert meta["settings"]["horizon"] == 3 and meta["settings"]["R"][0][0] == 0.01
