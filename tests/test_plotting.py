"""Figures: the right panels with the right data, drawn into given figures/axes, never shown."""

from __future__ import annotations

import subprocess
import sys

import matplotlib

matplotlib.use("Agg")

import matplotlib.image as mpimg  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from perfect_control import DimensionError, InvalidParameterError, PerfectControl, paper_example, simulate  # noqa: E402
from perfect_control.plotting import (  # noqa: E402
    DIFFERENCE_FLOOR,
    plot_agreement,
    plot_comparison,
    plot_trajectory,
    save_figure,
)


@pytest.fixture(autouse=True)
def no_show(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("a plotting function called show()")

    monkeypatch.setattr(plt, "show", refuse)
    yield
    plt.close("all")


@pytest.fixture
def runs():
    plant, x0 = paper_example("C")
    law = simulate(plant, PerfectControl(plant), x0, 8, y_ref=[1.0, 0.0, -1.0])

    class Scaled:  # a controller that differs from the law by a known factor
        def control(self, x, u_past, y_ref):
            return 0.5 * PerfectControl(plant).control(x, u_past, y_ref)

    half = simulate(plant, Scaled(), x0, 8, y_ref=[1.0, 0.0, -1.0])
    return {"law": law, "half": half}


def test_trajectory_figure_has_the_paper_panels_and_data(runs):
    traj = runs["law"]
    fig = plot_trajectory(traj, title="Fig. 5")
    ax_x, ax_u, ax_y = fig.axes
    assert len(fig.axes) == 3 and fig._suptitle.get_text() == "Fig. 5"
    assert [ax.get_ylabel() for ax in fig.axes] == ["x(k)", "u(k)", "y(k)"]
    np.testing.assert_array_equal(ax_x.lines[0].get_ydata(), traj.x[:, 0])
    # inputs are zero-order-hold steps: u(k) held over [k, k+1), the last value repeated
    step = ax_u.lines[2]
    assert step.get_drawstyle() == "steps-post"
    np.testing.assert_array_equal(step.get_ydata(), np.append(traj.u[:, 2], traj.u[-1, 2]))
    # outputs and the dashed non-zero references (y_ref2 = 0 is not drawn)
    dashed = [line for line in ax_y.lines if line.get_linestyle() == "--" and len(line.get_xdata())]
    assert len(dashed) == 2
    np.testing.assert_array_equal(dashed[1].get_ydata(), traj.y_ref[:, 2])
    # the k = d marker on every panel
    for ax in fig.axes:
        assert any(np.all(np.asarray(line.get_xdata()) == traj.delay) for line in ax.lines)


def test_figures_draw_into_a_given_figure_or_axes(runs):
    fig = plt.figure()
    assert plot_trajectory(runs["law"], fig=fig) is fig and len(fig.axes) == 3
    assert plot_trajectory(runs["law"], fig=fig) is fig and len(fig.axes) == 3  # cleared, not stacked
    outer, axes = plt.subplots(1, 3)
    assert plot_trajectory(runs["law"], axes=axes) is outer and all(ax.lines for ax in axes)
    outer, axes = plt.subplots(4, 1)
    assert plot_comparison(runs, axes=axes) is outer
    outer, ax = plt.subplots()
    assert plot_agreement(["a"], [1e-9], ax=ax) is outer
    with pytest.raises(InvalidParameterError, match="3 matplotlib Axes"):
        plot_trajectory(runs["law"], axes=axes[:2])


def test_comparison_figure_overlays_runs_and_plots_their_differences(runs):
    fig = plot_comparison(runs, baseline="law", title="law vs half")
    assert len(fig.axes) == 4
    ax_d = fig.axes[3]
    (du_line, dy_line) = ax_d.lines
    expected_du = np.abs(runs["half"].u - runs["law"].u).max(axis=1)
    expected_dy = np.abs(runs["half"].y - runs["law"].y).max(axis=1)
    np.testing.assert_allclose(du_line.get_ydata(), np.maximum(expected_du, DIFFERENCE_FLOOR))
    np.testing.assert_allclose(dy_line.get_ydata(), np.maximum(expected_dy, DIFFERENCE_FLOOR))
    assert ax_d.get_yscale() == "log" and expected_du.max() > 0.01
    # each controller has one legend entry per panel, with its name
    labels = [t.get_text() for t in fig.axes[1].get_legend().get_texts()]
    assert labels == ["law (baseline)", "half"]


def test_comparison_refuses_runs_that_do_not_match(runs):
    plant, x0 = paper_example("B")
    other = simulate(plant, PerfectControl(plant), x0, 8)
    with pytest.raises(DimensionError, match="same number of steps"):
        plot_comparison({"law": runs["law"], "b": other})
    with pytest.raises(InvalidParameterError, match="baseline 'mpc'"):
        plot_comparison(runs, baseline="mpc")


def test_agreement_figure_marks_bars_over_tolerance_and_failures():
    fig = plot_agreement(
        ["qp:osqp", "qp:daqp", "mpc:20", "broken"], [3e-10, 0.0, 0.2, np.nan], [1e-10, 0.0, 0.1, np.nan], tolerance=1e-7
    )
    (ax,) = fig.axes
    bars = ax.patches
    assert len(bars) == 8  # u and y bar for each of four controllers
    red = [b for b in bars if np.allclose(b.get_edgecolor(), matplotlib.colors.to_rgba("C3"))]
    assert len(red) == 2  # mpc:20 is past the tolerance in u and y; exact zeros are drawn, at the floor
    faces = {matplotlib.colors.to_hex(b.get_facecolor()) for b in bars[:3]}  # the u bars of the answered ones
    assert len(faces) == 3  # one colour per controller
    assert ax.get_xscale() == "log"
    texts = [t.get_text().strip() for t in ax.texts]
    assert texts.count("failed") == 2 and "2.0e-01 > tol" in texts
    with pytest.raises(DimensionError, match="one u_error"):
        plot_agreement(["a", "b"], [1.0])


def test_saved_figures_are_real_images_and_are_released(runs, tmp_path):
    fig = plot_trajectory(runs["law"])
    number = fig.number
    path = save_figure(fig, tmp_path / "fig.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = mpimg.imread(path)
    assert img.shape[0] > 300 and img.shape[1] > 300 and img.std() > 0.05
    assert number not in plt.get_fignums()
    svg = save_figure(plot_comparison(runs), tmp_path / "cmp.svg")
    assert b"<svg" in svg.read_bytes()[:500]
    with pytest.raises(InvalidParameterError, match=".png, .pdf, .svg"):
        save_figure(plot_trajectory(runs["law"]), tmp_path / "fig.bmp")


def test_agg_is_chosen_when_there_is_no_display(tmp_path):
    code = (
        "import os, sys\n"
        "for k in ('DISPLAY', 'WAYLAND_DISPLAY', 'MPLBACKEND'): os.environ.pop(k, None)\n"
        "from perfect_control.plotting import _pyplot\n"
        "import matplotlib\n"
        "_pyplot()\n"
        "print(matplotlib.get_backend().lower())\n"
    )
    if not sys.platform.startswith("linux"):
        pytest.skip("the headless rule is for Linux terminals without a display")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "agg"
