"""Closed-loop metrics of a run: what a control engineer compares between the law and MPC.

For one closed-loop run (a :class:`~perfect_control.core.simulate.Trajectory`
of ``T`` steps: outputs ``y(0..T)``, inputs ``u(0..T-1)``) with the error
``e(k) = y(k) - y_ref(k)`` and the rate ``du(k) = u(k) - u(k-1)`` (``u(-1)``
from the run's history, zero for ``d = 1``), :func:`closed_loop_metrics` measures

``cost``
    ``J = sum_{k=d}^{T} ||e(k)||^2_Q + sum_{k=0}^{T-1} ||u(k)||^2_R + ||du(k)||^2_{R_delta}``.
    The output sum starts at ``k = d``: ``y(0), ..., y(d-1)`` are fixed by
    ``x(0)`` and the inputs issued before the start, the same for every
    controller, so counting them only adds a constant. Default weights
    ``Q = I``, ``R = R_delta = 0`` (the output cost alone).
``energy``
    ``sum_k ||u(k)||^2`` (unweighted).
``peak_u``, ``peak_du``
    ``max_{k,i} |u_i(k)|`` and ``max_{k,i} |du_i(k)|``.
``u_violation``, ``du_violation``, ``y_violation``
    The largest violation of the bounds given, ``max(0, u - u_max, u_min - u)``
    and likewise for ``du`` and for ``y(k)``, ``k >= d`` (the outputs the inputs
    can move); measured for every controller, also for one that ignores the
    bound (the law, an unbounded QP): :attr:`ClosedLoopMetrics.ignored_bounds`
    names those. ``violation_steps``: the steps ``k`` at which any bound is
    violated by more than ``violation_tol``.
``settling_step``, ``settling_time``
    The first ``k`` from which ``max_i |e_i(j)| <= band`` for every ``j >= k``
    (``None``: the run ends outside the band); in seconds, ``k dt``, when the
    plant has a sample time. The band is absolute; :func:`settling_band` gives
    the default, 2 % of the larger of the reference's and the initial error's
    magnitude.
``steady_offset``
    The mean of ``|e_i(k)|`` over the outputs and over the last 10 % of the
    samples (at least one): what remains when the run has settled.
``time_per_step``
    Mean wall time of one ``control`` call, seconds (measured by the caller).

:func:`controller_settings` reads what a controller was set up with
(:meth:`MPC.settings <perfect_control.mpc.controller.MPC.settings>`; a
:class:`~perfect_control.qp.one_step.OneStepQP`'s formulation, solver and
input bounds; nothing for the law) and :func:`honoured_bounds` which bounds it
enforces.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..core.plant import Plant
from ..core.simulate import Trajectory
from ..errors import InvalidParameterError
from ..mpc.settings import mpc_weights
from ..tables import format_number, format_seconds

__all__ = [
    "BOUND_NAMES",
    "ClosedLoopMetrics",
    "closed_loop_metrics",
    "settling_band",
    "controller_settings",
    "honoured_bounds",
    "given_bounds",
    "settings_text",
    "metrics_table",
    "metrics_legend",
    "METRIC_COLUMNS",
]

#: The bounds a comparison measures violations of, by name.
BOUND_NAMES = ("u_min", "u_max", "du_min", "du_max", "y_min", "y_max")

#: The share of the run, at its end, that the steady offset is averaged over.
STEADY_SHARE = 0.1
#: The default settling band, relative to the scale of the reference and the initial error.
SETTLING_SHARE = 0.02


@dataclass(frozen=True)
class ClosedLoopMetrics:
    """One controller's closed-loop run, measured (see the module docstring for each definition).

    Attributes
    ----------
    controller:
        The name it was given.
    steps:
        Control steps of the run.
    cost, output_cost, input_cost, rate_cost:
        ``J`` and its three parts (output part from ``k = d``).
    energy, peak_u, peak_du:
        ``sum ||u||^2``, ``max |u_i|``, ``max |du_i|``.
    u_violation, du_violation, y_violation:
        Largest violations of the bounds given (0 when none or no bound).
    violation_steps:
        Steps with some violation above ``violation_tol``.
    settling_step, settling_time:
        Settling as a step index and in seconds (``None``: not settled, or no ``dt``).
    band:
        The absolute settling band used.
    steady_offset:
        Mean ``|y_i - y_ref_i|`` over the last 10 % of the samples.
    time_per_step:
        Mean wall time of one ``control`` call, seconds (NaN when not measured).
    settings:
        The controller's settings (:func:`controller_settings`).
    ignored_bounds:
        The names of the given bounds the controller does not enforce.
    """

    controller: str
    steps: int
    cost: float
    output_cost: float
    input_cost: float
    rate_cost: float
    energy: float
    peak_u: float
    peak_du: float
    u_violation: float
    du_violation: float
    y_violation: float
    violation_steps: int
    settling_step: int | None
    settling_time: float | None
    band: float
    steady_offset: float
    time_per_step: float
    settings: dict[str, Any] = field(default_factory=dict, compare=False)
    ignored_bounds: tuple[str, ...] = ()


def _bound_arrays(bounds: dict[str, Any] | None, plant: Plant) -> dict[str, np.ndarray]:
    sizes = {"u": plant.nu, "du": plant.nu, "y": plant.ny}
    out = {}
    for name in BOUND_NAMES:
        kind, side = name.rsplit("_", 1)
        value = None if bounds is None else bounds.get(name)
        default = -np.inf if side == "min" else np.inf
        if value is None:
            out[name] = np.full(sizes[kind], default)
            continue
        arr = np.broadcast_to(np.asarray(value, dtype=float), (sizes[kind],)).copy()
        if np.isnan(arr).any():
            raise InvalidParameterError(f"bound {name} must hold numbers (inf for none), got {value!r}.")
        out[name] = arr
    return out


def given_bounds(bounds: dict[str, Any] | None) -> tuple[str, ...]:
    """The names of the bounds with a finite entry, in :data:`BOUND_NAMES` order."""
    if not bounds:
        return ()
    return tuple(
        n for n in BOUND_NAMES if bounds.get(n) is not None and np.isfinite(np.asarray(bounds[n], dtype=float)).any()
    )


def settling_band(traj: Trajectory, share: float = SETTLING_SHARE) -> float:
    """``share * max(max_{k,i} |y_ref_i(k)|, max_i |e_i(0)|)``: the default absolute settling band.

    It depends only on the reference and the initial error, which every
    controller of a comparison shares, so all are held to the same band.
    A zero scale (zero reference from rest) gives a band of zero.
    """
    scale = max(float(np.abs(traj.y_ref).max(initial=0.0)), float(np.abs(traj.output_error[0]).max(initial=0.0)))
    return share * scale


def _settling(err_inf: np.ndarray, band: float) -> int | None:
    outside = np.flatnonzero(err_inf > band)
    if outside.size == 0:
        return 0
    last = int(outside[-1])
    return None if last == err_inf.size - 1 else last + 1


def _excess(v: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Per row, the largest ``max(0, v - hi, lo - v)``."""
    if v.size == 0:
        return np.zeros(v.shape[0])
    return np.maximum(0.0, np.maximum(v - hi, lo - v)).max(axis=1)


