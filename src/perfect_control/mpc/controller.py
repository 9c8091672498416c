"""Model predictive control of a delayed plant, with input, rate and output constraints.

At every step the controller solves, over ``U = [u(k); ...; u(k+N-1)]``,

.. math::

    \\min_U \\sum_{i=0}^{N-1} \\|y(k+d+i) - y_{ref}(k+d+i)\\|^2_Q + \\|u(k+i)\\|^2_R
    + \\|u(k+i) - u(k+i-1)\\|^2_{R_\\Delta}

subject to ``u_min <= u <= u_max``, ``du_min <= u(k+i) - u(k+i-1) <= du_max``
(the first rate measured from the last issued input ``u(k-1)``) and
``y_min <= y <= y_max`` on the predicted outputs, softened by default; it
applies ``u(k)`` and repeats (receding horizon). The d-1 inputs already
issued, ``u_past``, enter the prediction exactly. The QP data come from
:mod:`perfect_control.mpc.problem`; a solver from
:func:`perfect_control.solvers.make_solver` is set up once, and each step
costs one matrix-vector product plus a warm-started solve with updated vectors.

The last issued input ``u(k-1)``
    For ``d > 1`` it is ``u_past[0]``. For ``d = 1`` there is no ``u_past``,
    so the controller remembers the input its :meth:`MPC.control` returned last
    (zero at construction and after :meth:`MPC.reset`); pass ``u_prev=`` to
    :meth:`MPC.control` or :meth:`MPC.plan` to give it explicitly, e.g. when
    the applied input differed from the planned one (saturation elsewhere).

Relation to the paper: with ``N = 1``, ``Q = I``, ``R = eps I`` and
``R_delta = 0`` the input tends to the perfect control law as ``eps -> 0``;
see :mod:`perfect_control.mpc.relations`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from .._validation import as_positive_int, as_preview, as_solver_options
from ..core.inverses import numerical_rank, rank_rule
from ..core.plant import Plant, as_plant
from ..errors import InfeasibleError, InvalidParameterError, SolverError
from ..qp.prediction import PredictionModel
from ..solvers.contract import SolveRecord
from .problem import (
    FORMULATIONS,
    MPCQP,
    MPCBounds,
    MPCWeights,
    condensed_qp,
    default_variant,
    input_hessian,
    mpc_bounds,
    mpc_weights,
    sparse_qp,
)

__all__ = ["MPC", "MPCPlan", "choose_formulation"]

#: The default weight of softened output bounds: infinite, i.e. prioritised (least violation first).
DEFAULT_SOFT_WEIGHT = float("inf")

#: Stage 2 of prioritised soft bounds widens the output bounds by ``s* (1 + RELAX_RELATIVE) +
#: RELAX_ABSOLUTE`` (plus ten times stage 1's constraint residual). Widening by s* alone leaves a
#: feasible set of zero thickness where a bound is violated, on which an ADMM solver such as OSQP
#: converges very slowly or not at all; a small relative margin gives that set a thickness, so the
#: problem stays well posed, at the price of at most a 1e-6 relative excess over the least violation.
RELAX_RELATIVE = 1e-6
RELAX_ABSOLUTE = 1e-9


@dataclass(frozen=True, eq=False)
class MPCPlan:
    """One MPC solve: the planned inputs, the predicted outputs and the solver's record.

    Attributes
    ----------
    u: (N, nu)
        Planned inputs ``u(k), ..., u(k+N-1)``, time-major; ``u[0]`` is applied.
    record:
        The solver's :class:`~perfect_control.solvers.contract.SolveRecord` of the solve that gave ``u``.
    y_ref: (N, ny)
        The reference preview ``y_ref(k+d), ..., y_ref(k+d+N-1)`` used.
    u_prev: (nu,)
        The last issued input ``u(k-1)`` the rate terms were measured from.
    formulation:
        ``"condensed"`` or ``"sparse"``.
    violation_record:
        With prioritised soft output bounds, the record of the first stage
        (least violation); ``None`` otherwise.

    The predicted outputs :attr:`y`, the :attr:`cost` and the
    :attr:`output_violation` are computed on first access.
    """

    u: np.ndarray
    record: SolveRecord
    y_ref: np.ndarray
    u_prev: np.ndarray
    formulation: str
    violation_record: SolveRecord | None
    _qp: MPCQP = field(repr=False, compare=False)
    _theta: np.ndarray = field(repr=False, compare=False)
    _z: np.ndarray = field(repr=False, compare=False)
    _weights: MPCWeights = field(repr=False, compare=False)
    _bounds: MPCBounds = field(repr=False, compare=False)

    @property
    def horizon(self) -> int:
        """N."""
        return self.u.shape[0]

    @cached_property
    def y(self) -> np.ndarray:
        """Predicted outputs ``y(k+d), ..., y(k+d+N-1)``, shape (N, ny)."""
        return self._qp.outputs(self._theta, self._z)

    @cached_property
    def violation(self) -> np.ndarray:
        """Predicted violation of the output bounds, ``max(0, y - y_max, y_min - y)``, shape (N, ny).

        Non-zero only where a soft bound had to give way (hard bounds are met
        to solver tolerance or the solve raised :class:`InfeasibleError`).
        """
        b = self._bounds
        return np.maximum(0.0, np.maximum(self.y - b.y_max, b.y_min - self.y))

    @property
    def output_violation(self) -> float:
        """The largest predicted output-bound violation of this plan (0 when none)."""
        return float(self.violation.max(initial=0.0))

    @cached_property
    def cost(self) -> float:
        """The MPC objective ``J`` at the plan, with the penalty ``rho (s + s^2)`` of soft bounds for a
        finite ``soft_weight`` (prioritised soft bounds have no penalty term: see :attr:`violation`)."""
        w = self._weights
        e = self.y - self.y_ref
        du = np.diff(np.vstack([self.u_prev, self.u]), axis=0)
        J = np.einsum("ij,jk,ik->", e, w.Q, e) + np.einsum("ij,jk,ik->", self.u, w.R, self.u)
        J += np.einsum("ij,jk,ik->", du, w.R_delta, du)
        if self._bounds.output_constraints == "soft" and np.isfinite(self._bounds.soft_weight):
            s = self.violation[:, self._bounds.bounded_outputs]
            J += self._bounds.soft_weight * float(np.sum(s + s * s))
        return float(J)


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


class MPC:
    """Constrained MPC with the common ``control(x, u_past, y_ref) -> u`` method.

    Parameters
    ----------
    plant:
        The plant.
    horizon:
        N >= 1, the number of planned inputs (and of predicted outputs
        ``y(k+d) ... y(k+d+N-1)``).
    Q, R, R_delta:
        Weights on the output error, the input and the input rate: a scalar
        ``w`` (``w I``), a diagonal vector or a symmetric PSD matrix. Defaults
        as MATLAB's MPC toolbox: ``Q = I``, ``R = 0``, ``R_delta = 0.1 I``;
        for the paper's one-step problem pass ``R_delta=0``.
    u_min, u_max, du_min, du_max:
        Hard bounds on the inputs and on their rates (scalars or vectors;
        ``None`` or ``∓inf`` for none). The first rate is ``u(k) - u(k-1)``.
    y_min, y_max:
        Bounds on the predicted outputs.
    output_constraints:
        ``"soft"`` (default): a slack ``s >= 0`` per bounded output and step,
        ``y_min - s <= y <= y_max + s``, penalised by ``soft_weight * (s + s^2)``
        (see ``soft_weight``). ``"hard"``: no slack; an infeasible problem
        raises :class:`~perfect_control.errors.InfeasibleError`.
    soft_weight:
        ``inf`` (default): prioritised soft bounds, the limit of the exact
        penalty as ``rho -> inf``. Each step solves two QPs: the least
        violation ``s*`` (minimising ``sum (s + s^2)`` over the hard input and
        rate bounds), then the MPC cost with the output bounds widened by
        ``s*`` (times ``1 + 1e-6``, see :data:`RELAX_RELATIVE`). The hard
        solution is returned whenever the hard problem is feasible, with no
        weight to tune. A finite ``rho`` instead solves one
        QP with the exact penalty ``rho (s + s^2)``, which returns the hard
        solution only when ``rho`` exceeds the largest multiplier of the
        output constraints and trades violation against cost otherwise. A
        ``rho`` large against the other weights can make OSQP stall: its
        stopping tolerances are relative to the size of the cost's gradient,
        and the small input weights drown in it.
    formulation:
        ``"condensed"``, ``"sparse"`` or ``"auto"`` (see :func:`choose_formulation`).
    solver:
        A name for :func:`perfect_control.solvers.make_solver`: ``"osqp"``
        (default), ``"qpsolvers:<name>"``, ``"casadi:<plugin>"``. A solver that
        needs a positive definite ``P`` (quadprog) needs ``formulation="condensed"``
        (the sparse QP's Hessian is singular in the states when ``rank C < n``).
    solver_options:
        Options passed to the solver (override the package's accurate defaults).
    verbose:
        Let the solver print.

    Raises
    ------
    InvalidTypeError
        ``plant`` is not a :class:`~perfect_control.core.plant.Plant`, or
        ``solver_options`` is not a mapping.
    InvalidParameterError, DimensionError, NonFiniteSettingError
        On bad weights or bounds (see :mod:`perfect_control._validation` for
        which class each mistake raises), and when the cost's Hessian in ``U`` is
        singular (``R`` and ``R_delta`` singular and ``Gamma`` rank deficient):
        the minimiser would not be unique and different solvers would return
        different inputs. Add a small ``R`` or ``R_delta``, or use
        :func:`perfect_control.mpc.relations.minimum_norm_limit` for the
        minimum-norm tie-break of the one-step problem.

    Attributes
    ----------
    qp:
        The :class:`~perfect_control.mpc.problem.MPCQP` (matrices and maps).
    solver:
        The solver object, set up once.
    violation_qp, violation_solver:
        The first stage of prioritised soft bounds (``None`` otherwise).
    last_plan:
        The :class:`MPCPlan` of the last :meth:`control` or :meth:`plan` call
        that succeeded (``None`` before the first); its ``output_violation``
        reports how far a soft output bound had to give way.
    last_record:
        The solver's record of the last solve, failed ones included (see
        :attr:`last_record`), as ``OneStepQP.last_record``.
    """

    def __init__(
        self,
        plant: Plant,
        horizon: int,
        Q=None,
        R=None,
        R_delta=None,
        u_min=None,
        u_max=None,
        du_min=None,
        du_max=None,
        y_min=None,
        y_max=None,
        output_constraints: str = "soft",
        soft_weight: float = DEFAULT_SOFT_WEIGHT,
        formulation: str = "auto",
        solver: str = "osqp",
        solver_options: dict[str, Any] | None = None,
        verbose: bool = False,
    ) -> None:
        from ..solvers import make_solver  # looked up at call time: CasADi and the solvers load lazily

        self.plant = plant = as_plant(plant)
        self.horizon = N = as_positive_int(horizon, "horizon")
        options = as_solver_options(solver_options)
        self.weights = mpc_weights(plant, Q, R, R_delta)
        self.bounds = mpc_bounds(
            plant,
            u_min=u_min,
            u_max=u_max,
            du_min=du_min,
            du_max=du_max,
            y_min=y_min,
            y_max=y_max,
            output_constraints=output_constraints,
            soft_weight=soft_weight,
        )
        self._prediction: PredictionModel | None = None
        self._check_unique_minimiser()
        w, b = self.weights, self.bounds
        if formulation == "auto":
            _, self.qp = choose_formulation(plant, N, w, b)
        elif formulation == "condensed":
            self.qp = condensed_qp(self._model(), w, b)
        elif formulation == "sparse":
            self.qp = sparse_qp(plant, N, w, b)
        else:
            raise InvalidParameterError(f"formulation must be 'auto' or one of {FORMULATIONS}, got {formulation!r}.")
        self.solver_name = solver
        self.solver = make_solver(solver, self.qp.problem, options=options, verbose=verbose)
        self.violation_qp: MPCQP | None = None
        self.violation_solver = None
        if b.output_constraints == "soft" and b.bounded_outputs.size and default_variant(b) == "hard":
            if self.qp.formulation == "condensed":
                self.violation_qp = condensed_qp(self._model(), w, b, "violation")
            else:
                self.violation_qp = sparse_qp(plant, N, w, b, "violation")
            self.violation_solver = make_solver(solver, self.violation_qp.problem, options, verbose)
        self.last_plan: MPCPlan | None = None
        self._last_record: SolveRecord | None = None
        self._u_last = np.zeros(plant.nu)
        self._zero_ref = np.zeros((N, plant.ny))
        self._zero_ref.setflags(write=False)

    # ------------------------------------------------------------ construction checks
    def _model(self) -> PredictionModel:
        """The CasADi prediction model, built once and only when needed (condensed QP, uniqueness check)."""
        if self._prediction is None:
            self._prediction = PredictionModel(self.plant, self.horizon)
        return self._prediction

    def _check_unique_minimiser(self) -> None:
        """Refuse a cost whose Hessian in ``U`` is singular, by the package's rank rule relative to its data.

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
        w, nu, plant = self.weights, self.plant.nu, self.plant
        if numerical_rank(w.R) == nu or numerical_rank(w.R_delta) == nu:
            return  # R > 0, or R_delta > 0 (the rate operator is invertible): positive definite
        H = input_hessian(self._model().Gamma, w, self.horizon)
        power, powers = np.eye(plant.n), 0.0
        for _ in range(self.horizon):
            powers += float(np.linalg.norm(power, 2))
            power = power @ plant.A
        g = float(np.linalg.norm(plant.C, 2)) * float(np.linalg.norm(plant.B, 2)) * powers
        norm = lambda W: float(np.linalg.norm(W, 2))  # noqa: E731
        scale = 2.0 * (norm(w.Q) * g * g + norm(w.R) + 4.0 * norm(w.R_delta))
        r = rank_rule(H, scale, name="the MPC cost's Hessian in U").rank
        if r < H.shape[0]:
            raise InvalidParameterError(
                f"the MPC cost is not strictly convex in the inputs: its Hessian (size {H.shape[0]}) has rank "
                f"{r}, so the minimiser is not unique and solvers would return different inputs. "
                "Add a small input weight (R=1e-6) or rate weight (R_delta=...), or, for the paper's "
                "one-step problem, use perfect_control.mpc.relations.minimum_norm_limit (the minimum-norm tie-break)."
            )

    # ------------------------------------------------------------ properties
    @property
    def formulation(self) -> str:
        """``"condensed"`` or ``"sparse"``: the formulation in use."""
        return self.qp.formulation

    @property
    def last_record(self) -> SolveRecord | None:
        """The solver's record of the last solve (``None`` before the first, and after :meth:`reset`).

        After a successful :meth:`plan` or :meth:`control` it is ``last_plan.record``;
        after one that raised :class:`~perfect_control.errors.SolverError` it is the
        error's record. With prioritised soft bounds it is the record of the second
        stage (the cost); the first stage's is ``last_plan.violation_record``. Every
        controller of the package exposes its latest record under this name, as
        :attr:`OneStepQP.last_record <perfect_control.qp.one_step.OneStepQP.last_record>` does.
        """
        return self._last_record

    def reset(self, u_prev=None) -> None:
        """Forget the remembered last input (``d = 1``): set it to ``u_prev`` (default zero)."""
        self._u_last = np.zeros(self.plant.nu) if u_prev is None else np.array(self.plant.check_input(u_prev, "u_prev"))
        self.last_plan = None
        self._last_record = None

    # ------------------------------------------------------------ per step
    def _reference(self, y_ref) -> np.ndarray:
        """``None`` -> zeros; a vector -> held over the horizon; a (T, ny) preview -> first N rows, last held."""
        if y_ref is None:
            return self._zero_ref
        return as_preview(y_ref, "y_ref", self.horizon, self.plant.ny)

    def _previous_input(self, u_past: np.ndarray, u_prev) -> np.ndarray:
        if self.plant.delay > 1:
            if u_prev is not None:
                raise InvalidParameterError(
                    f"u_prev is only for delay 1; with delay {self.plant.delay} the last issued input "
                    "u(k-1) is u_past[0]. Drop u_prev or put it in u_past[0]."
                )
            return u_past[0]
        if u_prev is None:
            return self._u_last
        return self.plant.check_input(u_prev, "u_prev")

    def plan(self, x, u_past=None, y_ref=None, *, u_prev=None) -> MPCPlan:
        """Solve the MPC problem at state ``x(k)``: the planned inputs and predicted outputs.

        Parameters
        ----------
        x:
            The state ``x(k)``, length n.
        u_past:
            ``[u(k-1), ..., u(k-d+1)]``, shape (d-1, nu), newest first; ``None`` means zeros.
        y_ref:
            ``None`` (zero), the reference ``y_ref(k+d)`` as a vector held over
            the horizon, or a preview (T, ny) with row i = ``y_ref(k+d+i)``.
        u_prev:
            Only for ``d = 1``: the last issued input ``u(k-1)``; default the
            input :meth:`control` returned last. :meth:`plan` itself remembers nothing.

        Raises
        ------
        InfeasibleError
            Hard constraints (input, rate, or ``output_constraints="hard"``) admit no input.
        SolverError
            The solver failed or was inaccurate; ``error.record`` says how.
        """
        p = self.plant
        x = p.check_state(x)
        up = p.check_history(u_past)
        r = self._reference(y_ref)
        prev = self._previous_input(up, u_prev)
        qp = self.qp
        theta = qp.theta(x, up, r, prev)
        first = None
        try:
            if self.violation_qp is not None:  # prioritised soft bounds: least violation first
                first = self.violation_solver.solve(*self.violation_qp.updates(theta))
                s_star = np.maximum(self.violation_qp.slacks(first.z), 0.0)
                q, lo, hi = qp.vectors(theta)  # new arrays, widened in place
                qp.relaxed(
                    lo, hi, s_star * (1.0 + RELAX_RELATIVE) + (RELAX_ABSOLUTE + 10.0 * first.record.primal_residual)
                )
            else:
                q, lo, hi = qp.updates(theta)  # None for a vector that never changes: the solver keeps it
            sol = self.solver.solve(q=q, l=lo, u=hi)
        except SolverError as exc:
            self._last_record = exc.record
            if not isinstance(exc, InfeasibleError):
                raise
            raise InfeasibleError(
                f"MPC (N = {self.horizon}, {qp.formulation}, solver {self.solver_name!r}): the hard constraints "
                f"admit no input sequence at this state (status {exc.status!r}). "
                + (
                    "The output bounds are hard; output_constraints='soft' keeps the loop running."
                    if self.bounds.output_constraints == "hard" and self.bounds.bounded_outputs.size
                    else "Check that the input and rate bounds are compatible with u(k-1)."
                ),
                exc.record,
            ) from None
        self._last_record = sol.record
        z = sol.z
        plan = MPCPlan(
            u=qp.inputs(z),
            record=sol.record,
            y_ref=r,
            u_prev=prev,
            formulation=qp.formulation,
            violation_record=None if first is None else first.record,
            _qp=qp,
            _theta=theta,
            _z=z,
            _weights=self.weights,
            _bounds=self.bounds,
        )
        self.last_plan = plan
        return plan

    def control(self, x, u_past=None, y_ref=None, *, u_prev=None) -> np.ndarray:
        """The input ``u(k)``: the first move of :meth:`plan` (receding horizon).

        For ``d = 1`` the returned input is remembered as ``u(k-1)`` of the next call.
        """
        u = self.plan(x, u_past, y_ref, u_prev=u_prev).u[0].copy()
        if self.plant.delay == 1:
            self._u_last = u
        return u

    def __repr__(self) -> str:
        return (
            f"MPC({self.plant!r}, horizon={self.horizon}, formulation={self.formulation!r}, "
            f"solver={self.solver_name!r})"
        )
