"""Closed-loop simulation of a delayed plant under any controller.

At every step ``k = 0, ..., steps-1`` the controller is asked for ``u(k)``
given ``x(k)``, ``u_past = [u(k-1), ..., u(k-d+1)]`` (newest first) and the
reference ``y_ref(k+d)``; then the plant moves on with the input that reaches
it now, which is ``u(k-d+1)``:

.. math::  x(k+1) = A x(k) + B u(k-d+1) + w(k), \\qquad y(k) = C x(k).

Inputs with negative time index come from ``u_history`` (zeros by default).

Validation happens where data enters: :func:`simulate` checks ``x0``,
``u_history``, ``y_ref`` and the disturbance once, before the loop, and each
input a controller returns as it comes back. What the loop hands the
controller (``x(k)``, ``u_past``, ``y_ref(k+d)``) are rows of those checked
float arrays, of the exact shapes the controller expects, so the controller's
own check of its arguments takes its cheap path
(:class:`~perfect_control.core._step_inputs.StepInputBuffer`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from .._validation import as_positive_int, as_real_array, as_vector
from ..errors import DimensionError, InvalidTypeError, NonFiniteError
from ._step_inputs import is_exact_finite
from .plant import Plant, as_plant

__all__ = [
    "Controller",
    "Trajectory",
    "trajectory_columns",
    "trajectory_table",
    "simulate",
    "BatchTrajectory",
    "simulate_batch",
]


class Controller(Protocol):
    """Anything with ``control(x, u_past, y_ref) -> u``: the law, a QP, an MPC."""

    def control(self, x: np.ndarray, u_past: np.ndarray, y_ref: np.ndarray | None) -> np.ndarray: ...


@dataclass(frozen=True)
class Trajectory:
    """A closed-loop run, time-major.

    Attributes
    ----------
    x: (steps+1, n)
        States ``x(0) ... x(steps)``.
    u: (steps, nu)
        Inputs ``u(0) ... u(steps-1)`` as the controller issued them (each
        reaches the plant ``d-1`` steps later).
    y: (steps+1, ny)
        Outputs ``y(k) = C x(k)``.
    y_ref: (steps+1, ny)
        The reference at each time ``k``, aligned with ``y``; at step k the
        controller was given ``y_ref(k+d)``.
    u_history: (d-1, nu)
        Inputs before the start, newest first (``u(-1)`` first).
    delay:
        The plant's delay d.
    """

    x: np.ndarray
    u: np.ndarray
    y: np.ndarray
    y_ref: np.ndarray
    u_history: np.ndarray
    delay: int

    @property
    def steps(self) -> int:
        """Number of control steps."""
        return self.u.shape[0]

    @property
    def time(self) -> np.ndarray:
        """The time indices ``0 ... steps`` of ``x`` and ``y``."""
        return np.arange(self.steps + 1)

    @property
    def output_error(self) -> np.ndarray:
        """``y(k) - y_ref(k)``, shape (steps+1, ny)."""
        return self.y - self.y_ref

    def to_pandas(self):
        """The run as a ``pandas.DataFrame`` indexed by ``k``, columns ``x1.., u1.., y1.., y_ref1..``.

        ``u`` is NaN in the last row (``u(steps)`` is never computed). Needs
        pandas (``pip install pandas``); the columns are those of
        :func:`trajectory_table`, as in the CSV files of :mod:`perfect_control.io.results`.
        """
        try:
            import pandas as pd
        except ImportError:
            raise ImportError(
                "Trajectory.to_pandas() needs pandas, which is not installed; install it with `pip install pandas`."
            ) from None
        columns, table = trajectory_table(self)
        frame = pd.DataFrame(table[:, 1:], columns=columns[1:], index=pd.RangeIndex(self.steps + 1, name="k"))
        return frame


def trajectory_columns(n: int, nu: int, ny: int) -> list[str]:
    """The column names ``k, x1.., u1.., y1.., y_ref1..`` for the given sizes."""
    return (
        ["k"]
        + [f"x{i + 1}" for i in range(n)]
        + [f"u{i + 1}" for i in range(nu)]
        + [f"y{i + 1}" for i in range(ny)]
        + [f"y_ref{i + 1}" for i in range(ny)]
    )


def trajectory_table(traj: Trajectory) -> tuple[list[str], np.ndarray]:
    """``(columns, table)``: the trajectory as one float table of shape (steps+1, columns).

    One row per time ``k = 0 ... steps``, columns :func:`trajectory_columns`.
    The ``u`` cells of the last row (``u(steps)`` is never computed) are NaN.
    """
    u = np.vstack([traj.u, np.full((1, traj.u.shape[1]), np.nan)])
    table = np.hstack([traj.time[:, None].astype(float), traj.x, u, traj.y, traj.y_ref])
    return trajectory_columns(traj.x.shape[1], traj.u.shape[1], traj.y.shape[1]), table


def _reference_function(y_ref, plant: Plant, steps: int) -> Callable[[int], np.ndarray]:
    ny = plant.ny
    if y_ref is None:
        zero = np.zeros(ny)
        return lambda k: zero
    if callable(y_ref):

        def from_callable(k: int) -> np.ndarray:
            return as_vector(y_ref(k), f"y_ref({k})", ny)

        return from_callable
    arr = as_real_array(y_ref, "y_ref")
    if arr.ndim == 1 or (arr.ndim == 2 and arr.shape == (ny, 1)):
        const = as_vector(arr, "y_ref", ny)
        return lambda k: const
    if arr.ndim != 2 or arr.shape[1] != ny or arr.shape[0] < steps + 1:
        raise DimensionError(
            f"y_ref over time must have shape (T, ny) = (T >= steps + 1 = {steps + 1}, {ny}), "
            f"row k being y_ref(k), got {arr.shape}. Pass a vector of length {ny} for a constant reference."
        )
    if not np.isfinite(arr).all():
        raise NonFiniteError("y_ref must be finite; it holds NaN or inf.")
    last = arr.shape[0] - 1
    return lambda k: arr[min(k, last)]


def _disturbance_function(disturbance, plant: Plant, steps: int) -> Callable[[int], np.ndarray | None]:
    if disturbance is None:
        return lambda k: None
    if callable(disturbance):
        return lambda k: as_vector(disturbance(k), f"disturbance({k})", plant.n)
    arr = as_real_array(disturbance, "disturbance")
    if arr.shape != (steps, plant.n):
        raise DimensionError(
            f"disturbance must have shape (steps, n) = ({steps}, {plant.n}), row k being w(k), got {arr.shape}."
        )
    if not np.isfinite(arr).all():
        raise NonFiniteError("disturbance must be finite; it holds NaN or inf.")
    return lambda k: arr[k]


def simulate(
    plant: Plant,
    controller: Any,
    x0,
    steps: int,
    y_ref=None,
    u_history=None,
    disturbance=None,
) -> Trajectory:
    """Run ``controller`` on ``plant`` from ``x0`` for ``steps`` steps.

    Parameters
    ----------
    plant:
        The plant.
    controller:
        Any object with ``control(x, u_past, y_ref) -> u``.
    x0:
        Initial state, length n.
    steps:
        Number of control steps (>= 1).
    y_ref:
        ``None`` (zero), a constant vector (ny,), an array (T, ny) with row k
        the reference at time k (T >= steps + 1; later rows are held at the
        last one), or a callable ``k -> y_ref(k)``.
    u_history:
        ``[u(-1), ..., u(-d+1)]``, shape (d-1, nu); ``None`` means zeros.
    disturbance:
        ``w(k)`` added to the state update: an array (steps, n) or a callable
        ``k -> w(k)``.

    Returns
    -------
    Trajectory

    Raises
    ------
    NonFiniteError
        The closed loop overflowed: a controller's input or a state is not
        finite; the message names the step (a trajectory never holds NaN or inf).
    """
    as_plant(plant)
    if not callable(getattr(controller, "control", None)):
        raise InvalidTypeError(
            f"controller must have a method control(x, u_past, y_ref), got {type(controller).__name__}."
        )
    return _closed_loop(plant, controller, x0, steps, y_ref, u_history, disturbance, check_u=True)


def _closed_loop(
    plant: Plant, controller: Any, x0, steps: int, y_ref, u_history, disturbance, *, check_u: bool
) -> Trajectory:
    """The loop of :func:`simulate`, for a plant and a controller already checked.

    ``check_u=False`` leaves out the check of each input the controller
    returns: only for a caller whose controller checks its own answers (the
    agreement comparison's probe checks every answer and ends the run on a
    bad one).
    """
    steps = as_positive_int(steps, "steps")
    d, n, nu = plant.delay, plant.n, plant.nu
    x = plant.check_state(x0)
    history = np.array(plant.check_history(u_history, "u_history"))
    reference = _reference_function(y_ref, plant, steps)
    w = _disturbance_function(disturbance, plant, steps)

    A, B = plant.A, plant.B
    u_shape = (nu,)
    xs = np.empty((steps + 1, n))
    us = np.empty((steps, nu))
    refs = np.empty((steps + 1, plant.ny))
    # All inputs in time order: u(-d+1), ..., u(-1), u(0), ...; index of u(j) is j + d - 1.
    inputs = np.empty((steps + d - 1, nu))
    inputs[: d - 1] = history[::-1]
    xs[0] = x
    for k in range(steps):
        refs[k] = reference(k)
        u_past = inputs[k : k + d - 1][::-1]  # u(k-1), ..., u(k-d+1)
        try:
            u = controller.control(xs[k], u_past, reference(k + d))
        except NonFiniteError as exc:  # the loop's own data overflowed (its inputs were checked): name the step
            raise _at_step(exc, k, xs[k]) from None
        if check_u and not is_exact_finite(u, u_shape):  # the cheap check, else the full one
            u = _checked_input(u, k, controller, nu)
        us[k] = u
        inputs[k + d - 1] = u
        x_next = A @ xs[k] + B @ inputs[k]  # inputs[k] is u(k-d+1)
        wk = w(k)
        if wk is not None:
            x_next = x_next + wk
        xs[k + 1] = x_next
    refs[steps] = reference(steps)
    if not np.isfinite(xs[steps]).all():
        raise NonFiniteError(
            f"the closed loop overflowed: the state x({steps}) = A x({steps - 1}) + B u({steps - d}) is not finite. "
            "Rescale the plant's units, or check that the loop is stable."
        )
    ys = xs @ plant.C.T
    for a in (xs, us, ys, refs, history):
        a.setflags(write=False)
    return Trajectory(x=xs, u=us, y=ys, y_ref=refs, u_history=history, delay=d)


def _at_step(exc: NonFiniteError, k: int, x: np.ndarray) -> NonFiniteError:
    """The controller's ``NonFiniteError`` at step k, saying where the loop overflowed."""
    cause = ""
    if not np.isfinite(x).all():
        cause = f" The state x({k}) itself is not finite: the closed loop overflowed at step {k - 1}."
    advice = " Rescale the plant's units, or check that the loop is stable."
    return type(exc)(f"at step {k} of the closed loop: {exc}{cause}{advice}")