def closed_loop_metrics(
    traj: Trajectory,
    plant: Plant,
    *,
    name: str = "",
    Q=1.0,
    R=0.0,
    R_delta=0.0,
    bounds: dict[str, Any] | None = None,
    band: float | None = None,
    time_per_step: float = float("nan"),
    violation_tol: float = 1e-7,
    settings: dict[str, Any] | None = None,
    ignored_bounds: tuple[str, ...] = (),
) -> ClosedLoopMetrics:
    """Measure one closed-loop run.

    Parameters
    ----------
    traj:
        The run.
    plant:
        Its plant (the delay d, the sizes).
    name:
        The controller's name.
    Q, R, R_delta:
        The weights of ``J`` (as for :class:`~perfect_control.mpc.controller.MPC`: scalar, diagonal or matrix).
    bounds:
        ``{"u_min": ..., "y_max": ...}`` (any of :data:`BOUND_NAMES`; scalars or vectors,
        ``None`` or infinite for none): the bounds the violations are measured against.
    band:
        The absolute settling band; default :func:`settling_band` of ``traj``.
    time_per_step:
        Mean wall time of one ``control`` call, if measured.
    violation_tol:
        A step counts in ``violation_steps`` when some violation exceeds this.
    settings, ignored_bounds:
        Recorded as given (see :class:`ClosedLoopMetrics`).

    Returns
    -------
    ClosedLoopMetrics
    """
    w = mpc_weights(plant, Q, R, R_delta)
    d = plant.delay
    e = traj.output_error
    u = traj.u
    prev = traj.u_history[0] if traj.u_history.shape[0] else np.zeros(plant.nu)
    du = np.diff(np.vstack([prev, u]), axis=0)
    output_cost = float(np.einsum("ij,jk,ik->", e[d:], w.Q, e[d:]))
    input_cost = float(np.einsum("ij,jk,ik->", u, w.R, u))
    rate_cost = float(np.einsum("ij,jk,ik->", du, w.R_delta, du))
    b = _bound_arrays(bounds, plant)
    v_u = _excess(u, b["u_min"], b["u_max"])
    v_du = _excess(du, b["du_min"], b["du_max"])
    v_y = _excess(traj.y, b["y_min"], b["y_max"])
    v_y[:d] = 0.0  # y(0..d-1) no input can move
    per_step = np.maximum(v_y[: u.shape[0]], np.maximum(v_u, v_du)) if u.shape[0] else np.zeros(0)
    per_step = np.concatenate([per_step, v_y[u.shape[0] :]])
    band = settling_band(traj) if band is None else float(band)
    err_inf = np.abs(e).max(axis=1)
    settle = _settling(err_inf, band)
    tail = max(1, math.ceil(STEADY_SHARE * e.shape[0]))
    dt = traj.dt
    return ClosedLoopMetrics(
        controller=name,
        steps=traj.steps,
        cost=output_cost + input_cost + rate_cost,
        output_cost=output_cost,
        input_cost=input_cost,
        rate_cost=rate_cost,
        energy=float(np.sum(u**2)),
        peak_u=float(np.abs(u).max(initial=0.0)),
        peak_du=float(np.abs(du).max(initial=0.0)),
        u_violation=float(v_u.max(initial=0.0)),
        du_violation=float(v_du.max(initial=0.0)),
        y_violation=float(v_y.max(initial=0.0)),
        violation_steps=int(np.count_nonzero(per_step > violation_tol)),
        settling_step=settle,
        settling_time=None if settle is None or dt is None else settle * float(dt),
        band=band,
        steady_offset=float(np.abs(e[-tail:]).mean()) if e.size else float("nan"),
        time_per_step=float(time_per_step),
        settings=dict(settings or {}),
        ignored_bounds=tuple(ignored_bounds),
    )


