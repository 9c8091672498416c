"""Third-party MPC examples written in this package's terms.

:func:`osqp_quadcopter` is the linearised quadcopter of OSQP's documented
MPC example ("Model predictive control (MPC)" in OSQP's examples: 12
states, 4 inputs, ``N = 10``). Its matrices are written here from that
example as published (``Ad``, ``Bd`` to four decimals, the hover thrust
``u0 = 10.5916``, the bounds, ``Q``, ``QN = Q``, ``R = 0.1 I``, ``x0 = 0`` and
the reference ``xr`` with altitude 1), not downloaded.

How it maps: OSQP's problem over ``x_0 .. x_N``, ``u_0 .. u_{N-1}`` is

.. math::  \\min \\sum_{k=0}^{N-1} (x_k - x_r)'Q(x_k - x_r) + u_k'Ru_k + (x_N - x_r)'Q_N(x_N - x_r)

with ``x_{k+1} = A_d x_k + B_d u_k``, ``x_{min} <= x_k <= x_{max}`` and
``u_{min} <= u_k <= u_{max}``. With ``C = I`` (so ``y = x``) and ``d = 1`` this
package predicts ``y(k+1) .. y(k+N)`` from ``u(k) .. u(k+N-1)``: ``Q`` on the
outputs, ``terminal_weight=QN`` at the last step, ``R``, ``R_delta = 0``,
``y_min = x_min``, ``y_max = x_max`` as hard output bounds. The term in
``x_0`` is a constant, and ``x_0`` is fixed, so the minimisers coincide.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.plant import Plant

__all__ = ["MPCExample", "osqp_quadcopter"]


@dataclass(frozen=True)
class MPCExample:
    """A plant with the MPC settings of a published example, ready for ``MPC(plant, **settings)``."""

    plant: Plant
    settings: dict
    x0: np.ndarray
    y_ref: np.ndarray
    source: str


def osqp_quadcopter(QN=None) -> MPCExample:
    """OSQP's quadcopter MPC example (12 states, 4 inputs, ``N = 10``); ``QN`` replaces its ``QN = Q``.

    ``settings`` holds ``horizon``, ``Q``, ``R``, ``R_delta=0``,
    ``terminal_weight``, the input bounds (deviation from the hover thrust
    ``u0``), the state bounds as hard output bounds (``C = I``).
    """
    Ad = np.array(
        [
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0],
            [0.0488, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0016, 0.0, 0.0, 0.0992, 0.0, 0.0],
            [0.0, -0.0488, 0.0, 0.0, 1.0, 0.0, 0.0, -0.0016, 0.0, 0.0, 0.0992, 0.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0992],
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
            [0.9734, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0488, 0.0, 0.0, 0.9846, 0.0, 0.0],
            [0.0, -0.9734, 0.0, 0.0, 0.0, 0.0, 0.0, -0.0488, 0.0, 0.0, 0.9846, 0.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.9846],
        ]
    )
    Bd = np.array(
        [
            [0.0, -0.0726, 0.0, 0.0726],
            [-0.0726, 0.0, 0.0726, 0.0],
            [-0.0152, 0.0152, -0.0152, 0.0152],
            [0.0, -0.0006, 0.0, 0.0006],
            [0.0006, 0.0, -0.0006, 0.0],
            [0.0106, 0.0106, 0.0106, 0.0106],
            [0.0, -1.4512, 0.0, 1.4512],
            [-1.4512, 0.0, 1.4512, 0.0],
            [-0.3049, 0.3049, -0.3049, 0.3049],
            [0.0, -0.0236, 0.0, 0.0236],
            [0.0236, 0.0, -0.0236, 0.0],
            [0.2107, 0.2107, 0.2107, 0.2107],
        ]
    )
    u0 = 10.5916
    inf = np.inf
    x_min = np.array([-np.pi / 6, -np.pi / 6, -inf, -inf, -inf, -1.0, -inf, -inf, -inf, -inf, -inf, -inf])
    x_max = np.array([np.pi / 6, np.pi / 6, inf, inf, inf, inf, inf, inf, inf, inf, inf, inf])
    Q = np.diag([0.0, 0.0, 10.0, 10.0, 10.0, 10.0, 0.0, 0.0, 0.0, 5.0, 5.0, 5.0])
    plant = Plant(Ad, Bd, np.eye(12), 1, name="osqp-quadcopter", dt=0.1)
    settings = {
        "horizon": 10,
        "Q": Q,
        "R": 0.1 * np.eye(4),
        "R_delta": 0.0,
        "terminal_weight": Q if QN is None else QN,
        "u_min": np.full(4, 9.6) - u0,
        "u_max": np.full(4, 13.0) - u0,
        "y_min": x_min,
        "y_max": x_max,
        "output_constraints": "hard",
    }
    y_ref = np.zeros(12)
    y_ref[2] = 1.0
    return MPCExample(plant=plant, settings=settings, x0=np.zeros(12), y_ref=y_ref, source="OSQP docs, MPC example")
