"""Figures. Every function takes an optional figure or axes, returns the figure and never calls ``show()``.

- :func:`plot_trajectory`: one closed-loop run as in the paper's Figs. 1-6 —
  states, inputs as zero-order-hold steps, outputs with their reference.
- :func:`plot_comparison`: several controllers' runs overlaid, with a panel of
  their differences from a baseline (the law) on a log scale.
- :func:`plot_channels`: several controllers' runs, one panel per output and
  per input channel, the reference and the bounds drawn, one colour and line
  style per controller, the legend in a panel of its own.
- :func:`plot_agreement`: per controller, the largest Euclidean deviation of
  ``u`` and ``y`` from the law, against a tolerance (the solver-agreement figure).

matplotlib is imported lazily. With no display (a Linux terminal or CI
without ``DISPLAY``), and no backend chosen by the user, the non-interactive
Agg backend is used, so importing or plotting never needs a GUI.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping, Sequence

import numpy as np

from .core.simulate import Trajectory
from .errors import DimensionError, InvalidParameterError
from .io.atomic import atomic_write

__all__ = [
    "plot_trajectory",
    "plot_comparison",
    "plot_channels",
    "plot_agreement",
    "controller_style",
    "save_figure",
    "FIGURE_FORMATS",
]

#: Differences below this are drawn at this value on the log-scale panels (an exact zero has no logarithm).
DIFFERENCE_FLOOR = 1e-18

#: Colours of controllers, in order: matplotlib's cycle without red (kept for "past tolerance") and grey.
CONTROLLER_COLOURS = ("C0", "C1", "C2", "C4", "C5", "C6", "C8", "C9")
#: Line styles of controllers, cycled with a different period from the colours, so no two look alike.
CONTROLLER_LINESTYLES = ("-", "--", "-.", ":", (0, (5, 1, 1, 1, 1, 1)), (0, (8, 2)), (0, (1, 1)))
#: The edge colour of a bar past its tolerance.
OVER_TOLERANCE_EDGE = "C3"


def controller_style(i: int) -> tuple[str, object]:
    """``(colour, linestyle)`` of the i-th controller of a figure: each pair differs from the others (i < 56)."""
    return CONTROLLER_COLOURS[i % len(CONTROLLER_COLOURS)], CONTROLLER_LINESTYLES[i % len(CONTROLLER_LINESTYLES)]


def _pyplot():
    import matplotlib

    headless = sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if headless and not os.environ.get("MPLBACKEND") and "matplotlib.pyplot" not in sys.modules:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


#: File suffixes :func:`save_figure` writes.
FIGURE_FORMATS = (".png", ".pdf", ".svg")


def save_figure(fig, path, dpi: int = 110):
    """Write ``fig`` to ``path`` (``.png``, ``.pdf`` or ``.svg``) and release it from pyplot.

    Returns the path. The figure is closed afterwards, so long runs that
    write many figures do not accumulate open pyplot windows or memory.
    """
    from pathlib import Path

    path = Path(path)
    if path.suffix.lower() not in FIGURE_FORMATS:
        raise InvalidParameterError(
            f"cannot write a figure to {str(path)!r}: the file name must end in {', '.join(FIGURE_FORMATS)}."
        )
    with atomic_write(path, "wb") as fh:  # whole or not at all
        fig.savefig(fh, format=path.suffix.lower()[1:], dpi=dpi)
    if "matplotlib.pyplot" in sys.modules:
        sys.modules["matplotlib.pyplot"].close(fig)
    return path


def _figure_and_axes(fig, axes, count: int, figsize: tuple[float, float], sharex: bool = True):
    """``(fig, axes)``: the given axes, or ``count`` new stacked axes in ``fig`` (cleared) or a new figure."""
    if axes is not None:
        axes = list(np.ravel(axes)) if not hasattr(axes, "figure") else [axes]
        if len(axes) != count:
            raise InvalidParameterError(f"axes must hold {count} matplotlib Axes for this figure, got {len(axes)}.")
        return axes[0].figure, axes
    if fig is None:
        fig = _pyplot().figure(figsize=figsize)
    else:
        fig.clear()
    return fig, list(np.ravel(fig.subplots(count, 1, sharex=sharex, squeeze=False)))


def _mark_delay(ax, delay: int) -> None:
    ax.axvline(delay, color="0.55", lw=0.9, ls=":", zorder=0)


def _finish(ax, ylabel: str, legend: bool = True) -> None:
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    if legend and ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize="small", ncol=2, framealpha=0.8)


def _time_scale(traj: Trajectory) -> tuple[float, str]:
    """``(scale, axis name)``: times are ``k * scale``, in seconds when the plant has a sample time."""
    dt = getattr(traj, "dt", None)
    return (1.0, "k") if dt is None else (float(dt), f"t (s), dt = {dt:g} s")


def _steps_of(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(k, u)`` for a zero-order-hold step plot: ``u(k)`` held over ``[k, k+1)``."""
    k = np.arange(u.shape[0] + 1)
    return k, np.vstack([u, u[-1:]])


