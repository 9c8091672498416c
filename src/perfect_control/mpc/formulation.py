"""The rule of ``MPC(..., formulation="auto")``: condensed or sparse QP, by a cost model of an OSQP step.

The model predicts the wall time of one closed-loop step (update the vectors,
solve with OSQP, check the answer) for each formulation from the structure of
its QP, and the cheaper prediction wins (ties to condensed). Its constants
(:data:`COST_CONSTANTS`) were calibrated on a grid of plants and horizons with
``benchmarks/auto_formulation.py``, which prints the prediction next to the
measurement.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..core._blas import single_threaded_blas
from ..core.plant import Plant
from ..qp.prediction import PredictionModel
from .problem import MPCQP, MPCBounds, MPCWeights, condensed_qp, default_variant, input_hessian, sparse_qp

__all__ = ["choose_formulation", "formulation_costs", "condensed_variables", "COST_CONSTANTS"]

#: Seconds per unit of work, calibrated on the grid of ``benchmarks/auto_formulation.py``:
#: ``fixed`` per step, ``iteration`` per entry of the factor ``L`` and of the KKT matrix per ADMM
#: iteration, ``factor`` per flop of a factorisation (polishing), ``vector`` per entry of the dense
#: per-step products (the map ``theta -> (q, l, u)`` and the checker's ``P`` and ``A``); ``iterations``
#: the ADMM iterations of a well-conditioned step per formulation, and ``kappa_knee``, ``kappa_power``
#: the growth of the condensed QP's iterations with the condition number of its Hessian.
COST_CONSTANTS = {
    "fixed": 1.95e-4,
    "iteration": 4.5e-10,
    "factor": 1.9e-10,
    "vector": 1.86e-9,
    "iterations": {"condensed": 21.0, "sparse": 40.0},
    "kappa_knee": 3.0e6,
    "kappa_power": 2.0,
}


def _envelope(P: sp.spmatrix, A: sp.spmatrix) -> tuple[float, float, int]:
    """``(nnz L, flops, nnz K)`` of the KKT matrix ``K = [P A'; A -I]`` in reverse Cuthill-McKee order.

    The envelope (profile) of the reordered ``K`` bounds the non-zeros of its ``LDL'`` factor;
    the sum of the squared row lengths of the envelope bounds the work of factorising it.
    """
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    n, m = P.shape[0], A.shape[0]
    absA = abs(A)
    K = sp.bmat([[abs(P) + sp.eye(n), absA.T], [absA, sp.eye(m)]], format="csr")
    K = (K + K.T).tocsr()
    perm = reverse_cuthill_mckee(K, symmetric_mode=True)
    Kp = K[perm][:, perm].tocoo()
    first = np.arange(n + m)
    np.minimum.at(first, Kp.row, Kp.col)
    rows = (np.arange(n + m) - first + 1).astype(float)
    return float(rows.sum()), float((rows**2).sum()), int(K.nnz)


def _markov_gamma(plant: Plant, N: int) -> np.ndarray:
    """``Gamma`` of ``Y = ... + Gamma U`` from ``A, B, C`` (numpy): block ``(i, j) = C A^(i-j) B``, ``j <= i``."""
    ny, nu = plant.ny, plant.nu
    blocks, M = [], np.eye(plant.n)
    for _ in range(N):
        blocks.append(plant.C @ M @ plant.B)
        M = plant.A @ M
    G = np.zeros((N * ny, N * nu))
    for i in range(N):
        for j in range(i + 1):
            G[i * ny : (i + 1) * ny, j * nu : (j + 1) * nu] = blocks[i - j]
    return G


def _condensed_kappa(plant: Plant, N: int, weights: MPCWeights) -> float:
    """Condition number of the condensed Hessian in ``U`` (with a state terminal weight when there is one)."""
    H = input_hessian(_markov_gamma(plant, N), weights, N)
    if weights.P_N is not None:
        XU = np.hstack([np.linalg.matrix_power(plant.A, N - 1 - i) @ plant.B for i in range(N)])
        H = H + 2.0 * XU.T @ weights.P_N @ XU
    with single_threaded_blas():  # an (N nu)-sized eigenproblem: see core._blas
        ev = np.linalg.eigvalsh(0.5 * (H + H.T))
    return float(ev[-1] / max(ev[0], ev[-1] * 1e-16, 1e-300))


def _condensed_work(plant: Plant, N: int, bounds: MPCBounds) -> tuple[float, float, float, float]:
    """``(nnz L, flops, nnz K, vector work)`` of the condensed QP, from its sizes alone.

    The Hessian in ``U`` is dense and each output row is dense in ``U``, so the factor holds a dense
    block of their joint size ``nU + m_out`` (``(nU + m_out)^2 / 2`` entries, ``(nU + m_out)^3 / 3``
    flops); the input and rate rows and the slacks add a few entries each.
    """
    nU, nu = N * plant.nu, plant.nu
    n_theta = plant.n + (plant.delay - 1) * nu + N * plant.ny + nu
    soft = default_variant(bounds) == "penalty"
    lo, hi = bounds.output_bound_arrays(N)
    m_out = int(np.count_nonzero(np.isfinite(lo) | np.isfinite(hi)))  # bounded (step, output) pairs
    sides = int(np.isfinite(lo).sum() + np.isfinite(hi).sum())
    m_rows = N * (len(bounds.bounded_inputs) + len(bounds.rate_bounded_inputs)) + (int(sides) if soft else m_out)
    m_small = m_rows - (int(sides) if soft else m_out) + (m_out if soft else 0)
    dense = nU + (int(sides) if soft else m_out)
    n_z, m = nU + (m_out if soft else 0), m_rows + (m_out if soft else 0)
    nnz_k = nU * nU + dense * nU + 2 * m_small
    vector = (nU + 2 * (int(sides) if soft else m_out) + 2 * len(bounds.rate_bounded_inputs)) * n_theta
    return dense * dense / 2.0 + m_small, dense**3 / 3.0, nnz_k, vector + n_z * n_z + m * n_z


def _sparse_work(qp: MPCQP) -> tuple[float, float, float, float]:
    """``(nnz L, flops, nnz K, vector work)`` of a built (sparse) QP: the envelope of its KKT matrix."""
    p = qp.problem
    L, F, nnz_k = _envelope(p.P, p.A)
    n_z, m = p.P.shape[0], p.A.shape[0]
    return L, F, nnz_k, qp.row_map.size + n_z * n_z + m * n_z


def _step_time(work: tuple[float, float, float, float], iterations: float) -> float:
    c = COST_CONSTANTS
    L, F, nnz_k, vector = work
    return c["fixed"] + c["iteration"] * iterations * (L + nnz_k) + c["factor"] * F + c["vector"] * vector


def formulation_costs(
    plant: Plant,
    horizon: int,
    weights: MPCWeights,
    bounds: MPCBounds,
    sparse: MPCQP | None = None,
    full: bool = False,
) -> dict[str, float]:
    """The model's predicted seconds per closed-loop OSQP step, ``{"condensed": t_c, "sparse": t_s}``.

    See :func:`choose_formulation` for the model. ``sparse`` (the built sparse QP) saves building it again.
    The condition number of the condensed Hessian is computed only when it can change the choice, unless
    ``full`` (then the condensed prediction is complete, for comparing it with a measurement).
    """
    c = COST_CONSTANTS
    sparse = sparse_qp(plant, horizon, weights, bounds) if sparse is None else sparse
    t_sparse = _step_time(_sparse_work(sparse), c["iterations"]["sparse"])
    work_c = _condensed_work(plant, horizon, bounds)
    t_cond = _step_time(work_c, c["iterations"]["condensed"])
    constrained = bool(bounds.bounded_inputs.size or bounds.rate_bounded_inputs.size or bounds.bounded_outputs.size)
    # Without a constraint row there is no active set to miss: the adapter's Newton step makes the
    # answer exact whatever the conditioning. Otherwise the condition number matters only when it can
    # change the choice: only then is it worth its eigenvalues.
    if constrained and (full or t_cond <= t_sparse):
        kappa = _condensed_kappa(plant, horizon, weights)
        growth = max(1.0, kappa / c["kappa_knee"]) ** c["kappa_power"]
        t_cond = _step_time(work_c, c["iterations"]["condensed"] * growth)
    return {"condensed": t_cond, "sparse": t_sparse}


def condensed_variables(plant: Plant, horizon: int, bounds: MPCBounds) -> int:
    """The variables of the condensed QP: ``N nu`` inputs, plus one slack per bounded (step, output) pair of
    the exact-penalty soft bounds (a finite ``soft_weight``)."""
    slacks = 0
    if default_variant(bounds) == "penalty":
        lo, hi = bounds.output_bound_arrays(horizon)
        slacks = int(np.count_nonzero(np.isfinite(lo) | np.isfinite(hi)))
    return horizon * plant.nu + slacks


def choose_formulation(
    plant: Plant, horizon: int, weights: MPCWeights, bounds: MPCBounds, solver: str = "osqp"
) -> tuple[str, MPCQP]:
    """The rule of ``formulation="auto"``: the smaller predicted OSQP step time wins, ties to condensed.

    The model of one closed-loop step of a formulation is

    .. math::  t = c_0 + c_{it}\\, I\\, (\\mathrm{nnz}\\,L + \\mathrm{nnz}\\,K) + c_f\\, F + c_v\\, V

    - ``K = [P A'; A -rho^-1 I]`` is OSQP's KKT matrix and ``L`` its factor:
      each ADMM iteration solves with ``L`` and multiplies by ``P`` and ``A``.
      Condensed: the Hessian and the output rows are dense in ``U``, so
      ``nnz L = (nU + m_out)^2 / 2`` (``nU = N nu`` inputs, ``m_out`` output
      rows). Sparse: the envelope of ``K`` reordered by reverse Cuthill-McKee
      (:func:`scipy.sparse.csgraph.reverse_cuthill_mckee`), which bounds
      ``nnz L`` of the block-banded matrix.
    - ``F``: the flops of a factorisation, which polishing repeats on the
      active rows at every step: ``(nU + m_out)^3 / 3`` condensed, the sum of
      squared envelope row lengths sparse.
    - ``V``: the dense per-step products, the map ``theta -> (q, l, u)``
      (dense ``nU x n_theta`` for the condensed ``q``, small for the sparse one)
      and the answer checker's dense ``P`` and ``A``
      (``n_z^2 + m n_z`` entries).
    - ``I``: ADMM iterations per step, a constant per formulation for a
      well-conditioned QP; the condensed one grows as
      ``(kappa / kappa_knee)^p`` once the condition number ``kappa`` of its
      Hessian in ``U`` passes ``kappa_knee`` (polishing then misses the active
      set at the first pass and the accurate pass runs ADMM to tight
      tolerances, whose iterations grow with ``kappa``). Without any bound
      there is no active set to miss (the adapter's Newton step is exact)
      and ``I`` stays constant.

    The constants are :data:`COST_CONSTANTS`, calibrated against measured step
    times (``benchmarks/auto_formulation.py``); the model only has to rank the
    two formulations. The sparse QP is built first (cheap); ``kappa`` (an
    eigenvalue decomposition of the ``nU x nU`` Hessian, from ``A, B, C`` with
    numpy) is computed only when the condensed QP would win without it, and
    the condensed QP is built only when it is chosen.

    With ``solver="auto"`` (the default of :class:`~perfect_control.mpc.controller.MPC`) the
    condensed QP is chosen whenever it has at most
    :data:`~perfect_control.solvers.selection.DAQP_MAX_VARIABLES` variables
    (:func:`condensed_variables`): its dense Hessian is factorised once by the
    active-set solver DAQP, whose warm-started step costs far less than either
    OSQP formulation (see :mod:`perfect_control.solvers.selection`); larger
    problems follow the OSQP model above, and get OSQP.

    Returns the chosen name and its QP (the variant of :func:`default_variant`).
    """
    from ..solvers.selection import AUTO, DAQP_MAX_VARIABLES

    if solver == AUTO and condensed_variables(plant, horizon, bounds) <= DAQP_MAX_VARIABLES:
        return "condensed", condensed_qp(PredictionModel(plant, horizon), weights, bounds)
    sparse = sparse_qp(plant, horizon, weights, bounds)
    costs = formulation_costs(plant, horizon, weights, bounds, sparse=sparse)
    if costs["condensed"] <= costs["sparse"]:
        return "condensed", condensed_qp(PredictionModel(plant, horizon), weights, bounds)
    return "sparse", sparse
