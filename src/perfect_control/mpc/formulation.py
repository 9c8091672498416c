"""The rule of ``MPC(..., formulation="auto")``: condensed or sparse QP, from the sizes of their matrices."""

from __future__ import annotations

from ..core.plant import Plant
from ..qp.prediction import PredictionModel
from .problem import MPCQP, MPCBounds, MPCWeights, condensed_qp, sparse_qp

__all__ = ["choose_formulation"]


def choose_formulation(plant: Plant, horizon: int, weights: MPCWeights, bounds: MPCBounds) -> tuple[str, MPCQP]:
    """The rule of ``formulation="auto"``: fewer non-zeros in ``P`` and ``A`` wins, ties to condensed.

    OSQP's work per iteration scales with the non-zeros of its KKT matrix
    ``[P A'; A -rho^-1 I]``, that is with ``nnz(P) + nnz(A)``. The sparse QP is
    built first (cheap); the condensed Hessian is dense, ``(N nu)^2``
    non-zeros, so when that count alone exceeds the sparse total the
    condensed QP is not even built. The condensed QP wins for short
    horizons and for plants with many states and few inputs; the sparse one
    for long horizons.

    Returns the chosen name and its QP (the variant of :func:`default_variant`).
    """
    sparse = sparse_qp(plant, horizon, weights, bounds)
    n_sparse = sparse.problem.P.nnz + sparse.problem.A.nnz
    if (horizon * plant.nu) ** 2 > n_sparse:
        return "sparse", sparse
    condensed = condensed_qp(PredictionModel(plant, horizon), weights, bounds)
    if condensed.problem.P.nnz + condensed.problem.A.nnz <= n_sparse:
        return "condensed", condensed
    return "sparse", sparse
