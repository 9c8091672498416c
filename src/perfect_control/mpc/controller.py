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

Weights and horizon in other tools (the same controller needs these translations):

- horizon ``N``: python-control ``create_mpc_iosystem`` takes ``timepts`` of
  length T, and N = T - 2 reproduces it on its aircraft example (6 points,
  N = 4, no terminal cost); MATLAB ``mpc``: ``PredictionHorizon = N + d - 1``
  (its model holds the delay as states, so its first d - 1 outputs cannot be
  moved) and ``ControlHorizon`` equal to it; do-mpc: ``n_horizon = N``.
- ``Q`` on the outputs: python-control's ``quadratic_cost`` Q (on the states;
  with ``C = I`` the same); MATLAB ``Weights.OutputVariables`` ``w`` gives
  ``Q = diag(w**2)`` (MATLAB squares its weights, scale factors 1); do-mpc
  ``lterm`` (on ``x_k``, ``k = 0 .. N-1``).
- ``R`` on the inputs (default 0): python-control's R; MATLAB
  ``Weights.ManipulatedVariables`` ``w``: ``R = diag(w**2)``; do-mpc ``lterm`` in ``u``.
- ``R_delta`` on the input rate (default ``0.1 I``): python-control has none
  (pass ``R_delta=0``); MATLAB ``Weights.ManipulatedVariablesRate`` ``w``
  (default 0.1): ``R_delta = diag(w**2)``, so MATLAB's default is
  ``R_delta=0.01``; do-mpc ``set_rterm(u=r)``: ``R_delta = diag(r)``.
- ``terminal_weight``: python-control ``terminal_cost``; MATLAB ``setterminal``
  weights; do-mpc ``mterm`` (on ``x_N``); OSQP's MPC example ``QN``.

Forgetting ``R_delta=0`` when copying weights from a tool without a rate
term gives another controller (a rate penalty the other tool does not have);
:func:`repr` and :meth:`MPC.settings` show every value in use.

