"""The inverse of ``C B`` that makes the law's loop decay fastest: the smallest spectral radius.

With ``X = M^+ + N W`` the law's loop on ``xi(k) = x(k+d-1)`` is
``Phi(W) = Phi_0 - (B N) W (C A)``
(:mod:`~perfect_control.core.zero_placement`), and its control zeros split
into fixed ones, the same for every ``W`` (the plant's invariant zeros among
them), and ``m`` free ones, ``eig(F - G W H)``. Hence

.. math::  \\min_W \\rho(\\Phi(W)) \\ \\ge\\ \\rho_{fixed} = \\max |z_{fixed}|,

and no inverse stabilises the loop when a fixed zero lies on or outside the
unit circle (a non-minimum-phase square plant such as the quadruple tank at
its non-minimum-phase point: ``rho = 1.067`` whatever ``X``).
:func:`stabilising_inverse` looks for the ``W`` reaching that bound:

1. by placement (:func:`~perfect_control.core.zero_placement.place_control_zeros`'s
   methods): the free zeros at ``m`` distinct points ``rho_fixed j / (m + 1)``,
   ``j = 1..m``, inside the bound when ``rho_fixed > 0`` -- the radius is
   then exactly ``rho_fixed`` -- and all at 0 (deadbeat) when it is 0 (fixed
   zeros below ``ZERO_RTOL max(1, ||F||)`` count as 0: zero poles computed
   with rounding);
2. otherwise (static output feedback that does not reach those points) by a
   deterministic local optimisation of the spectral radius of the free part
   over ``W``: Nelder–Mead (:func:`scipy.optimize.minimize`) from ``W = 0``
   (the Moore–Penrose law) and seeded random starts, keeping the best.

The radius is reported as the closed-loop tests of
:func:`~perfect_control.core.diagnosis.diagnose` decide it (exactly 0 for a
nilpotent loop), so the result agrees with ``diagnose(plant, inverse=X)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._validation import read_only
from ..errors import ZeroPlacementError
from ._closed_loop import UNIT_CIRCLE_BAND, loop_tests
from .inverses import cb_rank, check_inverse
from .plant import Plant, as_plant
from .zero_placement import ZeroStructure, check_reached, place_free_part, zero_structure

__all__ = ["StabilisingInverse", "stabilising_inverse"]

#: The local search: seeded starts (``W = 0`` is the first), their seed, and the Nelder–Mead iteration cap per start.
SEARCH_STARTS = 6
SEARCH_SEED = 20201231
SEARCH_MAXITER = 400
#: Fixed zeros below ``ZERO_RTOL max(1, ||Phi_0||)`` in modulus are zero poles computed with rounding (a repeated one
#: of multiplicity m is computed with a spread of about ``(eps ||Phi_0||)^(1/m)``: ``6e-6`` for m = 3).
ZERO_RTOL = 1e-4


@dataclass(frozen=True)
class StabilisingInverse:
    """The inverse of ``C B`` with the smallest spectral radius found, as :func:`stabilising_inverse` returns it.

    Attributes
    ----------
    inverse:
        ``X`` (nu x ny), checked; pass it to ``PerfectControl(plant, inverse=...)``.
    spectral_radius:
        ``rho((I - B X C) A)``, decided as :func:`~perfect_control.core.diagnosis.diagnose`
        decides it (0 for a nilpotent loop).
    stable:
        ``spectral_radius < 1`` (beyond a band of ``1e-9``).
    lower_bound:
        ``max |z|`` over the fixed control zeros: no inverse does better.
    fixed_zeros:
        The control zeros no inverse moves.
    method:
        How the inverse was found, and why the radius is not smaller when it
        is bounded by the fixed zeros, in words.
    """

    inverse: np.ndarray
    spectral_radius: float
    stable: bool
    lower_bound: float
    fixed_zeros: np.ndarray
    method: str


def _radius(F: np.ndarray, G: np.ndarray, H: np.ndarray, W: np.ndarray) -> float:
    return float(np.abs(np.linalg.eigvals(F - G @ W @ H)).max())


def _search(structure: ZeroStructure, ny: int) -> np.ndarray:
    """Nelder–Mead on the free part's spectral radius from seeded starts; the best W found."""
    from scipy.optimize import minimize

    F, G, H = structure.F, structure.G, structure.H
    p = G.shape[1]
    rng = np.random.default_rng(SEARCH_SEED)
    scale = max(float(np.linalg.norm(F, 2)), 1.0) / max(float(np.linalg.norm(G, 2) * np.linalg.norm(H, 2)), 1e-300)
    best_w, best = np.zeros(p * ny), _radius(F, G, H, np.zeros((p, ny)))
    for k in range(SEARCH_STARTS):
        w0 = np.zeros(p * ny) if k == 0 else scale * rng.standard_normal(p * ny)
        sol = minimize(
            lambda w: _radius(F, G, H, w.reshape(p, ny)),
            w0,
            method="Nelder-Mead",
            options={"maxiter": SEARCH_MAXITER, "xatol": 1e-10, "fatol": 1e-12},
        )
        if sol.fun < best:
            best_w, best = sol.x, float(sol.fun)
    return best_w.reshape(p, ny)


