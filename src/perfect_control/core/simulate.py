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
from typing import Any, Protocol

import numpy as np

from .._validation import as_positive_int, as_real_array, as_vector
from ..errors import DimensionError, InvalidTypeError, NonFiniteError, PerfectControlError
from ._batch_loops import batch_loop, predicted_state_gain, predicted_state_loop
from ._blas import single_threaded_blas
from ._budget import require_memory, trajectory_bytes
from ._step_inputs import is_exact_finite
from .plant import Plant, as_plant
from .trajectory import BatchTrajectory, Trajectory, trajectory_columns, trajectory_table

__all__ = [
    "Controller",
    "Trajectory",
    "trajectory_columns",
    "trajectory_table",
    "simulate",
    "BatchTrajectory",
    "simulate_batch",
    "check_run_size",
]


class Controller(Protocol):
    """Anything with ``control(x, u_past, y_ref) -> u``: the law, a QP, an MPC."""

    def control(self, x: np.ndarray, u_past: np.ndarray, y_ref: np.ndarray | None) -> np.ndarray: ...


def _reference_source(y_ref, plant: Plant, steps: int):
    """``y_ref`` checked, as ``(constant, rows, fn)``, one of them set: a constant vector (``None``: zero), an
    array (T, ny) with row k at time k (later times hold its last row), or a callable ``k -> y_ref(k)``."""
    ny = plant.ny
    if y_ref is None:
        return np.zeros(ny), None, None
    if callable(y_ref):

        def from_callable(k: int) -> np.ndarray:
            return as_vector(y_ref(k), f"y_ref({k})", ny)

        return None, None, from_callable
    arr = as_real_array(y_ref, "y_ref")
    if arr.ndim == 1 or (arr.ndim == 2 and arr.shape == (ny, 1)):
        return as_vector(arr, "y_ref", ny), None, None
    if arr.ndim != 2 or arr.shape[1] != ny or arr.shape[0] < steps + 1:
        raise DimensionError(
            f"y_ref over time must have shape (T, ny) = (T >= steps + 1 = {steps + 1}, {ny}), "
            f"row k being y_ref(k), got {arr.shape}. Pass a vector of length {ny} for a constant reference."
        )
    if not np.isfinite(arr).all():
        raise NonFiniteError("y_ref must be finite; it holds NaN or inf.")
    return None, arr, None


def _reference_function(y_ref, plant: Plant, steps: int) -> Callable[[int], np.ndarray]:
    const, arr, fn = _reference_source(y_ref, plant, steps)
    if const is not None:
        return lambda k: const
    if arr is not None:
        last = arr.shape[0] - 1
        return lambda k: arr[min(k, last)]
    return fn


def _reference_rows(y_ref, plant: Plant, steps: int, start: int, stop: int) -> np.ndarray:
    """``y_ref(start), ..., y_ref(stop - 1)`` as rows (a callable evaluated once per time), or the one row of a
    constant reference."""
    const, arr, fn = _reference_source(y_ref, plant, steps)
    if const is not None:
        return const[None, :]
    if arr is not None:
        return arr[np.minimum(np.arange(start, stop), arr.shape[0] - 1)]
    return np.array([fn(k) for k in range(start, stop)]).reshape(stop - start, plant.ny)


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


def check_run_size(plant: Plant, steps: int, batch: int = 1, runs: int = 1) -> None:
    """Refuse a run whose trajectories (``runs`` of them, each of ``batch`` initial states) would not fit in memory.

    Raises
    ------
    InvalidParameterError
        The estimate (``(steps + 1) (n + 2 nu + ny)`` floats per run) is over the memory limit.
    """
    n, nu, ny = plant.n, plant.nu, plant.ny

    def what() -> str:
        many = f", {batch} initial states" if batch > 1 else (f", {runs} runs" if runs > 1 else "")
        return f"steps = {steps} ({steps + 1} rows of n + nu + ny = {n + nu + ny} numbers{many})"

    nbytes = runs * trajectory_bytes(n, nu, ny, steps, plant.delay, batch)
    require_memory(nbytes, what, "Simulate fewer steps, or split the run into shorter ones.")


