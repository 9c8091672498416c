"""Pure builders of the one-step QP of eq. (12) in four formulations.

The one-step problem minimises the predicted output error over ``u = u(k)``:

.. math::

    \\min_u \\; \\| M u - r \\|^2, \\qquad M = C B, \\qquad r = y_{ref}(k+d) - f(k),

with ``f(k) = Phi x(k) + H vec(u_past)`` the free response of eq. (21). The
data ``M``, ``Phi``, ``H`` are taken from the CasADi model
:class:`~perfect_control.qp.prediction.PredictionModel` with horizon 1, so the
QP and the MPC share one predictor. Write the parameter of a step as
``p = [x(k); vec(u_past); y_ref(k+d)]``; then ``r = W p`` with
``W = [-Phi, -H, I]``, and every QP vector below is a fixed matrix times ``p``:
per step only vectors change, never a matrix.

When ``M`` is rank deficient the minimiser is not unique. The *minimum-norm*
minimiser is the pseudoinverse solution ``u = M^+ r`` of the closed-form law.
With the skeleton factorisation ``M = F G`` (``F`` full column rank, ``G``
full row rank, :func:`~perfect_control.core.inverses.rank_factorization`) the
formulations are (all in OSQP's form ``min 1/2 z'Pz + q'z, l <= Az <= u``,
``z = u(k)``):

``"min-norm"``
    ``min 1/2 ||u||^2  s.t.  G u = F^+ r``. ``M u = M u'`` iff
    ``G u = G u'``, and the minimisers of ``||Mu - r||`` are exactly the
    solutions of ``G u = F^+ r``; the rows of ``G`` are independent. The
    unique solution is ``G^T (G G^T)^{-1} F^+ r = M^+ r``: the law, exactly.
``"normal-equations"``
    ``min 1/2 ||u||^2  s.t.  M^T M u = M^T r``. In exact arithmetic the same
    solution, but the ``nu`` equality rows have rank ``rank M`` (dependent
    rows, which some solvers reject), and ``M^T M`` squares the conditioning:
    the QP is solved as posed, and what is posed is not the law to
    ``eps cond(M)^2`` (forming ``M^T M``, ``M^T r`` in floating point) plus
    ``rho / sigma_r^2`` (the rows met to a residual ``rho``). On a plant with
    ``sigma_min / sigma_max(CB) = 1e-4`` qpOASES's and Clarabel's answers were
    ``4e-5`` and ``1.5e-4`` off the law (``|u| ~ 1e4``) with a solver error
    estimate (of the QP as posed) of 0. See :meth:`OneStepProblem.formulation_error_bound`.
``"tikhonov"``
    ``min ||M u - r||^2 + eps ||u||^2``: strongly convex, solution
    ``(M^T M + eps I)^{-1} M^T r``, which is off the law by at most
    ``eps ||r|| / sigma_r^3`` (``sigma_r`` the smallest non-zero singular
    value of ``M``); its Hessian ``M^T M + eps I`` squares the conditioning too.
``"least-squares"``
    ``min ||M u - r||^2`` as it stands: singular Hessian ``M^T M``; a solver
    returns *a* minimiser (same ``M u``, hence the same ``y(k+d)``), which in
    general differs from the law by a vector of ``ker M``.

Input bounds ``u_min <= u <= u_max`` (optional) are rows ``I u`` of ``A``.
With bounds the minimum-norm problem is lexicographic (two QPs per step):

1. ``u* = argmin ||M u - r||^2`` over the box — the stage-1 problem is the
   bounded ``"least-squares"`` one; its optimal ``M u*`` is unique although
   ``u*`` is not;
2. ``min 1/2 ||u||^2`` over the box subject to ``G u = G u*`` (``"min-norm"``)
   or ``M^T M u = M^T M u*`` (``"normal-equations"``).

When ``rank M = nu`` (``M`` of full column rank) ``M^T M`` is positive
definite, ``u*`` is the unique minimiser, and stage 2's feasible set is the
single point ``u*``: the step is stage 1 alone. (Posing stage 2 anyway asks a
solver for the one point of a set of empty interior, which ADMM can report as
infeasible: seen with OSQP on a plant with ``nu = ny = 10``.)

Stage 2's parameter is ``u*`` itself. ``"tikhonov"`` and ``"least-squares"``
stay single QPs with the box added.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .._validation import as_bounds, as_nonnegative_float, read_only
from ..core.inverses import cb_rank, least_squares_left_inverse, rank_factorization
from ..core.plant import Plant, as_plant
from ..errors import InvalidParameterError, InvalidTypeError
from ..solvers.box_least_squares import LeastSquaresFactor
from ..solvers.contract import QPProblem
from .parametric import ParametricQP
from .prediction import PredictionModel

__all__ = [
    "FORMULATIONS",
    "FORMULATION_ERROR",
    "DEFAULT_TIKHONOV_EPS",
    "ParametricQP",
    "OneStepProblem",
    "input_bounds",
    "build_one_step_qp",
]

#: The formulations of the one-step problem and what each one shows.
FORMULATIONS: dict[str, str] = {
    "min-norm": "min ||u||^2 s.t. G u = F^+ r (independent rows): the law exactly",
    "normal-equations": "min ||u||^2 s.t. M'M u = M'r (dependent rows): the law in exact arithmetic, "
    "off it by its formulation error bound in floating point (cond(M)^2)",
    "tikhonov": "min ||Mu - r||^2 + eps ||u||^2: off the law by at most eps ||r|| / sigma_r^3",
    "least-squares": "min ||Mu - r||^2 (singular Hessian): same y(k+d), u not unique",
}

#: What each formulation's own error against the law is, beyond the solver's (the terms of
#: :meth:`OneStepProblem.formulation_error_bound`; ``g = (ny + nu) eps`` the rounding of a product of M').
FORMULATION_ERROR: dict[str, str] = {
    "min-norm": "none beyond the solver's: G and F^+ come from the SVD of M, backward stable like the law's M^+ "
    "(with bounds: stage 1 is a least-squares QP, g (s1^2 |u| + s1 |r|) / s_r^2)",
    "normal-equations": "(sqrt(nu) rho + g (s1^2 |u| + s1 |r|)) / s_r^2 + |u's part in ker M|: M'M and M'r formed "
    "in floating point, the rows met to a residual rho, amplified by 1 / s_r^2",
    "tikhonov": "eps |u| / s_r^2 (the bias) + g (s1^2 |u| + s1 |r|) / lambda_min(M'M + eps I)",
    "least-squares": "g (s1^2 |u| + s1 |r|) / s_r^2 on the part of u in range(M') (u itself is not unique)",
}

#: Default Tikhonov weight: small against the singular values of the paper's
#: examples (sigma_r ~ 0.5-3), large against solver tolerances (1e-9).
DEFAULT_TIKHONOV_EPS = 1e-6


@dataclass(frozen=True)
class OneStepProblem:
    """The one-step QP(s) of eq. (12) for a plant, in one formulation.

    Attributes
    ----------
    formulation:
        One of :data:`FORMULATIONS`.
    stages:
        One :class:`ParametricQP`, or two for the lexicographic bounded
        ``"min-norm"``/``"normal-equations"`` problems. Stage 1's parameter is
        ``p = [x; vec(u_past); y_ref]``; stage 2's is the stage-1 input ``u*``.
        The decision variable of every stage is ``z = u(k)``.
    M, F, G:
        ``M = C B`` (from the CasADi model) and its skeleton factors ``M = F G``.
    residual_map:
        ``W = [-Phi, -H, I]`` with ``r = y_ref - f = W p``.
    u_min, u_max:
        The input bounds (``-inf``/``inf`` where absent).
    eps:
        The Tikhonov weight (``None`` for the other formulations).
    rank_tolerance:
        The threshold that decided ``rank M`` (singular values at or below it count as zero).
    """

    formulation: str
    stages: tuple[ParametricQP, ...]
    M: np.ndarray
    F: np.ndarray
    G: np.ndarray
    residual_map: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    eps: float | None
    rank_tolerance: float = 0.0

    @property
    def bounded(self) -> bool:
        """Whether any input bound is finite."""
        return bool(np.isfinite(self.u_min).any() or np.isfinite(self.u_max).any())

    @property
    def lexicographic(self) -> bool:
        """Whether a step solves two QPs (best residual, then minimum norm); not when ``rank M = nu``."""
        return len(self.stages) == 2

    @property
    def rank(self) -> int:
        """``rank M``, as decided by the package's rank rule."""
        return self.G.shape[0]

    @property
    def least_squares_factor(self) -> LeastSquaresFactor | None:
        """``M`` with its rank tolerance when stage 1 is a least-squares QP over the box with a singular
        Hessian (``P = M^T M``, bounds, ``rank M < nu``, not ``"tikhonov"``), else ``None``.

        :func:`~perfect_control.solvers.make_solver` gives such a stage to
        :class:`~perfect_control.solvers.box_least_squares.BoxLeastSquaresSolver`.
        """
        if not self.bounded or self.formulation == "tikhonov" or self.rank == self.M.shape[1]:
            return None
        return LeastSquaresFactor(self.M, self.rank_tolerance)

    @property
    def n_parameters(self) -> int:
        """Length of ``p = [x; vec(u_past); y_ref]``."""
        return self.residual_map.shape[1]

    def residual(self, p: np.ndarray) -> np.ndarray:
        """``r = y_ref(k+d) - f(k) = W p``."""
        return self.residual_map @ p

    @property
    def singular_values(self) -> np.ndarray:
        """The singular values of ``M`` counted in its rank, largest first (``F = U_r S_r``)."""
        return np.linalg.norm(self.F, axis=0)

    def formulation_error_bound(self, u: np.ndarray, r_norm: float, violation: float) -> float:
        """A bound of how far the formulation's exact answer, in floating point, is from the law's.

        The solver's error (its ``error_estimate``) is about the QP as posed;
        this is the error of what is posed. With ``s1 >= ... >= s_r`` the
        singular values of ``M`` counted in its rank, ``g = (ny + nu) eps``
        (the rounding of a product of ``M'`` with ``M`` or ``r``), ``u`` the
        answer, ``r_norm = ||r||`` and ``violation`` the largest violation of
        the QP's rows at the answer (the stage's ``primal_residual``):

        - ``"min-norm"``: 0 (``G``, ``F^+`` from the SVD, backward stable as
          the law's ``M^+``); with bounds the stage-1 least-squares term below
          (alone, for ``"normal-equations"`` too, when ``rank M = nu``);
        - ``"normal-equations"``: ``(sqrt(nu) violation + g (s1^2 ||u|| +
          s1 ||r||)) / s_r^2`` plus ``||(I - G'G) u||``, the part of ``u`` in
          ``ker M`` (the law has none; dependent rows formed in floating
          point can put some there). ``M'M u = M'r`` is ``M'M`` perturbed by
          ``g s1^2`` and ``M'r`` by ``g s1 ||r||``, and a residual of the
          rows moves ``u`` in ``range(M')`` by itself over ``s_r^2``: the
          conditioning is squared, about ``eps cond(M)^2 ||u||``;
        - ``"tikhonov"``: the bias ``eps_w ||u|| / s_r^2`` (exactly
          ``eps_w / s_i^2`` times the answer's component along ``v_i``; at most
          ``eps_w ||r|| / s_r^3``) plus ``g (s1^2 ||u|| + s1 ||r||) /
          lambda_min(M'M + eps_w I)``;
        - ``"least-squares"``: ``g (s1^2 ||u|| + s1 ||r||) / s_r^2``, for the
          part of ``u`` in ``range(M')`` (``u`` itself is not unique).

        Terms of first order in ``eps``: "about", not a rigorous enclosure.
        With input bounds the reference is the lexicographic solution, not
        the law. ``nan`` when ``violation`` is.
        """
        s = self.singular_values
        if not s.size:  # rank 0: every formulation gives u = 0, as the law
            return 0.0 if violation == violation else float("nan")
        nu, ny = self.M.shape[1], self.M.shape[0]
        g = (ny + nu) * np.finfo(np.float64).eps
        s1, sr = float(s[0]), float(s[-1])
        u_norm = float(np.linalg.norm(u))
        formation = g * (s1 * s1 * u_norm + s1 * r_norm)
        f = self.formulation
        if f == "tikhonov":
            lam = sr * sr + self.eps if s.size == nu else self.eps
            return self.eps * u_norm / (sr * sr) + formation / lam + 0.0 * violation
        if f == "least-squares":
            return formation / (sr * sr) + 0.0 * violation
        stage1 = formation / (sr * sr) if self.bounded else 0.0  # the bounded least-squares stage
        if f == "min-norm" or (self.bounded and not self.lexicographic):  # (rank M = nu: stage 1 alone)
            return stage1 + 0.0 * violation
        kernel = float(np.linalg.norm(u - self.G.T @ (self.G @ u))) if s.size < nu else 0.0
        return stage1 + (np.sqrt(nu) * violation + formation) / (sr * sr) + kernel