# --------------------------------------------------------------------------- what a controller was set up with
def _side(v) -> list | None:
    arr = np.asarray(v, dtype=float).reshape(-1)
    return None if not np.isfinite(arr).any() else [None if not np.isfinite(e) else float(e) for e in arr]


def controller_settings(controller: Any) -> dict[str, Any]:
    """What ``controller`` was set up with, as plain data.

    ``controller.settings()`` when it has one (:class:`~perfect_control.mpc.controller.MPC`:
    horizon, weights, bounds, formulation, solver); for a
    :class:`~perfect_control.qp.one_step.OneStepQP` its formulation, solver and
    input bounds; ``{"controller": "law"}`` for the law; ``{}`` otherwise.
    A wrapper that forwards attributes (``__getattr__``) is seen through.
    """
    from ..core.law import PerfectControl
    from ..qp.one_step import OneStepQP

    inner = controller
    while hasattr(inner, "_inner"):
        inner = inner._inner
    settings = getattr(inner, "settings", None)
    if callable(settings):
        return dict(settings())
    if isinstance(inner, OneStepQP):
        problem = inner.problem
        return {
            "controller": "one-step QP",
            "formulation": inner.formulation,
            "solver": inner.solver_name,
            "u_min": _side(problem.u_min),
            "u_max": _side(problem.u_max),
        }
    if isinstance(inner, PerfectControl):
        return {"controller": "law"}
    return {}


def honoured_bounds(settings: dict[str, Any]) -> tuple[str, ...]:
    """The names of :data:`BOUND_NAMES` that a controller with these settings enforces (a finite entry)."""
    out = []
    for name in BOUND_NAMES:
        value = settings.get(name)
        if value is not None and any(v is not None and np.isfinite(v) for v in np.ravel(np.asarray(value, object))):
            out.append(name)
    return tuple(out)