def simulate(
    plant: Plant,
    controller: Any,
    x0,
    steps: int,
    y_ref=None,
    u_history=None,
    disturbance=None,
    *,
    preview: bool = True,
    input_disturbance=None,
    output_disturbance=None,
    measurement_noise=None,
    seed: int | None = None,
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
    preview:
        A controller with an integer attribute ``preview`` = P >= 1 (an
        :class:`~perfect_control.mpc.controller.MPC`: its horizon) is handed
        the reference preview ``y_ref(k+d), ..., y_ref(k+d+P-1)`` as a (P, ny)
        array instead of the vector ``y_ref(k+d)``, so it can act on a change
        of the reference known in advance (rows past the end of an array
        reference hold its last row). ``preview=False`` hands every controller
        ``y_ref(k+d)`` alone (the MPC then holds it over its horizon).
    input_disturbance:
        ``p_u(k)`` added to the input that reaches the plant, ``B (u(k-d+1) + p_u(k))``:
        a vector (nu,) held constant, an array (steps, nu) or a callable.
    output_disturbance:
        ``p_y(k)`` added to the output, ``y(k) = C x(k) + p_y(k)``: a vector (ny,),
        an array (steps+1, ny) or a callable. :attr:`Trajectory.y` includes it.
    measurement_noise:
        ``v(k)`` added to what an output-feedback controller measures,
        ``y_m(k) = y(k) + v(k)``: a standard deviation (white Gaussian noise drawn
        from ``numpy.random.default_rng(seed)``), an array (steps+1, ny) or a callable.
        Kept in :attr:`Trajectory.y_measured`; ``y`` stays noise-free.
    seed:
        The seed of ``measurement_noise`` given as a standard deviation.

    Output feedback
        A controller with a method ``control_from_output(y, u_past, y_ref)``
        (:class:`~perfect_control.core.estimation.OutputFeedback`) is handed the
        measured output ``y_m(k)`` instead of the state; any other controller
        gets the true state ``x(k)``, and so never sees an output disturbance.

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
    ahead = preview_length(controller) if preview else 0
    extras = (input_disturbance, output_disturbance, measurement_noise)
    if callable(getattr(controller, "control_from_output", None)) or any(e is not None for e in extras):
        return _disturbed_loop(plant, controller, x0, steps, y_ref, u_history, disturbance, extras, seed, ahead)
    return _closed_loop(plant, controller, x0, steps, y_ref, u_history, disturbance, check_u=True, preview=ahead)


def preview_length(controller: Any) -> int:
    """The length P of the reference preview a controller asks for (its ``preview`` attribute), 0 for none."""
    P = getattr(controller, "preview", None)
    if isinstance(P, (int, np.integer)) and not isinstance(P, bool) and P >= 1:
        return int(P)
    return 0


def _previewed(reference: Callable[[int], np.ndarray], P: int):
    """``(row, ahead)``: ``row`` is ``reference`` evaluated once per time (callables too), ``ahead`` is
    ``k -> [y_ref(k), ..., y_ref(k+P-1)]`` (P, ny) from the same rows."""
    cache: dict[int, np.ndarray] = {}

    def row(j: int) -> np.ndarray:
        r = cache.get(j)
        if r is None:
            r = cache[j] = reference(j)
        return r

    return row, lambda k: np.array([row(k + i) for i in range(P)])


@np.errstate(over="ignore", invalid="ignore")  # a run that overflows is reported with its step, not warned about
def _closed_loop(
    plant: Plant,
    controller: Any,
    x0,
    steps: int,
    y_ref,
    u_history,
    disturbance,
    *,
    check_u: bool,
    preview: int = 0,
) -> Trajectory:
    """The loop of :func:`simulate`, for a plant and a controller already checked.

    ``check_u=False`` leaves out the check of each input the controller
    returns: only for a caller whose controller checks its own answers (the
    agreement comparison's probe checks every answer and ends the run on a
    bad one).
    """
    steps = as_positive_int(steps, "steps")
    d, n, nu = plant.delay, plant.n, plant.nu
    check_run_size(plant, steps)
    x = plant.check_state(x0, "x0")
    history = np.array(plant.check_history(u_history, "u_history"))
    reference = _reference_function(y_ref, plant, steps)
    w = _disturbance_function(disturbance, plant, steps)
    ahead = reference
    if preview:
        reference, ahead = _previewed(reference, preview)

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
            u = controller.control(xs[k], u_past, ahead(k + d))
        except PerfectControlError as exc:  # refused x(k): say that the loop diverged, and where
            if not np.isfinite(xs[k]).all():
                raise _diverged(xs, k, controller) from exc
            if isinstance(exc, NonFiniteError):  # the loop's own data overflowed (its inputs were checked)
                raise _at_step(exc, k, xs[k]) from None
            raise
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
    if not np.isfinite(xs).all():  # a controller that accepted a non-finite state
        raise _diverged(xs, int(np.flatnonzero(~np.isfinite(xs).all(axis=1))[0]), controller)
    ys = xs @ plant.C.T
    for a in (xs, us, ys, refs, history):
        a.setflags(write=False)
    return Trajectory(x=xs, u=us, y=ys, y_ref=refs, u_history=history, delay=d, dt=plant.dt)


def _signal(value, name: str, rows: int, size: int) -> Callable[[int], np.ndarray] | None:
    """A disturbance signal ``k -> vector``: ``None``, a constant vector, an array (rows, size) or a callable."""
    if value is None:
        return None
    if callable(value):
        return lambda k: as_vector(value(k), f"{name}({k})", size)
    arr = as_real_array(value, name)
    if arr.ndim == 1:
        const = as_vector(arr, name, size)
        return lambda k: const
    if arr.shape != (rows, size):
        raise DimensionError(
            f"{name} must be a vector of length {size} (constant) or an array of shape ({rows}, {size}), "
            f"row k at time k; got {arr.shape}."
        )
    if not np.isfinite(arr).all():
        raise NonFiniteError(f"{name} must be finite; it holds NaN or inf.")
    return lambda k: arr[k]


def _noise(value, seed, steps: int, ny: int) -> Callable[[int], np.ndarray] | None:
    """Measurement noise: a standard deviation (seeded white Gaussian), an array or a callable."""
    if isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool):
        from .._validation import as_nonnegative_float

        sigma = as_nonnegative_float(value, "measurement_noise")
        table = sigma * np.random.default_rng(seed).standard_normal((steps + 1, ny))
        return lambda k: table[k]
    return _signal(value, "measurement_noise", steps + 1, ny)


