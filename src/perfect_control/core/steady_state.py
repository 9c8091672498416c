"""The steady state of the perfect control law for a constant reference ``y_ref``.

Write ``xi(k) = x(k+d-1)``, the state the input ``u(k)`` first acts on, so
that ``xi(k+1) = A xi(k) + B u(k)``, and ``M = C B``. The free response is
``f(k) = C A^d x(k) + sum_{p=1}^{d-1} C A^p B u(k-p) = C A xi(k)``, hence
the paper's law ``u(k) = X [y_ref - f(k)]`` gives

.. math::

    \\xi(k+1) = \\Phi \\, \\xi(k) + B X y_{ref}, \\qquad \\Phi = (I - B X C) A,

    y(k+d) = M X y_{ref} + (I - M X) C A \\, \\xi(k).

At a fixed point of the augmented state ``z_s = [x_s; u_s; ...; u_s]`` the
plant gives ``x_s = A x_s + B u_s`` (so ``x_s = A^(d-1) x_s + sum_{j=0}^{d-2}
A^j B u_s`` and ``f_s = C A x_s``) and the law gives ``u_s = X (y_ref - C
(A^d x_s + sum_{p=1}^{d-1} A^p B u_s)) = X (y_ref - C A x_s)``. Eliminating
``u_s``: ``(I - Phi) x_s = B X y_ref``. So

.. math::

    x_s = (I - \\Phi)^{-1} B X y_{ref}, \\qquad
    u_s = X (y_{ref} - C A x_s), \\qquad y_s = C x_s,

unique iff ``I - Phi`` is invertible (no control zero at 1), and reached
from every initial condition iff the spectral radius of ``Phi`` is below 1.
When ``rank C B = rank C``
(:attr:`~perfect_control.core.diagnosis.Diagnosis.settles_at_projection`)
the output is ``y(k) = C C^+ y_ref`` for every initial condition from
``k = d`` on.

The *target-calculation* variant (``PerfectControl(plant,
reference="steady-state")``) first asks which constant input gives the best
constant output: with the static gain ``G1 = C (I - A)^{-1} B`` it takes the
minimum-norm least-squares input ``u_s = G1^+ y_ref``, its state ``x_s = (I -
A)^{-1} B u_s`` and free response ``f_s = C A x_s = (G1 - M) u_s``, and
applies ``u = u_s - X (f - f_s)``. That is the paper's law with the
reference gain ``X`` replaced by

.. math::  R = (I - X M) G_1^+ + X G_1 G_1^+,

and the same loop ``Phi``: it settles at ``x_s``, ``u_s`` and the output
``y_s = G1 G1^+ y_ref``, the best any constant input can reach. It needs
``I - A`` invertible (no plant pole at 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._validation import as_vector
from ..errors import InvalidParameterError, RankConditionError
from ._closed_loop import RTOL_FACTOR, loop_matrix, loop_tests
from .inverses import cb_rank, law_inverse, pinv
from .plant import Plant, as_plant

__all__ = ["SteadyState", "steady_state", "target_reference_gain", "REFERENCES"]

#: The reference handling of :class:`~perfect_control.core.law.PerfectControl`:
#: ``"paper"`` (``u = X [y_ref - f]``) and ``"steady-state"`` (target calculation).
REFERENCES: tuple[str, ...] = ("paper", "steady-state")

_EPS = float(np.finfo(np.float64).eps)


@dataclass(frozen=True)
class SteadyState:
    """The fixed point of the law's closed loop for a constant reference.

    Attributes
    ----------
    x:
        The state ``x_s``, length n.
    u:
        The input ``u_s``, length nu.
    y:
        The output ``y_s = C x_s``, length ny.
    stable:
        Whether the loop reaches it from every initial condition (spectral
        radius of ``Phi = (I - B X C) A`` below 1). ``False``: the fixed
        point exists but the loop does not converge to it.
    spectral_radius:
        The spectral radius of ``Phi`` (0 for a deadbeat loop).
    """

    x: np.ndarray
    u: np.ndarray
    y: np.ndarray
    stable: bool
    spectral_radius: float


def _singular(M: np.ndarray, scale: float) -> tuple[bool, float]:
    """``sigma_min(M)`` and whether it is zero to ``RTOL_FACTOR n eps max(1, scale)``."""
    n = M.shape[0]
    if n == 0:
        return False, 0.0
    smin = float(np.linalg.svd(M, compute_uv=False)[-1])
    return smin <= RTOL_FACTOR * n * _EPS * max(1.0, scale), smin


def static_gain(plant: Plant) -> np.ndarray:
    """``G1 = C (I - A)^{-1} B``; refuses a plant with a pole at 1 (``I - A`` singular).

    Raises
    ------
    RankConditionError
        ``I - A`` is singular: its smallest singular value is at most
        ``RTOL_FACTOR n eps max(1, ||A||)``.
    """
    n = plant.n
    IA = np.eye(n) - plant.A
    singular, smin = _singular(IA, float(np.linalg.norm(plant.A, 2)) if n else 0.0)
    if singular:
        raise RankConditionError(
            f"the target calculation needs (I - A)^-1, but I - A is singular (smallest singular value "
            f"{smin:.3g}): the plant has a pole at 1 (an integrator), so no constant input has a unique "
            'steady state. Use reference="paper".'
        )
    return plant.C @ np.linalg.solve(IA, plant.B)


def target_reference_gain(plant: Plant, X: np.ndarray) -> np.ndarray:
    """``R = (I - X M) G1^+ + X G1 G1^+``: the reference gain of ``u = u_s - X (f - f_s)``.

    Parameters
    ----------
    plant:
        The plant.
    X:
        The law's inverse of ``M = C B``, shape (nu, ny).

    Returns
    -------
    numpy.ndarray
        ``R``, shape (nu, ny): ``u(k) = -X f(k) + R y_ref``.
    """
    plant = as_plant(plant)
    G1 = static_gain(plant)
    G1p = pinv(G1)
    return (np.eye(plant.nu) - X @ plant.CB) @ G1p + X @ (G1 @ G1p)


def steady_state(plant: Plant, y_ref, inverse=None, reference: str = "paper", tol: float | None = None) -> SteadyState:
    """The steady state ``x_s = (I - Phi)^{-1} B R y_ref`` of the law for a constant ``y_ref``.

    ``R = X`` for the paper's law (``u_s = X (y_ref - C A x_s)``, module
    docstring) and ``R`` of :func:`target_reference_gain` for
    ``reference="steady-state"`` (then ``u_s = G1^+ y_ref``).

    Parameters
    ----------
    plant:
        The plant.
    y_ref:
        The constant reference, length ny.
    inverse:
        As for :class:`~perfect_control.core.law.PerfectControl`: ``None`` or
        ``"pinv"``, ``"min-norm-right"`` or a checked array.
    reference:
        ``"paper"`` (default) or ``"steady-state"``.
    tol:
        Rank threshold of ``C B`` (:func:`~perfect_control.core.inverses.cb_rank`).

    Returns
    -------
    SteadyState
        ``x``, ``u``, ``y``, whether the loop reaches them (``stable``) and
        the spectral radius of ``Phi``.

    Raises
    ------
    InvalidParameterError
        ``I - Phi`` is singular (smallest singular value at most
        ``RTOL_FACTOR n eps max(1, ||Phi||)``): a control zero at 1, so the
        loop has no unique steady state; or ``reference`` is unknown.
    RankConditionError
        ``reference="steady-state"`` and ``I - A`` is singular.
    """
    plant = as_plant(plant)
    if reference not in REFERENCES:
        raise InvalidParameterError(f"reference must be one of {', '.join(map(repr, REFERENCES))}, got {reference!r}.")
    r = as_vector(y_ref, "y_ref", plant.ny)
    decision = cb_rank(plant.C, plant.B, tol)
    X = law_inverse(plant.CB, "pinv" if inverse is None else inverse, decision.tolerance, decision.rank)
    R = X if reference == "paper" else target_reference_gain(plant, X)
    A, B, C = plant.A, plant.B, plant.C
    Phi = loop_matrix(A, B, C, X)
    n = plant.n
    singular, smin = _singular(np.eye(n) - Phi, float(np.linalg.norm(Phi, 2)) if n else 0.0)
    if singular:
        raise InvalidParameterError(
            f"the law's loop has no unique steady state: I - Phi, Phi = (I - B X C) A, is singular (smallest "
            f"singular value {smin:.3g}), i.e. a control zero at 1; the fixed points form a subspace and the "
            "one reached depends on the initial condition."
        )
    x = np.linalg.solve(np.eye(n) - Phi, B @ (R @ r)) if n else np.zeros(0)
    u = R @ r - X @ (C @ (A @ x))
    y = C @ x
    for a in (x, u, y):
        a.setflags(write=False)
    tests = loop_tests(A, B, C, X, plant.delay)
    return SteadyState(x=x, u=u, y=y, stable=bool(tests.stable), spectral_radius=float(tests.spectral_radius))
