"""Input targets of MPC: ``u_ref`` given, or the steady-state target of the reference.

With an input target the MPC cost's input term is ``||u(k+i) - u_ref(k+i)||^2_R``
instead of ``||u(k+i)||^2_R``. Expanded, ``u'Ru - 2 u_ref'R u`` plus a
constant: only the linear term ``q`` of the QP changes, by ``-2 R u_ref`` on
the planned inputs (the first ``N nu`` entries of ``z`` in both formulations),
so the QP's matrices and its solver set-up stay as they are
(:func:`input_target_q`).

Why a target: with ``R > 0`` and ``u_ref = 0`` a constant reference that
needs a non-zero input is tracked with an offset (the cost trades output error
for input size). With the steady-state input ``u_s`` of the reference as the
target, the steady state ``(x_s, u_s)`` costs nothing and is the closed loop's
fixed point: no offset when the reference is reachable.

The steady-state target (:func:`steady_state_target`) of a constant output
``r``: ``x_s = A x_s + B u_s`` with ``C x_s`` as close to ``r`` as the input
bounds allow, in the ``Q``-weighted least squares,

.. math::  \\min_{u_{min} \\le u_s \\le u_{max}} \\| Q^{1/2} (G u_s - r) \\|^2,
           \\qquad G = C (I - A)^{-1} B ,

solved with :func:`scipy.optimize.lsq_linear` (bounded-variable least squares)
when a bound is given, and with the pseudo-inverse (the minimum-norm ``u_s``)
when none is. A plant with a pole at 1 (``I - A`` singular, an integrator)
takes the minimum-norm solution of the joint system
(:func:`~perfect_control.mpc.terminal.steady_state_map`) and no input bounds.
The delay does not change a steady state.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..core.plant import Plant
from ..errors import InvalidParameterError
from .terminal import steady_state_map

__all__ = [
    "TARGETS",
    "steady_state_target",
    "SteadyStateTarget",
    "input_target_q",
    "as_input_target",
    "describe_target",
]

#: The names ``MPC(..., target=...)`` accepts.
TARGETS = ("steady-state",)


def _dc_gain(plant: Plant) -> np.ndarray | None:
    """``G = C (I - A)^{-1} B``, or ``None`` when ``I - A`` is numerically singular."""
    K = np.eye(plant.n) - plant.A
    if np.linalg.cond(K) > 1e12:
        return None
    return plant.C @ np.linalg.solve(K, plant.B)


def steady_state_target(plant: Plant, r, Q=None, u_min=None, u_max=None) -> tuple[np.ndarray, np.ndarray]:
    """``(x_s, u_s)``: the steady state whose output is closest to ``r`` within the input bounds.

    Parameters
    ----------
    plant:
        The plant.
    r:
        The constant output reference, length ny.
    Q:
        The output weight of the least squares (ny x ny PSD); default ``I``.
    u_min, u_max:
        Input bounds, length nu (``-inf`` / ``inf`` or ``None`` for none).

    Returns
    -------
    tuple
        ``x_s`` (n,) and ``u_s`` (nu,) with ``x_s = A x_s + B u_s``.

    Raises
    ------
    InvalidParameterError
        Input bounds on a plant with a pole at 1 (not supported: ``I - A`` singular).
    """
    r = np.asarray(r, dtype=float).reshape(plant.ny)
    lo = np.full(plant.nu, -np.inf) if u_min is None else np.broadcast_to(np.asarray(u_min, float), (plant.nu,))
    hi = np.full(plant.nu, np.inf) if u_max is None else np.broadcast_to(np.asarray(u_max, float), (plant.nu,))
    bounded = bool(np.isfinite(lo).any() or np.isfinite(hi).any())
    G = _dc_gain(plant)
    if G is None:
        if bounded:
            raise InvalidParameterError(
                "target='steady-state' with input bounds needs I - A invertible; this plant has a pole at 1 "
                "(an integrator). Drop the input bounds or give u_ref explicitly."
            )
        Mx, Mu = steady_state_map(plant)
        return Mx @ r, Mu @ r
    W = np.eye(plant.ny) if Q is None else np.asarray(Q, dtype=float)
    evals, evecs = np.linalg.eigh(0.5 * (W + W.T))
    half = evecs @ np.diag(np.sqrt(np.maximum(evals, 0.0))) @ evecs.T  # Q^1/2
    Gw, rw = half @ G, half @ r
    if bounded:
        from scipy.optimize import lsq_linear

        u_s = lsq_linear(Gw, rw, bounds=(lo, hi), method="bvls", tol=1e-14).x
    else:
        u_s = np.linalg.pinv(Gw) @ rw
    x_s = np.linalg.solve(np.eye(plant.n) - plant.A, plant.B @ u_s)
    return x_s, u_s


class SteadyStateTarget:
    """The steady-state input target of each previewed reference row, remembered for a repeated row.

    Parameters
    ----------
    plant, Q, u_min, u_max:
        As for :func:`steady_state_target`.
    """

    def __init__(self, plant: Plant, Q=None, u_min=None, u_max=None) -> None:
        self.plant, self.Q, self.u_min, self.u_max = plant, Q, u_min, u_max
        self._last: tuple[bytes, np.ndarray] | None = None

    def input_for(self, r: np.ndarray) -> np.ndarray:
        """``u_s`` of the constant reference ``r``."""
        key = np.ascontiguousarray(r, dtype=float).tobytes()
        if self._last is None or self._last[0] != key:
            self._last = (key, steady_state_target(self.plant, r, self.Q, self.u_min, self.u_max)[1])
        return self._last[1]

    def inputs(self, y_ref: np.ndarray) -> np.ndarray:
        """``(N, nu)``: the target of each row of the preview ``y_ref`` (N, ny)."""
        return np.vstack([self.input_for(row) for row in y_ref])


def as_input_target(u_ref: Any, nu: int, horizon: int, k: int = 0) -> np.ndarray:
    """``u_ref`` as an (N, nu) array: a vector held over the horizon, a preview (T, nu) whose first N rows
    are used (the last held when T < N), or a callable ``j -> u_ref(j)`` evaluated at ``j = k, ..., k+N-1``
    (``k`` the controller's time index, as :func:`~perfect_control.core.simulate.simulate` evaluates a
    callable ``y_ref``)."""
    if callable(u_ref):
        rows = []
        for j in range(k, k + horizon):
            row = np.asarray(u_ref(j), dtype=float)
            if row.shape != (nu,):
                raise InvalidParameterError(f"u_ref({j}) must be a vector of {nu} inputs, got shape {row.shape}.")
            rows.append(row)
        u_ref = np.vstack(rows)
    arr = np.asarray(u_ref, dtype=float)
    if arr.ndim == 1 and arr.size == nu:
        return np.tile(arr, (horizon, 1))
    if arr.ndim == 2 and arr.shape[1] == nu and arr.shape[0] >= 1:
        if arr.shape[0] < horizon:
            arr = np.vstack([arr, np.tile(arr[-1], (horizon - arr.shape[0], 1))])
        out = arr[:horizon].copy()
    else:
        raise InvalidParameterError(
            f"u_ref must be a vector of {nu} inputs or a preview of shape (T, {nu}), got shape {arr.shape}."
        )
    if not np.isfinite(out).all():
        raise InvalidParameterError("u_ref must be finite.")
    return out


def input_target_q(R: np.ndarray, U_ref: np.ndarray, n_z: int) -> np.ndarray:
    """The change of ``q`` that turns ``||u||^2_R`` into ``||u - u_ref||^2_R``: ``-2 R u_ref`` on the inputs.

    ``U_ref`` is (N, nu); the result has the length ``n_z`` of the QP's variable.
    """
    dq = np.zeros(n_z)
    N, nu = U_ref.shape
    dq[: N * nu] = -2.0 * (U_ref @ R.T).reshape(-1)
    return dq


def describe_target(u_ref) -> list | str:
    """An input target as plain data: its rows, or ``"callable <name>"``."""
    if callable(u_ref):
        return f"callable {getattr(u_ref, '__qualname__', type(u_ref).__name__)}"
    return u_ref.tolist()