def _compact(value: Any) -> str | None:
    """A setting in a few characters: ``0.1 I``, ``diag[1, 2]``, ``-1`` (every entry), ``[-1, 2]``; None if absent."""
    if value is None:
        return None
    if isinstance(value, (list, tuple)) and value and all(isinstance(r, (list, tuple)) for r in value):
        W = np.array(value, dtype=float)
        diag = np.diag(W)
        if np.count_nonzero(W - np.diag(diag)) == 0:
            if np.all(diag == diag[0]):
                return "0" if diag[0] == 0 else f"{diag[0]:g} I"
            return "diag[" + ", ".join(f"{v:g}" for v in diag) + "]"
        return f"matrix ({W.shape[0]}x{W.shape[1]})"
    if isinstance(value, (list, tuple)):
        if all(v is None for v in value):
            return None
        texts = ["none" if v is None else f"{v:g}" for v in value]
        return texts[0] if len(set(texts)) == 1 else "[" + ", ".join(texts) + "]"
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def settings_text(settings: dict[str, Any]) -> str:
    """The settings on one line, weights and bounds compact, absent bounds left out.

    ``{"controller": "law"}`` reads ``"law: no weights, no bounds"``.
    """
    if settings.get("controller") == "law" and len(settings) == 1:
        return "law: no weights, no bounds (it ignores every bound)"
    parts = [(k, _compact(v)) for k, v in settings.items() if k != "controller"]
    return ", ".join(f"{k}={t}" for k, t in parts if t is not None)


# --------------------------------------------------------------------------- the table
#: The columns of :func:`metrics_table`: (attribute, title).
METRIC_COLUMNS = (
    ("controller", "controller"),
    ("cost", "J (k>=d)"),
    ("energy", "sum|u|^2"),
    ("peak_u", "peak|u|"),
    ("peak_du", "peak|du|"),
    ("violation", "bound viol."),
    ("settling", "settles"),
    ("steady_offset", "offset"),
    ("time_per_step", "time/step"),
    ("ignored_bounds", "ignores"),
)


def _violation_text(m: ClosedLoopMetrics) -> str:
    parts = [(k, getattr(m, f"{k}_violation")) for k in ("u", "du", "y")]
    worst = max(v for _, v in parts)
    if worst == 0.0:
        return "0"
    return ", ".join(f"{k} {v:.2g}" for k, v in parts if v > 0) + f" ({m.violation_steps} st.)"


def _settling_text(m: ClosedLoopMetrics) -> str:
    if m.settling_step is None:
        return "never"
    return f"k={m.settling_step}" + ("" if m.settling_time is None else f" ({m.settling_time:.3g} s)")


def _metric_cell(m: ClosedLoopMetrics, key: str) -> str:
    if key == "violation":
        return _violation_text(m)
    if key == "settling":
        return _settling_text(m)
    if key == "ignored_bounds":
        return ",".join(m.ignored_bounds) or "-"
    if key == "time_per_step":
        return format_seconds(m.time_per_step) if np.isfinite(m.time_per_step) else "-"
    value = getattr(m, key)
    return format_number(value) if isinstance(value, float) else str(value)


def metrics_table(metrics) -> tuple[list[str], list[list[str]]]:
    """Headers and text cells of the closed-loop table, one row per :class:`ClosedLoopMetrics`."""
    heads = [t for _, t in METRIC_COLUMNS]
    return heads, [[_metric_cell(m, k) for k, _ in METRIC_COLUMNS] for m in metrics]


def metrics_legend(metrics, weights: dict[str, Any] | None = None) -> list[str]:
    """The lines that define the closed-loop table's columns, with the weights of J and the band."""
    w = weights or {}
    wtext = ", ".join(f"{k} = {w.get(k, dflt)}" for k, dflt in (("Q", "I"), ("R", 0), ("R_delta", 0)))
    bands = sorted({f"{m.band:.3g}" for m in metrics})
    return [
        f"J (k>=d) = sum_{{k>=d}} ||y - y_ref||^2_Q + sum_k ||u||^2_R + ||du||^2_R_delta with {wtext}; "
        "du(k) = u(k) - u(k-1); peak: largest |entry|",
        "bound viol.: largest violation of the bounds given (y from k = d), for every controller, with the number "
        "of steps violated; ignores: the given bounds that controller does not enforce (the law ignores all, an "
        "unbounded QP the input bounds, the one-step QP the rate and output bounds)",
        f"settles: first k from which every |y_i - y_ref_i| stays within the band {' / '.join(bands)} "
        "(2 % of max(|y_ref|, |e(0)|) unless given); offset: mean |y_i - y_ref_i| over the last 10 % of the run",
    ]