def stabilising_inverse(plant: Plant, tol: float | None = None) -> StabilisingInverse:
    """The inverse of ``C B`` giving the law's loop the smallest spectral radius found (module docstring).

    Parameters
    ----------
    plant:
        The plant.
    tol:
        Rank threshold of ``C B`` (:func:`~perfect_control.core.inverses.cb_rank`).

    Returns
    -------
    StabilisingInverse
        The inverse, the radius reached, whether the loop is stable, the
        bound the fixed zeros set and how it was found. It need not be stable:
        a fixed zero (an invariant zero) on or outside the unit circle bounds
        the radius from below for every inverse.

    Examples
    --------
    >>> from perfect_control import Plant, control_zeros, stabilising_inverse
    >>> plant = Plant([[2.0, 0.0], [0.0, 0.5]], [[1.0, 0.0], [0.0, 1.0]], [[1.0, 1.0]], delay=2)
    >>> round(float(abs(control_zeros(plant)).max()), 6)   # the Moore-Penrose law: unstable
    1.25
    >>> best = stabilising_inverse(plant)
    >>> bool(best.stable), best.spectral_radius             # deadbeat: the free zero placed at 0
    (True, 0.0)
    """
    plant = as_plant(plant)
    structure = zero_structure(plant, tol)
    m, ny, p = structure.free_dimension, plant.ny, structure.kernel.shape[1]
    fixed = structure.fixed_zeros
    bound = float(np.abs(fixed).max(initial=0.0))
    if bound <= ZERO_RTOL * max(1.0, float(np.linalg.norm(structure.F, 2)) if m else 1.0):
        bound = 0.0  # zero poles computed with rounding
    W = np.zeros((p, ny))
    if m == 0:
        how = f"no search: {structure.reason}; M^+ is as good as any inverse"
    else:
        targets = bound * np.arange(1, m + 1) / (m + 1)  # all at 0 (deadbeat) when the bound is 0
        W_placed, placed = place_free_part(structure, targets)
        if W_placed is not None:
            try:
                check_reached(structure.F - structure.G @ W_placed @ structure.H, targets, placed)
                W, how = W_placed, f"placement of the {m} free zeros at {np.round(targets, 4).tolist()}: {placed}"
            except ZeroPlacementError:
                W_placed = None
        if W_placed is None:
            W = _search(structure, ny)
            how = (
                f"local search: Nelder-Mead on the spectral radius of the {m} free zeros over W ({p} x {ny}), "
                f"from W = 0 and {SEARCH_STARTS - 1} seeded starts (placement did not reach the bound)"
            )
    X = structure.inverse(W)
    decision = cb_rank(plant.C, plant.B, tol)
    check_inverse(plant.CB, X, decision.rank, decision.tolerance, what="the stabilising inverse")
    tests = loop_tests(plant.A, plant.B, plant.C, X, plant.delay)
    if bound >= 1.0 - UNIT_CIRCLE_BAND:
        how += (
            f"; the fixed control zeros (the plant's invariant zeros among them) reach |z| = {bound:.4g} >= 1, "
            "so no inverse of C B stabilises the law's loop: consider MPC"
        )
    return StabilisingInverse(read_only(X), tests.spectral_radius, tests.stable, bound, fixed, how)