def _disturbed_loop(plant: Plant, controller, x0, steps, y_ref, u_history, disturbance, extras, seed, preview):
    """The loop of :func:`simulate` with input/output disturbances, measurement noise or output feedback.

    Kept apart from :func:`_closed_loop` (the state-feedback fast path, which
    it equals when none of these is given).
    """
    steps = as_positive_int(steps, "steps")
    d, n, nu, ny = plant.delay, plant.n, plant.nu, plant.ny
    x = plant.check_state(x0, "x0")
    history = np.array(plant.check_history(u_history, "u_history"))
    reference = _reference_function(y_ref, plant, steps)
    ahead = reference
    if preview:
        reference, ahead = _previewed(reference, preview)
    w = _disturbance_function(disturbance, plant, steps)
    p_u = _signal(extras[0], "input_disturbance", steps, nu)
    p_y = _signal(extras[1], "output_disturbance", steps + 1, ny)
    v = _noise(extras[2], seed, steps, ny)
    from_output = getattr(controller, "control_from_output", None)
    from_output = from_output if callable(from_output) else None

    xs, us = np.empty((steps + 1, n)), np.empty((steps, nu))
    ys, refs = np.empty((steps + 1, ny)), np.empty((steps + 1, ny))
    measured = np.empty((steps + 1, ny)) if v is not None else None
    inputs = np.empty((steps + d - 1, nu))
    inputs[: d - 1] = history[::-1]
    xs[0] = x

    def output(k: int) -> np.ndarray:
        y = plant.C @ xs[k]
        return y if p_y is None else y + p_y(k)

    for k in range(steps):
        refs[k] = reference(k)
        ys[k] = output(k)
        u_past = inputs[k : k + d - 1][::-1]
        if from_output is not None:
            ym = ys[k] if v is None else ys[k] + v(k)
            u = from_output(ym, u_past, ahead(k + d))
        else:
            u = controller.control(xs[k], u_past, ahead(k + d))
        if measured is not None:
            measured[k] = ys[k] + v(k)
        if not is_exact_finite(u, (nu,)):
            u = _checked_input(u, k, controller, nu)
        us[k] = u
        inputs[k + d - 1] = u
        reaching = inputs[k] if p_u is None else inputs[k] + p_u(k)
        x_next = plant.A @ xs[k] + plant.B @ reaching
        wk = w(k)
        xs[k + 1] = x_next if wk is None else x_next + wk
    refs[steps] = reference(steps)
    ys[steps] = output(steps)
    if measured is not None:
        measured[steps] = ys[steps] + v(steps)
    for a in (xs, us, ys, refs, history) + (() if measured is None else (measured,)):
        a.setflags(write=False)
    return Trajectory(x=xs, u=us, y=ys, y_ref=refs, u_history=history, delay=d, dt=plant.dt, y_measured=measured)