def _checked_input(u, k: int, controller: Any, nu: int) -> np.ndarray:
    """A controller's answer at step k as a finite input vector of length nu, or the package's error naming both."""
    try:
        return as_vector(u, f"the controller's u({k})", nu)
    except (DimensionError, NonFiniteError, InvalidTypeError) as exc:
        raise type(exc)(f"{exc} The controller {type(controller).__name__} returned it at step {k}.") from None


@dataclass(frozen=True)
class BatchTrajectory:
    """Closed-loop runs from many initial states at once, batch-major then time-major.

    ``x`` (batch, steps+1, n), ``u`` (batch, steps, nu), ``y`` (batch, steps+1, ny),
    ``y_ref`` (steps+1, ny) shared by the batch. ``run(i)`` is run i as a
    :class:`Trajectory`.
    """

    x: np.ndarray
    u: np.ndarray
    y: np.ndarray
    y_ref: np.ndarray
    u_history: np.ndarray
    delay: int

    @property
    def batch_size(self) -> int:
        return self.x.shape[0]

    def run(self, i: int) -> Trajectory:
        """Run ``i`` of the batch as an ordinary :class:`Trajectory`."""
        return Trajectory(self.x[i], self.u[i], self.y[i], self.y_ref, self.u_history[i], self.delay)


