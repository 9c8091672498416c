"""Continuous-time models with dead times, sampled by a zero-order hold, exactly.

``x'(t) = A x(t) + sum_j b_j u_j(t - tau_j)``, ``y = C x`` with the inputs
held constant over each sample interval ``[k dt, (k+1) dt)`` (zero-order
hold, scipy's ``cont2discrete``) becomes, at the sampling instants,

.. math::  x(k+1) = \\Phi x(k) + \\sum_j \\big(\\Gamma_{0j} u_j(k-m_j) + \\Gamma_{1j} u_j(k-m_j-1)\\big)

with ``Phi = e^{A dt}``, ``Gamma(h) = int_0^h e^{A s} ds`` and each dead time
written ``tau_j = (m_j + f_j) dt``, ``m_j`` whole, ``0 <= f_j < 1``:

- ``f_j = 0`` (a multiple of dt): ``Gamma_0j = Gamma(dt) b_j``, ``Gamma_1j = 0``;
  the dead time is ``m_j`` samples;
- ``0 < f_j < 1``: over one interval the delayed held input takes two values,
  ``u_j(k-m_j-1)`` for the first ``f_j dt`` and ``u_j(k-m_j)`` for the rest, so
  ``Gamma_0j = Gamma((1-f_j) dt) b_j`` and
  ``Gamma_1j = (Gamma(dt) - Gamma((1-f_j) dt)) b_j`` (the modified z-transform).
  This is exact at the samples, and costs one more delay-line state for that
  input. It is not refused and not rounded.

A dead time within :data:`DEAD_TIME_SAMPLE_TOL` samples of a whole number is
that whole number (``0.3 / 0.1`` is 2.9999999999999996 in floating point).
"""

from __future__ import annotations

import numpy as np
from scipy.signal import cont2discrete

__all__ = ["DEAD_TIME_SAMPLE_TOL", "split_dead_time", "zoh_taps"]

#: A dead time within this many samples of a whole number is taken as that number:
#: it only absorbs the rounding of ``tau / dt`` (about 1e-16 relative), far below
#: any dead time a user means.
DEAD_TIME_SAMPLE_TOL = 1e-9


def split_dead_time(samples: float) -> tuple[int, float]:
    """``(m, f)`` with ``samples = m + f``, ``m`` whole and ``0 <= f < 1`` (``f = 0`` near whole numbers)."""
    nearest = round(samples)
    if abs(samples - nearest) <= DEAD_TIME_SAMPLE_TOL * max(1.0, abs(samples)):
        return int(nearest), 0.0
    m = int(np.floor(samples))
    return m, float(samples - m)


def _gamma(A: np.ndarray, b: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """``(e^{A h}, Gamma(h) b)`` by scipy's zero-order hold."""
    n = A.shape[0]
    Ad, Bd, *_ = cont2discrete((A, b, np.zeros((1, n)), np.zeros((1, b.shape[1]))), h, method="zoh")
    return Ad, Bd


def zoh_taps(A: np.ndarray, columns: list[tuple[int, float, np.ndarray]], nu: int, dt: float):
    """``(Phi, taps)`` for the ZOH sampling of ``x' = A x + sum b u_j(t - tau)``.

    ``columns`` lists ``(j, tau_in_samples, b)``: input ``j`` enters through
    ``b`` (length n) after ``tau_in_samples`` samples (any real >= 0). The
    result feeds :func:`perfect_control.core.delays.realise_taps`:
    ``taps[p]`` (n, nu) multiplies ``u(k-p)``.
    """
    n = A.shape[0]
    b_all = np.column_stack([b for _, _, b in columns]) if columns else np.zeros((n, 1))
    Phi, G_all = _gamma(A, b_all, dt)
    taps: dict[int, np.ndarray] = {}

    def add(p: int, j: int, vector: np.ndarray) -> None:
        taps.setdefault(p, np.zeros((n, nu)))[:, j] += vector

    for index, (j, samples, b) in enumerate(columns):
        m, f = split_dead_time(samples)
        if f == 0.0:
            add(m, j, G_all[:, index])
            continue
        _, G_late = _gamma(A, b.reshape(n, 1), (1.0 - f) * dt)
        add(m, j, G_late[:, 0])
        add(m + 1, j, G_all[:, index] - G_late[:, 0])
    if not taps:
        taps[0] = np.zeros((n, nu))
    return Phi, taps


def continuous_realisation(A: np.ndarray, B: np.ndarray, C: np.ndarray, dt, input_delay):
    """``(A_z, B_z, C_z, d, structure)``: ``x' = A x + B u(t - tau)``, ``y = C x`` sampled by ZOH at ``dt``.

    ``input_delay`` is the dead time in the time unit of ``dt`` (MATLAB's
    ``InputDelay`` of a continuous-time model): ``None`` (none), one number,
    or one per input.
    """
    from .._validation import as_dead_times, as_nonnegative_float
    from .delays import DelayStructure, realise_taps

    dt = as_nonnegative_float(dt, "dt", positive=True)
    nu = B.shape[1]
    taus = as_dead_times(0.0 if input_delay is None else input_delay, "input_delay", nu, integer=False)
    samples = taus / dt
    Phi, taps = zoh_taps(A, [(j, float(samples[j]), B[:, j]) for j in range(nu)], nu, dt)
    Az, Bz, Cz, d, lengths = realise_taps(Phi, taps, C)
    structure = DelayStructure(
        n_model=A.shape[0],
        delay_states=Az.shape[0] - A.shape[0],
        delay=d,
        input_delays=tuple(float(s) for s in samples),
        io_delays=None,
        line_lengths=lengths,
        dt=dt,
        source=f"continuous-time state space sampled by zero-order hold at dt = {dt:g}",
    )
    return Az, Bz, Cz, d, structure