def _label(controller: Any) -> str:
    """The class name of a controller for messages; a wrapper that sets ``__wrapped__`` names what it wraps."""
    inner = getattr(controller, "__wrapped__", None)
    return type(controller if inner is None else inner).__name__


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
        raise type(exc)(f"{exc} The controller {_label(controller)} returned it at step {k}.") from None


def _diverged(xs: np.ndarray, k: int, controller: Any) -> NonFiniteError:
    """The error of a run whose state ``x(k)`` (k >= 1: x0 is checked) overflowed to inf or NaN."""
    i = int(np.flatnonzero(~np.isfinite(xs[k]))[0])
    return NonFiniteError(
        f"the closed loop diverged: the state became non-finite at step {k}, x({k})[{i}] = {xs[k, i]} "
        f"(max |x({k - 1})| = {np.abs(xs[k - 1]).max():.3g}) under the controller {_label(controller)}. "
        "The loop is unstable or its numbers outgrew floating point: simulate fewer steps, or check the "
        "closed-loop poles (diagnose)."
    )


def simulate_batch(plant: Plant, law: Any, x0s, steps: int, y_ref=None, u_history=None) -> BatchTrajectory:
    """Closed loop of a *linear* law from many initial states at once, vectorised over the batch.

    The law must be a static feedback ``u(k) = G [x(k); vec(u_past); y_ref(k+d)]`` exposing
    ``gain`` (as :class:`~perfect_control.PerfectControl` does). Each step is matrix
    products over the whole batch instead of one Python call per run; the result equals
    looping :func:`simulate` run by run (up to rounding).

    A gain that acts on the plant's prediction ``x(k+d-1)`` (the perfect control law's
    does) takes one product a step, which gives the step's input, the next predicted
    state and its output at once
    (:func:`~perfect_control.core._batch_loops.predicted_state_loop`); any other gain
    runs in the law's own order, four products a step. BLAS runs on one thread for the
    loop (products of batch rows by tens of columns, where threads only wait for each
    other).

    Parameters
    ----------
    x0s: (batch, n) initial states.
    y_ref: as in :func:`simulate`, shared by all runs (a callable is evaluated once for
        each time ``0, ..., steps + d - 1``).
    u_history: ``None``, one history (d-1, nu) for all runs, or (batch, d-1, nu).

    Returns
    -------
    BatchTrajectory
        ``x``, ``u`` and ``y`` are views of one time-major buffer (each step's block of
        the batch is contiguous): index them as the class says; ``np.ascontiguousarray``
        gives a run-major copy.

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
    check_run_size(plant, steps, batch=X0.shape[0])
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
    rows = _reference_rows(y_ref, plant, steps, 0, steps + d)  # y_ref(0), ..., y_ref(steps + d - 1)
    refs = np.array(np.broadcast_to(rows[: steps + 1], (steps + 1, ny)))
    ahead = rows[d:] if len(rows) > 1 else rows  # row k: y_ref(k+d)
    # Products of batch rows by tens of columns, once a step: threads would wait for each other (see core._blas)
    with single_threaded_blas(batch):
        K = predicted_state_gain(plant, G)
        if K is not None:
            xs, us, ys, finite = predicted_state_loop(plant, K, G[:, width - ny :], X0, hist, ahead, steps)
            if finite:
                return BatchTrajectory(x=xs, u=us, y=ys, y_ref=refs, u_history=hist, delay=d, dt=plant.dt)
        # a gain on [x(k); vec(u_past)] of its own, or a run that overflowed: the loop in the law's own order
        # says where and in which run
        xs, inputs = batch_loop(plant, G, X0, hist, ahead, steps)
        us = inputs[:, d - 1 :]  # u(0), ..., u(steps-1): a view of the input buffer
        _refuse_overflow(xs, us)
        ys = (xs.reshape(-1, n) @ np.ascontiguousarray(plant.C.T)).reshape(xs.shape[0], steps + 1, ny)  # one product
    return BatchTrajectory(x=xs, u=us, y=ys, y_ref=refs, u_history=hist, delay=d, dt=plant.dt)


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