def input_bounds(u_min, u_max, nu: int) -> tuple[np.ndarray, np.ndarray]:
    """Validate input bounds: ``None``, a scalar or a length-``nu`` vector each.

    ``-inf`` (for ``u_min``) and ``inf`` (for ``u_max``) mark a missing side;
    ``None`` means no bound at all. See :func:`perfect_control._validation.as_bounds`
    for the errors.
    """
    return as_bounds(u_min, u_max, ("u_min", "u_max"), nu, per=("input", "nu"))


def _problem(P, q, A, l, u) -> QPProblem:
    return QPProblem(
        P=sp.csc_matrix(np.asarray(P, dtype=np.float64)),
        q=read_only(q),
        A=sp.csc_matrix(np.asarray(A, dtype=np.float64)),
        l=read_only(l),
        u=read_only(u),
    )


def _stage(P, q_map, A, bounds, lu_map, parameter: str) -> ParametricQP:
    """A stage with ``q = q_map theta`` and ``l0 + lu_map theta <= A z <= u0 + lu_map theta``, ``bounds = (l0, u0)``."""
    l0, u0 = bounds
    problem = _problem(P, np.zeros(P.shape[0]), A, l0, u0)
    return ParametricQP.from_maps(problem, q_map, lu_map, lu_map, parameter)