Relation to the paper: with ``N = 1``, ``Q = I``, ``R = eps I`` and
``R_delta = 0`` the input tends to the perfect control law as ``eps -> 0``;
see :mod:`perfect_control.mpc.relations`.
"""

from __future__ import annotations

import copy
from functools import cached_property
from typing import Any

import numpy as np

from .._validation import as_positive_int, as_preview, as_solver_options
from ..core._budget import mpc_bytes, require_memory
from ..core.plant import Plant, as_plant
from ..errors import InfeasibleError, InvalidParameterError, SolverError
from ..qp.prediction import PredictionModel
from ..solvers.contract import SolveRecord
from .formulation import choose_formulation
from .lean_step import LinearTermStep
from .plan import MPCPlan
from .problem import (
    FORMULATIONS,
    MPCQP,
    condensed_qp,
    default_variant,
    mpc_bounds,
    mpc_weights,
    sparse_qp,
)
from .settings import describe_weight
from .step_data import FastTheta, previous_input
from .targets import TARGETS, SteadyStateTarget, as_input_target, describe_target, input_target_q
from .uniqueness import check_unique_minimiser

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

#: How prioritised soft bounds spend their QPs: ``"auto"`` solves the hard problem first and the two
#: stages only when it is infeasible; ``"always"`` solves both stages at every step.
SOFT_STAGES = ("auto", "always")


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
    terminal_y_min, terminal_y_max:
        Bounds on the last predicted output ``y(k+d+N-1)`` only (on top of
        ``y_min``, ``y_max``; the tighter side holds there), hard or softened
        as the other output bounds are (``output_constraints``). ``None``: none.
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
        weight to tune. With ``soft_stages="auto"`` (default) each step first
        solves the hard problem and runs the two stages only when it is
        infeasible, so a step with no bound in the way costs one QP
        (:attr:`soft_counts` counts both kinds); ``"always"`` runs both stages. A finite ``rho`` instead solves one
        QP with the exact penalty ``rho (s + s^2)``, which returns the hard
        solution only when ``rho`` exceeds the largest multiplier of the
        output constraints and trades violation against cost otherwise. A
        ``rho`` large against the other weights can make OSQP stall: its
        stopping tolerances are relative to the size of the cost's gradient,
        and the small input weights drown in it.
    formulation:
        ``"condensed"``, ``"sparse"`` or ``"auto"`` (see :func:`choose_formulation`).
    solver:
        A name for :func:`perfect_control.solvers.make_solver`: ``"auto"``
        (default), ``"osqp"``, ``"daqp"``, ``"qpsolvers:<name>"``, ``"casadi:<plugin>"``.
        ``"auto"`` gives each QP of the controller the solver of
        :func:`~perfect_control.solvers.selection.choose_solver`: DAQP, an
        active-set solver warm started from the last working set, for a
        condensed QP of at most :data:`~perfect_control.solvers.selection.DAQP_MAX_VARIABLES` (3000) variables
        with a positive definite
        Hessian (with ``formulation="auto"`` such a QP is condensed), OSQP
        otherwise (larger QPs, and the least-violation stage of prioritised soft
        bounds, whose Hessian is singular). The solvers in use are
        :attr:`solver` ``.name``, :meth:`settings` ``["solvers"]`` and every record's
        ``solver``. A solver that
        needs a positive definite ``P`` (quadprog) needs ``formulation="condensed"``
        (the sparse QP's Hessian is singular in the states when ``rank C < n``).
    solver_options:
        Options passed to the solver (override the package's accurate defaults).
    verbose:
        Let the solver print.
    terminal_weight:
        ``None`` (default: ``Q`` at the last predicted step too), a weight on the
        output error ``y(k+d+N-1) - y_ref(k+d+N-1)`` that replaces ``Q`` there
        (MATLAB's terminal weight; OSQP's MPC example's ``QN`` when ``C = I``),
        or ``"lqr"``: ``(x - x_s)' P (x - x_s)`` on the last predicted state,
        ``P`` the DARE solution of :func:`~perfect_control.mpc.settings.lqr_terminal_weight`
        (needs ``R > 0``) and ``x_s`` the steady state of the last previewed
        reference. With ``"lqr"``, ``R_delta = 0`` and no active bound the first
        move is the infinite-horizon LQR's at every ``N``.
    u_ref:
        An input target: the input term of the cost becomes ``||u - u_ref||^2_R``.
        A vector (held over the horizon) or a preview (T, nu) whose rows are
        ``u_ref(k), u_ref(k+1), ...`` (the last held), or a callable ``j -> u_ref(j)``
        evaluated at ``k, ..., k+N-1`` (``k`` the number of :meth:`control` calls since
        construction or :meth:`reset`, so within :func:`~perfect_control.core.simulate.simulate`
        the loop's time, as for a callable ``y_ref``). :meth:`plan` and
        :meth:`control` take one per call too. See :mod:`perfect_control.mpc.targets`.
    target:
        ``"steady-state"``: the input target of each previewed reference row is
        its steady-state input ``u_s`` (:func:`~perfect_control.mpc.targets.steady_state_target`:
        ``(I - A) x_s = B u_s`` with ``C x_s`` closest to ``y_ref`` in the
        ``Q``-weighted least squares within the input bounds), so that a
        reachable constant reference is tracked without offset when ``R > 0``.
        ``None`` (default): no target (``u_ref`` or zero).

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

    Copies and pickles
        :mod:`pickle`, cloudpickle, :func:`copy.deepcopy` and :func:`copy.copy`
        (a deep copy) give an independent controller: the remembered last
        input (``d = 1``), :attr:`last_plan` and :attr:`last_record` are
        carried as data, the solvers are set up again where they are loaded
        with their warm start carried (see
        :class:`~perfect_control.solvers.contract.QPSolver`; where OSQP's ADMM
        state restarts, the solver's ``restored`` and the status of the copy's
        first record say so, and the inputs agree within the solver's
        accuracy). An :class:`MPCPlan` round-trips with its data, and computes
        ``y``, ``cost`` and ``violation`` as the original does.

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
        solver: str = "auto",
        solver_options: dict[str, Any] | None = None,
        verbose: bool = False,
        terminal_weight=None,
        soft_stages: str = "auto",
        u_ref=None,
        target: str | None = None,
        terminal_y_min=None,
        terminal_y_max=None,
    ) -> None:
        from ..solvers import make_solver  # looked up at call time: CasADi and the solvers load lazily

        self.plant = plant = as_plant(plant)
        self.horizon = N = as_positive_int(horizon, "horizon")
        if soft_stages not in SOFT_STAGES:
            raise InvalidParameterError(f"soft_stages must be one of {SOFT_STAGES}, got {soft_stages!r}.")
        self.soft_stages = soft_stages
        #: Steps solved by one QP (hard problem feasible) and by two (least violation, then the cost).
        self.soft_counts = {"one_qp": 0, "two_qp": 0}
        options = as_solver_options(solver_options)
        self.weights = mpc_weights(plant, Q, R, R_delta, terminal_weight)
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
            terminal_y_min=terminal_y_min,
            terminal_y_max=terminal_y_max,
        )
        two_stage = self.bounds.output_constraints == "soft" and self.bounds.bounded_outputs.size
        require_memory(
            mpc_bytes(plant.n, plant.nu, plant.ny, plant.delay, N, 2 if two_stage else 1),
            f"horizon N = {N} (QPs of N nu = {N * plant.nu} inputs, N n = {N * plant.n} states, "
            f"a dense Hessian of (N nu)^2 = {(N * plant.nu) ** 2} entries)",
            "Use a shorter horizon.",
        )
        self._prediction: PredictionModel | None = None
        self._check_unique_minimiser()
        w, b = self.weights, self.bounds
        if formulation == "auto":
            _, self.qp = choose_formulation(plant, N, w, b, solver)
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
        if target is not None and (target not in TARGETS or u_ref is not None):
            raise InvalidParameterError(
                f"target must be None or one of {TARGETS} (and then no u_ref), got {target!r}"
                + ("" if u_ref is None else " with a u_ref")
                + "."
            )
        self.target = target
        self.u_ref = None if u_ref is None else as_input_target(u_ref, plant.nu, N)  # a callable: checked at k = 0
        if callable(u_ref):
            self.u_ref = u_ref
        #: The time index of the next :meth:`control` call (the ``k`` of a callable ``u_ref``).
        self.k = 0
        self._targets = None if target is None else SteadyStateTarget(plant, w.Q, b.u_min, b.u_max)
        self._last_plan: MPCPlan | None = None
        self._pending: tuple | None = None  # the last step of the short path, until last_plan is read
        self._last_record: SolveRecord | None = None
        self._u_last = np.zeros(plant.nu)
        self._nu, self._remembers = plant.nu, plant.delay == 1  # (the short step's: u(k-1) kept when d = 1)
        self._zero_ref = np.zeros((N, plant.ny))
        self._zero_ref.setflags(write=False)
        self._fast_theta = FastTheta(plant, N, self._zero_ref, self.qp.theta_slices)
        plain = self.violation_qp is None and self.u_ref is None and self._targets is None
        self._lean = LinearTermStep.of(self._fast_theta, self.qp.parametric, self.solver) if plain else None

    # ------------------------------------------------------------ construction checks
    def _model(self) -> PredictionModel:
        """The CasADi prediction model, built once and only when needed (condensed QP, uniqueness check)."""
        if self._prediction is None:
            self._prediction = PredictionModel(self.plant, self.horizon)
        return self._prediction

    def _check_unique_minimiser(self) -> None:
        """Refuse a cost whose Hessian in ``U`` is singular
        (:func:`~perfect_control.mpc.uniqueness.check_unique_minimiser`)."""
        check_unique_minimiser(self.plant, self.weights, self.horizon, lambda: self._model().Gamma)

    # ------------------------------------------------------------ properties
    @property
    def preview(self) -> int:
        """The length of reference preview the controller uses, N: :func:`~perfect_control.core.simulate.simulate`
        hands it ``y_ref(k+d), ..., y_ref(k+d+N-1)``."""
        return self.horizon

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
        return self._last_record if self._pending is None else self._pending[0].record

    def reset(self, u_prev=None) -> None:
        """Forget the remembered last input (``d = 1``): set it to ``u_prev`` (default zero)."""
        self._u_last = np.zeros(self.plant.nu) if u_prev is None else np.array(self.plant.check_input(u_prev, "u_prev"))
        self.k = 0
        self.last_plan = None
        self._last_record = None

    # ------------------------------------------------------------ per step
    def _reference(self, y_ref) -> np.ndarray:
        """``None`` -> zeros; a vector -> held over the horizon; a (T, ny) preview -> first N rows, last held."""
        if y_ref is None:
            return self._zero_ref
        return as_preview(y_ref, "y_ref", self.horizon, self.plant.ny)

    def _input_target(self, r: np.ndarray, u_ref, k: int) -> np.ndarray | None:
        """The (N, nu) input target of this step: the call's ``u_ref``, the steady-state target, or the set one."""
        if u_ref is not None or callable(self.u_ref):
            return as_input_target(self.u_ref if u_ref is None else u_ref, self.plant.nu, self.horizon, k)
        if self._targets is not None:
            return self._targets.inputs(r)
        return self.u_ref

    def _step_vectors(self, theta: np.ndarray, dq: np.ndarray | None):
        """``q, l, u`` of the step (``None`` where unchanged), ``q`` shifted by the input target's ``dq``."""
        if dq is None:
            return self.qp.updates(theta)
        q, lo, hi = self.qp.vectors(theta)
        return q + dq, lo, hi

    def plan(self, x, u_past=None, y_ref=None, *, u_prev=None, u_ref=None, k=None) -> MPCPlan:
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
        u_ref:
            An input target for this call (vector or (T, nu) preview), in
            place of the controller's ``u_ref`` or steady-state target; a callable is
            evaluated at ``k, ..., k+N-1``.
        k:
            The time index of a callable ``u_ref``; default :attr:`k`, the number of
            :meth:`control` calls since construction or :meth:`reset`.

        Raises
        ------
        InfeasibleError
            Hard constraints (input, rate, or ``output_constraints="hard"``) admit no input.
        SolverError
            The solver failed or was inaccurate; ``error.record`` says how.
        """
        qp = self.qp
        fast = self._fast_theta(x, u_past, y_ref, self._u_last) if u_prev is None else None
        if fast is not None:  # plain float arrays of the exact shapes (see mpc.step_data)
            theta, r, prev = fast
        else:
            p = self.plant
            x = p.check_state(x)
            up = p.check_history(u_past)
            r = self._reference(y_ref)
            prev = previous_input(p, up, u_prev, self._u_last)
            theta = qp.theta(x, up, r, prev)
        if u_ref is None and self.u_ref is None and self._targets is None:
            U_ref = dq = None
        else:
            U_ref = self._input_target(r, u_ref, self.k if k is None else as_positive_int(k, "k", minimum=0))
            dq = None if U_ref is None else input_target_q(self.weights.R, U_ref, qp.problem.P.shape[0])
        first = None
        try:
            sol = self._hard_first(theta, dq) if self.violation_qp is not None else None
            if sol is not None:
                pass  # the hard problem was feasible: its solution is the prioritised one
            elif self.violation_qp is not None:  # prioritised soft bounds: least violation first
                self.soft_counts["two_qp"] += 1
                first = self.violation_solver.solve(*self.violation_qp.updates(theta))
                s_star = np.maximum(self.violation_qp.slacks(first.z), 0.0)
                q, lo, hi = qp.vectors(theta)  # new arrays, widened in place
                q = q if dq is None else q + dq
                qp.relaxed(
                    lo, hi, s_star * (1.0 + RELAX_RELATIVE) + (RELAX_ABSOLUTE + 10.0 * first.record.primal_residual)
                )
                sol = self.solver.solve(q=q, l=lo, u=hi)
            else:
                q, lo, hi = self._step_vectors(theta, dq)  # None for a vector that never changes: kept
                sol = self.solver.solve(q=q, l=lo, u=hi)
        except SolverError as exc:
            self._refused(exc)
        self._last_record = sol.record
        plan = self._plan_of(sol, theta, r, prev, U_ref, None if first is None else first.record)
        self.last_plan = plan
        return plan

    def _refused(self, exc: SolverError):
        """Keep the record of a refused solve and raise: an infeasibility as this MPC's ``InfeasibleError``."""
        _ = self.last_plan  # a pending step of the short path stays the last successful plan
        self._last_record = exc.record
        if not isinstance(exc, InfeasibleError):
            raise exc
        raise InfeasibleError(
            f"MPC (N = {self.horizon}, {self.qp.formulation}, solver {self.solver_name!r}): the hard constraints "
            f"admit no input sequence at this state (status {exc.status!r}). "
            + (
                "The output bounds are hard; output_constraints='soft' keeps the loop running."
                if self.bounds.output_constraints == "hard" and self.bounds.bounded_outputs.size
                else "Check that the input and rate bounds are compatible with u(k-1)."
            ),
            exc.record,
        ) from None

    def _plan_of(self, sol, theta, r, prev, U_ref=None, violation_record=None) -> MPCPlan:
        qp = self.qp
        return MPCPlan._of(
            u=qp.inputs(sol.z), record=sol.record, y_ref=r, u_prev=prev, formulation=qp.formulation,
            violation_record=violation_record, _qp=qp, _theta=theta, _z=sol.z, _weights=self.weights,
            _bounds=self.bounds, u_target=U_ref, settings=self._settings,
        )  # fmt: skip

    @property
    def last_plan(self) -> MPCPlan | None:
        """The plan of the last successful :meth:`plan` or :meth:`control` (``None`` before the first)."""
        if self._pending is not None:  # a step of the short path: its plan built now, once
            sol, theta, r, prev = self._lean.plan_data(*self._pending)
            self._pending = None
            self._last_record = sol.record
            self._last_plan = self._plan_of(sol, theta, r, prev)
        return self._last_plan

    @last_plan.setter
    def last_plan(self, plan: MPCPlan | None) -> None:
        self._last_plan, self._pending = plan, None

    def _hard_first(self, theta: np.ndarray, dq: np.ndarray | None = None):
        """Prioritised soft bounds, ``soft_stages="auto"``: solve the hard QP (the second stage with no
        widening); its solution when it is feasible (one QP), ``None`` when the solver refuses it."""
        if self.soft_stages != "auto":
            return None
        try:
            q, lo, hi = self._step_vectors(theta, dq)
            sol = self.solver.solve(q=q, l=lo, u=hi)
        except SolverError:
            return None  # infeasible (or the solver gave up on it): the least-violation stage decides
        self.soft_counts["one_qp"] += 1
        return sol

    def control(self, x, u_past=None, y_ref=None, *, u_prev=None, u_ref=None, k=None) -> np.ndarray:
        """The input ``u(k)``: the first move of :meth:`plan` (receding horizon).

        For ``d = 1`` the returned input is remembered as ``u(k-1)`` of the next call.
        """
        lean = self._lean
        if lean is not None and u_prev is None and u_ref is None and k is None:  # the short path (mpc.lean_step)
            try:
                step = lean(x, u_past, y_ref, self._u_last)
            except SolverError as exc:
                self._refused(exc)
            if step is not None:
                self._pending = step  # its plan and record are built when read
                u = step[0].z[: self._nu].copy()
                self.k += 1
                if self._remembers:
                    self._u_last = u
                return u
        u = self.plan(x, u_past, y_ref, u_prev=u_prev, u_ref=u_ref, k=k).u[0].copy()
        self.k = (self.k if k is None else k) + 1
        if self.plant.delay == 1:
            self._u_last = u
        return u

    def __copy__(self) -> MPC:
        """An independent controller: ``copy.copy`` is ``copy.deepcopy``
        (no solver, warm start or remembered input is shared)."""
        return copy.deepcopy(self)

    @cached_property
    def _settings(self) -> dict[str, Any]:
        """:meth:`settings` computed once: the settings do not change after construction, and every plan
        refers to this one dict (read it, do not modify it)."""
        return self.settings()

    def settings(self) -> dict[str, Any]:
        """Every setting in use, as plain data: horizon, weights (matrices as lists), bounds (``None`` for
        an absent side), output constraints, formulation, solver. For records and result files."""
        return {
            "horizon": self.horizon,
            **self.weights.describe(),
            **self.bounds.describe(),
            "soft_stages": self.soft_stages,
            "formulation": self.formulation,
            "solver": self.solver_name,
            "solvers": self._solvers_in_use(),
            "target": self.target,
            "u_ref": None if self.u_ref is None else describe_target(self.u_ref),
        }

    def _solvers_in_use(self) -> dict[str, str]:
        """The solver of each QP (``"auto"`` resolved): ``{"cost": ..., "least_violation": ...}``."""
        used = {"cost": self.solver.name}
        if self.violation_solver is not None:
            used["least_violation"] = self.violation_solver.name
        return used

    def __repr__(self) -> str:
        w = self.weights
        terminal = describe_weight(w.Q_N) if w.Q_N is not None else ("'lqr'" if w.P_N is not None else "Q")
        return (
            f"MPC({self.plant!r}, horizon={self.horizon}, Q={describe_weight(w.Q)}, R={describe_weight(w.R)}, "
            f"R_delta={describe_weight(w.R_delta)}, terminal_weight={terminal}, formulation={self.formulation!r}, "
            f"solver={self.solver_name!r}"
            + (f" ({', '.join(sorted(set(self._solvers_in_use().values())))})" if self.solver_name == "auto" else "")
            + ")"
        )