def plot_trajectory(
    traj: Trajectory,
    title: str | None = None,
    fig=None,
    axes=None,
    show_reference: bool = True,
):
    """States, inputs (as steps) and outputs with their reference, as in the paper's figures.

    The dotted vertical line marks ``k = d``: with ``y_ref = 0`` and the
    theorem conditions (``rank B = rank C = n``) every output is zero from
    there on.

    Parameters
    ----------
    traj:
        A :class:`~perfect_control.Trajectory`.
    title:
        Figure title (the caption: plant, delay, reference).
    fig:
        A matplotlib figure to draw into (cleared first); a new one if None.
    axes:
        Three matplotlib Axes to draw into instead (x, u, y); ``fig`` is then ignored.
    show_reference:
        Draw a non-zero ``y_ref(k)`` as dashed lines on the output panel.

    Returns
    -------
    matplotlib.figure.Figure with three axes: x(k), u(k), y(k).
    """
    fig, (ax_x, ax_u, ax_y) = _figure_and_axes(fig, axes, 3, (7.0, 7.5))
    scale, axis_name = _time_scale(traj)
    k = traj.time * scale
    for i in range(traj.x.shape[1]):
        ax_x.plot(k, traj.x[:, i], marker="o", ms=3, label=f"$x_{{{i + 1}}}$")
    ku, us = _steps_of(traj.u)
    ku = ku * scale
    for i in range(traj.u.shape[1]):
        ax_u.step(ku, us[:, i], where="post", label=f"$u_{{{i + 1}}}$")
    for i in range(traj.y.shape[1]):
        (line,) = ax_y.plot(k, traj.y[:, i], marker="o", ms=3, label=f"$y_{{{i + 1}}}$")
        if show_reference and np.any(traj.y_ref[:, i] != 0):
            ax_y.plot(k, traj.y_ref[:, i], ls="--", color=line.get_color(), lw=1.2)
    if show_reference and np.any(traj.y_ref != 0):  # one neutral legend entry for all reference lines
        ax_y.plot([], [], ls="--", color="0.35", lw=1.2, label="$y_{ref}$ (dashed, same colour)")
    for ax, label in ((ax_x, "x(k)"), (ax_u, "u(k)"), (ax_y, "y(k)")):
        _finish(ax, label)
        _mark_delay(ax, traj.delay * scale)
    where = f"k = d = {traj.delay}" if traj.dt is None else f"t = d dt, d = {traj.delay}"
    ax_y.set_xlabel(f"{axis_name}   (dotted line: {where})")
    if title:
        fig.suptitle(title, fontsize="medium")
    if axes is None:
        fig.tight_layout()
    return fig


def _check_runs(runs: Mapping[str, Trajectory], baseline: str | None) -> str:
    if not isinstance(runs, Mapping) or len(runs) < 1:
        raise InvalidParameterError("runs must be a mapping {controller name: Trajectory} with at least one entry.")
    names = list(runs)
    baseline = names[0] if baseline is None else baseline
    if baseline not in runs:
        raise InvalidParameterError(f"baseline {baseline!r} is not one of the runs ({', '.join(names)}).")
    ref = runs[baseline]
    for name, traj in runs.items():
        if not isinstance(traj, Trajectory):
            raise InvalidParameterError(f"runs[{name!r}] must be a Trajectory, got {type(traj).__name__}.")
        if traj.x.shape != ref.x.shape or traj.u.shape != ref.u.shape or traj.y.shape != ref.y.shape:
            raise DimensionError(
                f"runs[{name!r}] has x, u, y of shapes {traj.x.shape}, {traj.u.shape}, {traj.y.shape}, but the "
                f"baseline {baseline!r} has {ref.x.shape}, {ref.u.shape}, {ref.y.shape}; compare runs of one "
                "plant with the same number of steps."
            )
    return baseline


