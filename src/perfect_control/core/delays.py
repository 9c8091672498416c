"""Dead times realised exactly: the common part as the plant's delay ``d``, the rest as delay-line states.

A model whose inputs reach it after different numbers of samples,

.. math::  x(k+1) = A x(k) + \\sum_{p \\ge 0} B_p u(k-p), \\qquad y(k) = C x(k),

(``B_p`` the columns of ``B`` whose input arrives ``p`` samples late; a
fractional dead time gives an input two taps, see
:mod:`perfect_control.core.continuous`) is the paper's plant
``z(k+1) = A_z z(k) + B_z u(k-d+1)``, ``y = C_z z`` on the realised state
``z = [x; w]``:

- ``d - 1 = m_0`` is the smallest tap over all inputs (the *common* delay);
- every input ``j`` whose taps reach ``m_0 + L_j`` with ``L_j >= 1`` gets a
  delay line ``w_j = [u_j(k-m_0-1), ..., u_j(k-m_0-L_j)]`` of ``L_j`` states
  (a shift register), and ``A_z`` feeds those states into ``x`` through the
  remaining taps;
- ``C_z = [C, 0]``: the outputs are the model's outputs.

The realisation is exact (no approximation): step and impulse responses
equal the model's sample by sample. The paper's law and MPC then act on the
realised plant ``(A_z, B_z, C_z, d)``; ``C_z B_z`` has a zero column for every
input whose dead time exceeds the common one, because such an input cannot
reach ``y(k+d)``.

MATLAB's ``InputDelay = m`` (samples, discrete time) is the paper's
``d = m + 1``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._validation import as_dead_times, as_vector
from ..errors import InvalidParameterError

__all__ = ["DelayStructure", "realise_taps", "resolve_discrete_delays", "lift_state"]


@dataclass(frozen=True)
class DelayStructure:
    """How a plant's state was built from a model with dead times.

    Attributes
    ----------
    n_model:
        States of the model itself: the first ``n_model`` entries of the plant's state.
    delay_states:
        Delay-line states after them (``Plant.n = n_model + delay_states``).
    delay:
        The common delay ``d`` (the paper's convention; MATLAB's ``InputDelay`` is ``d - 1``).
    input_delays:
        Per input, the dead time in samples that was realised (fractional for a
        continuous-time dead time that is not a multiple of ``dt``); ``None``
        when the dead times were given per element.
    io_delays:
        Per output and input, the dead time in samples, when given per element; else ``None``.
    line_lengths:
        Delay-line states per input.
    dt:
        The sample time, or ``None`` (time in steps).
    source:
        Where the plant came from, in words.
    """

    n_model: int
    delay_states: int
    delay: int
    input_delays: tuple[float, ...] | None
    io_delays: tuple[tuple[float, ...], ...] | None
    line_lengths: tuple[int, ...]
    dt: float | None
    source: str

    @property
    def n(self) -> int:
        """The realised state size."""
        return self.n_model + self.delay_states

    @property
    def input_delay(self) -> tuple[float, ...] | None:
        """MATLAB's ``InputDelay`` in samples: ``input_delays``, or ``None`` when given per element."""
        return self.input_delays

    def __str__(self) -> str:
        def samples(values) -> str:
            return "[" + ", ".join(f"{v:g}" for v in values) + "]"

        parts = [f"{self.n_model} model states + {self.delay_states} delay-line states, common delay d = {self.delay}"]
        if self.input_delays is not None:
            parts.append(f"input dead times {samples(self.input_delays)} samples")
        if self.io_delays is not None:
            parts.append("element dead times " + "; ".join(samples(row) for row in self.io_delays) + " samples")
        if self.dt is not None:
            parts.append(f"dt = {self.dt:g}")
        return ", ".join(parts) + f" ({self.source})"