def simulate_batch(plant: Plant, law: Any, x0s, steps: int, y_ref=None, u_history=None) -> BatchTrajectory:
    """Closed loop of a *linear* law from many initial states at once, vectorised over the batch.

    The law must be a static feedback ``u(k) = G [x(k); vec(u_past); y_ref(k+d)]`` exposing
    ``gain`` (as :class:`~perfect_control.PerfectControl` does). Each step is one matrix
    product over the whole batch instead of one Python call per run; the result equals
    looping :func:`simulate` run by run.

    Parameters
    ----------
    x0s: (batch, n) initial states.
    y_ref: as in :func:`simulate`, shared by all runs (callables are evaluated once per step).
    u_history: ``None``, one history (d-1, nu) for all runs, or (batch, d-1, nu).

    Raises
    ------
    NonFiniteError
        A run overflowed: the message names the first step at which an input
        or a state of a run is not finite, and that run (its row of ``x0s``),
        where :func:`simulate` of that run raises at the same step.
    """
    as_plant(plant)
    G = getattr(law, "gain", None)
    d, n, nu, ny = plant.delay, plant.n, plant.nu, plant.ny
    width = n + (d - 1) * nu + ny
    if not isinstance(G, np.ndarray) or G.shape != (nu, width):
        raise InvalidTypeError(
            f"simulate_batch needs a linear law with a gain matrix of shape ({nu}, {width}) "
            f"(such as PerfectControl for this plant), got {type(law).__name__}. Use simulate() for other controllers."
        )
    steps = as_positive_int(steps, "steps")
    X0 = as_real_array(x0s, "x0s")
    if X0.ndim != 2 or X0.shape[1] != n or X0.shape[0] == 0:
        raise DimensionError(f"x0s must have shape (batch, n) = (batch >= 1, {n}), got {X0.shape}.")
    if not np.isfinite(X0).all():
        raise NonFiniteError("x0s must be finite; it holds NaN or inf.")
    batch = X0.shape[0]
    if u_history is None:
        hist = np.zeros((batch, d - 1, nu))
    else:
        H = as_real_array(u_history, "u_history")
        if H.shape == (d - 1, nu):
            H = np.broadcast_to(H, (batch, d - 1, nu))
        if H.shape != (batch, d - 1, nu):
            raise DimensionError(
                f"u_history must have shape (d-1, nu) = ({d - 1}, {nu}) or (batch, d-1, nu) = "
                f"({batch}, {d - 1}, {nu}), got {H.shape}."
            )
        if not np.isfinite(H).all():
            raise NonFiniteError("u_history must be finite; it holds NaN or inf.")
        hist = np.array(H)
    reference = _reference_function(y_ref, plant, steps)
    Gx, Gu, Gr = G[:, :n], G[:, n : n + (d - 1) * nu], G[:, n + (d - 1) * nu :]
    xs = np.empty((batch, steps + 1, n))
    us = np.empty((batch, steps, nu))
    refs = np.array([reference(k) for k in range(steps + 1)])
    inputs = np.empty((batch, steps + d - 1, nu))  # u(j) at index j + d - 1
    inputs[:, : d - 1] = hist[:, ::-1]
    xs[:, 0] = X0
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow is refused below, naming its step and run
        for k in range(steps):
            past = inputs[:, k : k + d - 1][:, ::-1].reshape(batch, -1)  # u(k-1), ..., u(k-d+1)
            u = xs[:, k] @ Gx.T + past @ Gu.T + reference(k + d) @ Gr.T
            us[:, k] = u
            inputs[:, k + d - 1] = u
            xs[:, k + 1] = xs[:, k] @ plant.A.T + inputs[:, k] @ plant.B.T
    _refuse_overflow(xs, us)
    ys = xs @ plant.C.T
    return BatchTrajectory(x=xs, u=us, y=ys, y_ref=refs, u_history=hist, delay=d)


def _refuse_overflow(xs: np.ndarray, us: np.ndarray) -> None:
    """Raise ``NonFiniteError`` naming the first step (and its run) at which ``u(k)`` or ``x(k+1)`` is not finite.

    The same runs under :func:`simulate` raise at that step; a batch is
    checked once, after the loop (one pass over the arrays).
    """
    if np.isfinite(xs).all() and np.isfinite(us).all():
        return
    bad_u = ~np.isfinite(us).all(axis=2)  # (batch, steps): u(k)
    bad_x = ~np.isfinite(xs[:, 1:]).all(axis=2)  # (batch, steps): x(k+1), computed at step k
    bad = bad_u | bad_x
    k = int(np.flatnonzero(bad.any(axis=0))[0])
    run = int(np.flatnonzero(bad[:, k])[0])
    what = f"the input u({k})" if bad_u[run, k] else f"the state x({k + 1})"
    raise NonFiniteError(
        f"simulate_batch: run {run} (row {run} of x0s) overflowed at step {k}: {what} is not finite. "
        "Rescale the plant's units, or check that the loop is stable (simulate() raises at the same step)."
    )