def plot_comparison(
    runs: Mapping[str, Trajectory],
    baseline: str | None = None,
    title: str | None = None,
    fig=None,
    axes=None,
):
    """Several controllers on one plant, overlaid, with their differences from a baseline.

    One colour per controller (all components of a signal share it; the
    baseline is drawn thick and pale underneath). The last panel shows, on a
    log scale, ``max_i |u_i(k) - u_i^base(k)|`` (solid) and
    ``max_i |y_i(k) - y_i^base(k)|`` (dashed) for every other controller;
    differences below :data:`DIFFERENCE_FLOOR` are drawn at it.

    Parameters
    ----------
    runs:
        ``{name: Trajectory}``, all of the same plant and length.
    baseline:
        The name the others are compared against; the first run if None.
    title, fig:
        As in :func:`plot_trajectory`.
    axes:
        Four matplotlib Axes (x, u, y, difference) to draw into instead.

    Returns
    -------
    matplotlib.figure.Figure with four axes: x(k), u(k), y(k), difference.
    """
    baseline = _check_runs(runs, baseline)
    fig, (ax_x, ax_u, ax_y, ax_d) = _figure_and_axes(fig, axes, 4, (7.5, 9.0))
    base = runs[baseline]
    scale, axis_name = _time_scale(base)
    colours = [f"C{i % 10}" for i in range(len(runs))]
    for (name, traj), colour in zip(runs.items(), colours):
        is_base = name == baseline
        style = dict(color=colour, lw=3.5 if is_base else 1.3, alpha=0.35 if is_base else 0.95)
        label = f"{name} (baseline)" if is_base else name
        for ax, signal in ((ax_x, traj.x), (ax_y, traj.y)):
            for i in range(signal.shape[1]):
                ax.plot(traj.time * scale, signal[:, i], label=label if i == 0 else None, **style)
        ku, us = _steps_of(traj.u)
        ku = ku * scale
        for i in range(us.shape[1]):
            ax_u.step(ku, us[:, i], where="post", label=label if i == 0 else None, **style)
        if is_base:
            continue
        du = np.abs(traj.u - base.u).max(axis=1)
        dy = np.abs(traj.y - base.y).max(axis=1)
        ax_d.semilogy(
            np.arange(traj.steps) * scale,
            np.maximum(du, DIFFERENCE_FLOOR),
            color=colour,
            marker=".",
            label=f"{name}: u",
        )
        ax_d.semilogy(traj.time * scale, np.maximum(dy, DIFFERENCE_FLOOR), color=colour, ls="--", label=f"{name}: y")
    for ax, label in ((ax_x, "x(k)"), (ax_u, "u(k)"), (ax_y, "y(k)")):
        _finish(ax, label)
        _mark_delay(ax, base.delay * scale)
    if len(runs) == 1:
        ax_d.text(0.5, 0.5, "only one run: nothing to compare", transform=ax_d.transAxes, ha="center", va="center")
    _finish(ax_d, f"max |· − {baseline}|")
    ax_d.set_xlabel(axis_name)
    if title:
        fig.suptitle(title, fontsize="medium")
    if axes is None:
        fig.tight_layout()
    return fig


def _bound_lines(ax, bounds: Mapping | None, low: str, high: str, i: int) -> None:
    for key in (low, high):
        value = None if bounds is None else bounds.get(key)
        if value is None:
            continue
        v = np.ravel(np.asarray(value, dtype=float))
        v = v[i] if v.size > 1 else v[0]
        if np.isfinite(v):
            ax.axhline(v, color="0.25", lw=1.0, ls=(0, (2, 2)), zorder=1)