def realise_taps(A: np.ndarray, taps: dict[int, np.ndarray], C: np.ndarray):
    """``(A_z, B_z, C_z, d, line_lengths)`` for ``x(k+1) = A x + sum_p taps[p] u(k-p)``, ``y = C x``.

    ``taps[p]`` is an (n, nu) matrix; an input's column is used at tap ``p``
    when it is not exactly zero there (callers build the taps, so a zero
    column is a structural zero). An input used at no tap (all its columns
    zero) gets no delay line.
    """
    n = A.shape[0]
    nu = next(iter(taps.values())).shape[1]
    used = {j: sorted(p for p, Bp in taps.items() if np.any(Bp[:, j] != 0)) for j in range(nu)}
    firsts = [ps[0] for ps in used.values() if ps]
    m0 = min(firsts) if firsts else min(taps)
    lengths = tuple((used[j][-1] - m0) if used[j] else 0 for j in range(nu))
    nz = n + sum(lengths)
    Az = np.zeros((nz, nz))
    Az[:n, :n] = A
    Bz = np.zeros((nz, nu))
    Bz[:n] = taps.get(m0, np.zeros((n, nu)))
    offset = n
    for j in range(nu):
        L = lengths[j]
        if L == 0:
            continue
        Bz[offset, j] = 1.0  # w_j,1(k+1) = u_j(k - m0)
        for q in range(2, L + 1):  # w_j,q(k+1) = w_j,q-1(k)
            Az[offset + q - 1, offset + q - 2] = 1.0
        for q in range(1, L + 1):
            Bq = taps.get(m0 + q)
            if Bq is not None:
                Az[:n, offset + q - 1] = Bq[:, j]
        offset += L
    Cz = np.hstack([C, np.zeros((C.shape[0], nz - n))])
    return Az, Bz, Cz, m0 + 1, lengths


def resolve_discrete_delays(A, B, C, delay, input_delay, dt):
    """The realised ``(A, B, C, d, structure)`` of a discrete-time plant's delay arguments.

    ``delay`` (the paper's d >= 1) and ``input_delay`` (MATLAB's m >= 0, in
    samples; ``d = m + 1``) may each be one number or one per input; giving
    both is an error unless they agree. A single common delay returns the
    matrices unchanged with ``structure = None``; per-input delays that
    differ are realised with delay-line states (:func:`realise_taps`).
    ``delay`` is returned as given in the common case, so that the plant
    validates it with its own message.
    """
    nu = B.shape[1]
    scalar_delay = delay is None or np.ndim(delay) == 0
    if input_delay is None:
        if scalar_delay:
            return A, B, C, 1 if delay is None else delay, None
        samples = as_dead_times(delay, "delay", nu, integer=True, minimum=1) - 1
    else:
        samples = as_dead_times(input_delay, "input_delay", nu, integer=True)
        if delay is not None:
            given = as_dead_times(delay, "delay", nu, integer=True, minimum=1)
            if np.any(given != samples + 1):
                raise InvalidParameterError(
                    f"delay = {_text(delay)} and input_delay = {_text(input_delay)} disagree: the paper's delay d "
                    "is MATLAB's InputDelay m plus one (d = m + 1). Give one of them."
                )
    if np.all(samples == samples[0]):
        return A, B, C, int(samples[0]) + 1, None
    taps: dict[int, np.ndarray] = {}
    for j, m in enumerate(samples.astype(int)):
        taps.setdefault(int(m), np.zeros_like(B))[:, j] = B[:, j]
    Az, Bz, Cz, d, lengths = realise_taps(A, taps, C)
    structure = DelayStructure(
        n_model=A.shape[0],
        delay_states=Az.shape[0] - A.shape[0],
        delay=d,
        input_delays=tuple(float(m) for m in samples),
        io_delays=None,
        line_lengths=lengths,
        dt=dt,
        source="discrete-time state space with per-input delays",
    )
    return Az, Bz, Cz, d, structure


def _text(value) -> str:
    return str(np.asarray(value).tolist())


def lift_state(structure: DelayStructure | None, n: int, x0, u_past=None) -> np.ndarray:
    """The realised state from a model state ``x0`` (length ``n_model``): delay lines at rest (zeros).

    ``u_past`` (optional, shape (L, nu) newest first, ``u(k-d)`` first, ``L``
    the longest delay line) fills the delay lines with the inputs already on
    their way. A state of the realised size is returned unchanged.
    """
    if structure is None:
        return as_vector(x0, "x0", n)
    x0 = np.asarray(x0, dtype=float) if not isinstance(x0, np.ndarray) else x0
    if np.ndim(x0) == 1 and x0.shape[0] == n:
        return as_vector(x0, "x0", n)
    x = as_vector(x0, "x0", structure.n_model)
    lines = np.zeros(structure.delay_states)
    if u_past is not None:
        longest = max(structure.line_lengths)
        past = np.asarray(u_past, dtype=float)
        if past.shape != (longest, len(structure.line_lengths)):
            raise InvalidParameterError(
                f"u_past must have shape (longest delay line, nu) = ({longest}, {len(structure.line_lengths)}), "
                f"newest first, got {past.shape}."
            )
        offset = 0
        for j, L in enumerate(structure.line_lengths):
            lines[offset : offset + L] = past[:L, j]
            offset += L
    return np.concatenate([x, lines])
