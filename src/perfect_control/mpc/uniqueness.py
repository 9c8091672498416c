"""Whether the MPC cost has a unique minimiser in the inputs: its Hessian in ``U`` judged by the rank rule."""

from __future__ import annotations

import numpy as np

from ..core._blas import single_threaded_blas
from ..core.inverses import numerical_rank, rank_rule
from ..core.plant import Plant
from ..errors import InvalidParameterError
from .problem import input_hessian
from .settings import MPCWeights

__all__ = ["check_unique_minimiser"]


def check_unique_minimiser(plant: Plant, weights: MPCWeights, horizon: int, gamma) -> None:
    """Refuse a cost whose Hessian in ``U`` is singular, by the package's rank rule relative to its data.

    ``gamma()`` gives the prediction's ``Gamma`` (called only when ``R`` and ``R_delta`` are both singular).

    ``H = 2 (Gamma' Q_N Gamma + R_N + D' Rd_N D)`` is computed from ``C``,
    ``A^p`` and ``B``; its rounding is of the order of
    ``eps (||Q|| g^2 + ||R|| + 4 ||R_delta||)`` with
    ``g = ||C|| ||B|| sum_{p < N} ||A^p||`` (a bound of ``||Gamma||`` from
    its blocks ``C A^p B``), whatever ``||H||`` is. The threshold is
    relative to that (:func:`~perfect_control.core.inverses.rank_rule`),
    as ``rank CB`` is decided relative to ``||C|| ||B||``: a ``C B`` that
    is zero to rounding makes ``H`` singular here instead of an
    ill-posed QP of curvature ``1e-32``.
    """
    w, nu = weights, plant.nu
    if numerical_rank(w.R) == nu or numerical_rank(w.R_delta) == nu:
        return  # R > 0, or R_delta > 0 (the rate operator is invertible): positive definite
    H = input_hessian(gamma(), w, horizon)
    power, powers = np.eye(plant.n), 0.0
    for _ in range(horizon):
        powers += float(np.linalg.norm(power, 2))
        power = power @ plant.A
    g = float(np.linalg.norm(plant.C, 2)) * float(np.linalg.norm(plant.B, 2)) * powers
    norm = lambda W: float(np.linalg.norm(W, 2))  # noqa: E731
    scale = 2.0 * (norm(w.Q) * g * g + norm(w.R) + 4.0 * norm(w.R_delta))
    with single_threaded_blas():  # an (N nu)-sized decomposition: see core._blas
        r = rank_rule(H, scale, name="the MPC cost's Hessian in U").rank
    if r < H.shape[0]:
        raise InvalidParameterError(
            f"the MPC cost is not strictly convex in the inputs: its Hessian (size {H.shape[0]}) has rank "
            f"{r}, so the minimiser is not unique and solvers would return different inputs. "
            "Add a small input weight (R=1e-6) or rate weight (R_delta=...), or, for the paper's "
            "one-step problem, use perfect_control.mpc.relations.minimum_norm_limit (the minimum-norm tie-break)."
        )