def plot_channels(
    runs: Mapping[str, Trajectory],
    title: str | None = None,
    bounds: Mapping | None = None,
    fig=None,
):
    """Several controllers' runs, one panel per output and per input channel.

    Left column: ``y_i(k)`` with the reference ``y_ref,i(k)`` (thin black,
    solid). Right column: ``u_j(k)`` as zero-order-hold steps. Each controller
    keeps one colour and one line style in every panel
    (:func:`controller_style`), so the runs stay apart in print and for
    colour-blind readers. Given ``bounds`` (``u_min``, ``u_max``, ``y_min``,
    ``y_max``: scalars or vectors) are drawn as dark dashed lines, whether or
    not a controller enforces them. The dotted vertical line marks ``k = d``.
    The legend sits in a panel of its own below the channels, covering no data.

    Parameters
    ----------
    runs:
        ``{name: Trajectory}``, all of one plant and length.
    title:
        Figure title.
    bounds:
        The bounds to draw, or ``None``.
    fig:
        A matplotlib figure to draw into (cleared first); a new one if None.

    Returns
    -------
    matplotlib.figure.Figure with ``2 max(ny, nu)`` channel axes (unused ones
    hidden) and one legend axes, the last of ``fig.axes``.
    """
    _check_runs(runs, None)
    first = next(iter(runs.values()))
    ny, nu = first.y.shape[1], first.u.shape[1]
    rows = max(ny, nu)
    legend_rows = 1 + (len(runs) + 1) // 4
    if fig is None:
        fig = _pyplot().figure(figsize=(11.0, 2.0 * rows + 0.45 * legend_rows + 0.8))
    else:
        fig.clear()
    grid = fig.add_gridspec(rows + 1, 2, height_ratios=[1.0] * rows + [0.22 * legend_rows + 0.1])
    axes_y = [fig.add_subplot(grid[i, 0]) for i in range(rows)]
    axes_u = [fig.add_subplot(grid[i, 1], sharex=axes_y[0]) for i in range(rows)]
    legend_ax = fig.add_subplot(grid[rows, :])
    legend_ax.axis("off")
    scale, axis_name = _time_scale(first)
    handles = []
    for index, (name, traj) in enumerate(runs.items()):
        colour, ls = controller_style(index)
        style = dict(color=colour, ls=ls, lw=1.5)
        for i in range(ny):
            (line,) = axes_y[i].plot(traj.time * scale, traj.y[:, i], **style)
        ku, us = _steps_of(traj.u)
        for j in range(nu):
            axes_u[j].step(ku * scale, us[:, j], where="post", **style)
        line.set_label(name)
        handles.append(line)
    for i in range(ny):
        (ref,) = axes_y[i].plot(first.time * scale, first.y_ref[:, i], color="k", lw=0.9, zorder=0, label="y_ref")
        _bound_lines(axes_y[i], bounds, "y_min", "y_max", i)
        _finish(axes_y[i], f"$y_{{{i + 1}}}$", legend=False)
        _mark_delay(axes_y[i], first.delay * scale)
    handles.append(ref)
    for j in range(nu):
        _bound_lines(axes_u[j], bounds, "u_min", "u_max", j)
        _finish(axes_u[j], f"$u_{{{j + 1}}}$", legend=False)
        _mark_delay(axes_u[j], first.delay * scale)
    for ax in axes_y[ny:] + axes_u[nu:]:
        ax.set_visible(False)
    axes_y[ny - 1].set_xlabel(axis_name)
    axes_u[nu - 1].set_xlabel(axis_name)
    if bounds and any(bounds.get(k) is not None for k in ("u_min", "u_max", "y_min", "y_max")):
        (b,) = legend_ax.plot([], [], color="0.25", lw=1.0, ls=(0, (2, 2)), label="bound given")
        handles.append(b)
    (dl,) = legend_ax.plot([], [], color="0.55", lw=0.9, ls=":", label=f"k = d = {first.delay}")
    handles.append(dl)
    legend_ax.legend(handles=handles, loc="center", ncol=min(4, len(handles)), fontsize="small", frameon=False)
    if title:
        fig.suptitle(title, fontsize="medium")
    fig.tight_layout()
    return fig