def build_one_step_qp(
    plant: Plant | PredictionModel,
    formulation: str = "min-norm",
    *,
    u_min=None,
    u_max=None,
    eps: float = DEFAULT_TIKHONOV_EPS,
    tol: float | None = None,
) -> OneStepProblem:
    """Build the one-step QP of eq. (12) for ``plant`` in the given formulation.

    Parameters
    ----------
    plant:
        A :class:`~perfect_control.core.plant.Plant`, or a horizon-1
        :class:`~perfect_control.qp.prediction.PredictionModel` of one (its
        Jacobians are the QP data).
    formulation:
        ``"min-norm"``, ``"normal-equations"``, ``"tikhonov"`` or
        ``"least-squares"`` (see the module docstring).
    u_min, u_max:
        Optional input bounds, see :func:`input_bounds`.
    eps:
        Tikhonov weight (> 0), used by ``"tikhonov"`` only.
    tol:
        Rank threshold for the skeleton factorisation; by default the
        package's rule for ``C B``, ``max(ny, n, nu) eps ||C|| ||B||``
        (:func:`~perfect_control.core.inverses.cb_rank`), the same decision as the law's.

    Returns
    -------
    OneStepProblem
    """
    if isinstance(plant, PredictionModel):
        model = plant
        if model.horizon != 1:
            raise InvalidParameterError(
                f"the one-step QP needs a PredictionModel with horizon 1, got horizon {model.horizon}."
            )
    else:
        model = PredictionModel(as_plant(plant), horizon=1)
    if not isinstance(formulation, str):
        raise InvalidTypeError(
            f"formulation must be a string, one of {', '.join(FORMULATIONS)}; got {formulation!r} of type "
            f"{type(formulation).__name__}."
        )
    if formulation not in FORMULATIONS:
        raise InvalidParameterError(f"formulation must be one of {', '.join(FORMULATIONS)}; got {formulation!r}.")
    nu, ny = model.plant.nu, model.plant.ny
    lo, hi = input_bounds(u_min, u_max, nu)
    weight = as_nonnegative_float(eps, "eps", positive=True) if formulation == "tikhonov" else None

    M = model.Gamma
    rank_tol = float(cb_rank(model.plant.C, model.plant.B, tol).tolerance)
    F, G = rank_factorization(M, rank_tol)
    W = np.hstack([-model.Phi, -model.H, np.eye(ny)])
    n_p = W.shape[1]
    bounded = bool(np.isfinite(lo).any() or np.isfinite(hi).any())
    # Box rows I u, before any equality rows (the order of DAQP's rows: its simple bounds first, so the
    # adapter passes the vectors as they are, with no gather per step); their vectors do not depend on the parameter.
    box_A = np.eye(nu) if bounded else np.zeros((0, nu))
    box_lo, box_hi = (lo, hi) if bounded else (np.zeros(0), np.zeros(0))
    nbox = box_A.shape[0]
    zeros_box = np.zeros((nbox, n_p))

    def least_squares(hessian: np.ndarray) -> ParametricQP:
        # 1/2 u'(M'M + eps I)u - (M'W p)'u = 1/2 (||Mu - r||^2 + eps ||u||^2) - 1/2 ||r||^2
        return _stage(hessian, -(M.T @ W), box_A, (box_lo, box_hi), zeros_box, "p = [x; vec(u_past); y_ref]")

    def min_norm(E: np.ndarray, E_map: np.ndarray) -> ParametricQP:
        # min 1/2 ||u||^2 s.t. E u = E_map theta (equality rows), box rows before them.
        A = np.vstack([box_A, E])
        eq_map = np.vstack([np.zeros((nbox, E_map.shape[1])), E_map])
        l0 = np.concatenate([box_lo, np.zeros(E.shape[0])])
        u0 = np.concatenate([box_hi, np.zeros(E.shape[0])])
        parameter = "u* (the stage-1 input)" if bounded else "p = [x; vec(u_past); y_ref]"
        return _stage(np.eye(nu), np.zeros((nu, E_map.shape[1])), A, (l0, u0), eq_map, parameter)

    MtM = M.T @ M
    if formulation == "tikhonov":
        stages = (least_squares(MtM + weight * np.eye(nu)),)
    elif formulation == "least-squares":
        stages = (least_squares(MtM),)
    else:
        E = G if formulation == "min-norm" else MtM
        if bounded and G.shape[0] == nu:  # rank M = nu: the bounded least-squares minimiser is unique
            stages = (least_squares(MtM),)
        elif bounded:  # lexicographic: stage 2's right-hand side is E u*
            stages = (least_squares(MtM), min_norm(E, E))
        elif formulation == "min-norm":  # G u = F^+ r = F^+ W p
            stages = (min_norm(E, least_squares_left_inverse(F) @ W if F.shape[1] else np.zeros((0, n_p))),)
        else:  # M'M u = M'r = M'W p
            stages = (min_norm(E, M.T @ W),)
    return OneStepProblem(
        formulation=formulation,
        stages=stages,
        M=read_only(M),
        F=read_only(F),
        G=read_only(G),
        residual_map=read_only(W),
        u_min=lo,
        u_max=hi,
        eps=weight,
        rank_tolerance=rank_tol,
    )