def plot_agreement(
    names: Sequence[str],
    u_error: Sequence[float],
    y_error: Sequence[float] | None = None,
    tolerance: float | Sequence[float] | None = None,
    title: str | None = None,
    fig=None,
    ax=None,
    colours: Sequence[str] | None = None,
):
    """Solver agreement: per controller, the largest deviation from the law on a log scale.

    Horizontal bars of ``max_k ||u(k) - u_law(k)||_2`` (and, when given,
    ``max_k ||y(k) - y_law(k)||_2`` beside them, hatched), with the tolerance
    each was held to as a tick. Every controller has its own colour
    (:func:`controller_style`, also on its name); a bar past its tolerance
    has a thick red edge and says ``> tol``. Exact zeros
    are drawn at :data:`DIFFERENCE_FLOOR`; NaN (a controller that failed) is
    a grey stub labelled "failed". The norms are Euclidean, as in
    :class:`~perfect_control.analysis.agreement.AgreementRow` (``max_du``, ``max_dy``),
    whose values these usually are (``perfect-control compare --plot-agreement``).

    Parameters
    ----------
    names:
        Controller names, one bar (pair) each.
    u_error, y_error:
        The deviations, one per name: Euclidean norms of ``u - u_law`` and
        ``y - y_law``, maximised over the steps (the labels say so).
    tolerance:
        One tolerance for all, or one per name; ``None`` draws none.
    title, fig:
        As in :func:`plot_trajectory`.
    ax:
        One matplotlib Axes to draw into instead.
    colours:
        One matplotlib colour per name (to match another figure's); default
        :func:`controller_style` in order.

    Returns
    -------
    matplotlib.figure.Figure with one axes.
    """
    names = [str(n) for n in names]
    m = len(names)
    du = np.asarray(u_error, dtype=float).reshape(-1)
    dy = None if y_error is None else np.asarray(y_error, dtype=float).reshape(-1)
    if m == 0 or du.size != m or (dy is not None and dy.size != m):
        raise DimensionError(
            f"plot_agreement needs one u_error (and y_error) per name: {m} names, {du.size} u errors"
            + ("" if dy is None else f", {dy.size} y errors")
            + "."
        )
    tol = None if tolerance is None else np.broadcast_to(np.asarray(tolerance, dtype=float), (m,))
    own_axes = ax is None
    fig, (ax,) = _figure_and_axes(fig, ax, 1, (7.0, 1.8 + 0.55 * m))
    pos = np.arange(m)[::-1].astype(float)
    height = 0.38 if dy is not None else 0.7
    colours = [controller_style(i)[0] for i in range(m)] if colours is None else [str(c) for c in colours]
    if len(colours) != m:
        raise DimensionError(f"plot_agreement needs one colour per name: {m} names, {len(colours)} colours.")
    series = [("max ‖u − u_law‖₂ (plain)", du, 0.0 if dy is None else height / 2, "")]
    if dy is not None:
        series.append(("max ‖y − y_law‖₂ (hatched)", dy, -height / 2, "///"))
    base = DIFFERENCE_FLOOR / 10  # bars start here: a log axis has no zero
    for _, values, offset, hatch in series:
        shown = np.where(np.isnan(values), DIFFERENCE_FLOOR, np.maximum(values, DIFFERENCE_FLOOR))
        over = np.zeros(m, dtype=bool) if tol is None else values > tol
        faces = ["0.75" if np.isnan(v) else c for v, c in zip(values, colours)]
        edges = [OVER_TOLERANCE_EDGE if o else "0.2" for o in over]
        ax.barh(
            pos + offset, shown - base, height=height, color=faces, edgecolor=edges, hatch=hatch, left=base,
            linewidth=[2.2 if o else 0.6 for o in over],
        )  # fmt: skip
        for p, v, x, o in zip(pos + offset, values, shown, over):
            text = " failed" if np.isnan(v) else f" {v:.1e}" + (" > tol" if o else "")
            ax.text(x, p, text, va="center", fontsize="x-small", color=OVER_TOLERANCE_EDGE if o else "k")
    from matplotlib.patches import Patch

    handles = [Patch(facecolor="white", edgecolor="0.2", hatch=h, label=lab) for lab, _, _, h in series]
    if tol is not None:
        ax.scatter(tol, pos, marker="|", s=600, color="k", zorder=3)
        handles.append(ax.scatter([], [], marker="|", s=200, color="k", label="tolerance"))
        handles.append(Patch(facecolor="white", edgecolor=OVER_TOLERANCE_EDGE, linewidth=2.2, label="past tolerance"))
    ax.set_xscale("log")
    finite = [v for _, values, _, _ in series for v in values if np.isfinite(v)]
    ax.set_xlim(base, max([DIFFERENCE_FLOOR, *finite]) * 1e3)  # room for the value labels
    ax.set_yticks(pos, names)
    ax.set_xlabel("largest Euclidean deviation from the closed-form law over the run")
    ax.grid(True, axis="x", alpha=0.3)
    ax.legend(
        handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.32 if m < 4 else -0.2), ncol=2, fontsize="small"
    )
    for tick, colour in zip(ax.get_yticklabels(), colours):
        tick.set_color(colour)
    if title:
        ax.set_title(title, fontsize="medium")
    if own_axes:
        fig.tight_layout()
    return fig
