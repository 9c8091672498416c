"""The agreement API: verdicts against hand-made controllers with known offsets, then OneStepQP.

Oracles: ``scipy.linalg.null_space`` / ``orth`` give ker(CB) and range(CB^T)
independently of the package's pinv; the cost identity
``J(u_law + w) - J(u_law) = ||CB w||^2`` is checked exactly.
"""

from __future__ import annotations

import csv
import dataclasses
import io

import numpy as np
import pytest
import scipy.linalg as sla
from conftest import rng_for

from perfect_control import PerfectControl, Plant, SolverError, paper_example
from perfect_control.analysis.agreement import (
    AGREES,
    DISAGREES,
    FAILED,
    NOT_MINIMUM_NORM,
    REJECTED,
    AgreementTolerance,
    Expectation,
    Refused,
    compare_at_states,
    compare_runs,
)
from perfect_control.analysis.verdicts import Check, check_table, exit_code
from perfect_control.errors import InvalidParameterError, InvalidTypeError
from perfect_control.qp.one_step import OneStepQP
from perfect_control.solvers import available_solvers
from perfect_control.solvers.contract import SolveRecord

#: Tolerances of these tests, with the reason for each.
TOL = {
    # A hand-made offset is added to the law's u in floating point: the measured parts of du
    # are the offset's to a few ulps of ||u|| (u is O(10) on the paper's examples).
    "offset": 1e-12,
    # The cost identity J(u_law + w) - J(u_law) = ||M w||^2 holds to rounding of J (a few eps J).
    "cost": 1e-10,
}

STEPS = 8


class Offset:
    """The law plus a fixed offset ``w``: a controller whose du is known exactly."""

    def __init__(self, plant, w):
        self.law = PerfectControl(plant)
        self.w = np.asarray(w, dtype=float)

    def control(self, x, u_past, y_ref):
        return self.law.control(x, u_past, y_ref) + self.w


class Noisy:
    """The law plus fresh Gaussian noise of a given size at each call (seeded)."""

    def __init__(self, plant, size, seed=0):
        self.law = PerfectControl(plant)
        self.size = size
        self.rng = np.random.default_rng(seed)

    def control(self, x, u_past, y_ref):
        u = self.law.control(x, u_past, y_ref)
        return u + self.size * self.rng.standard_normal(u.shape)


class Rejecting:
    """Answers like the law for ``good_steps`` calls, then raises SolverError with a record."""

    def __init__(self, plant, good_steps=0, status="dual infeasible"):
        self.law = PerfectControl(plant)
        self.good_steps = good_steps
        self.calls = 0
        self.record = SolveRecord("fake-solver", status, False, 7, np.nan, np.nan, np.nan, 1e-5)

    def control(self, x, u_past, y_ref):
        self.calls += 1
        if self.calls > self.good_steps:
            raise SolverError("fake-solver failed: the Hessian is not positive definite", self.record)
        return self.law.control(x, u_past, y_ref)


class Broken:
    """Raises an unexpected exception, or returns a bad vector."""

    def __init__(self, plant, kind):
        self.plant, self.kind = plant, kind

    def control(self, x, u_past, y_ref):
        if self.kind == "raise":
            raise ZeroDivisionError("a bug in the controller")
        if self.kind == "nan":
            return np.full(self.plant.nu, np.nan)
        return np.zeros(self.plant.nu + 1)


def _kernel_and_range(plant):
    M = plant.CB
    return sla.null_space(M), sla.orth(M.T)


@pytest.fixture(params=["closed-loop", "along"])
def mode(request):
    return request.param


@pytest.mark.parametrize("name", ["A", "B", "C"])
def test_offsets_with_known_parts_get_the_right_verdicts(name, mode):
    plant, x0 = paper_example(name)
    N, R = _kernel_and_range(plant)
    rng = rng_for(ord(name), 1)
    v = N @ rng.standard_normal(N.shape[1])  # in ker(CB)
    w = R @ rng.standard_normal(R.shape[1])  # in range(CB^T)
    v *= 0.5 / np.linalg.norm(v)
    w *= 1e-3 / np.linalg.norm(w)
    controllers = {
        "kernel": Offset(plant, v),
        "range": Offset(plant, w),
        "both": Offset(plant, v + w),
        "noise": Noisy(plant, 1e-10),
    }
    report = compare_runs(plant, controllers, x0, STEPS, y_ref=np.ones(plant.ny), mode=mode)
    assert report.verdicts == {"kernel": NOT_MINIMUM_NORM, "range": DISAGREES, "both": DISAGREES, "noise": AGREES}
    ker, rng_row, both = report["kernel"], report["range"], report["both"]
    scale = TOL["offset"] * max(1.0, ker.max_u_law)
    assert abs(ker.max_du - 0.5) <= scale and abs(ker.max_du_kernel - 0.5) <= scale
    assert ker.max_du_range <= scale and ker.max_dy <= scale
    assert abs(rng_row.max_du_range - 1e-3) <= scale and rng_row.max_du_kernel <= scale
    # Pythagoras on the orthogonal split
    assert abs(both.max_du_kernel - 0.5) <= scale and abs(both.max_du_range - 1e-3) <= scale
    assert abs(both.max_du - np.hypot(0.5, 1e-3)) <= scale
    # The cost identity: J(u_law + w) - J(u_law) = ||M w||^2 at every step, so also its maximum
    # (to the rounding of J, a few eps ||r||^2).
    Mw = np.linalg.norm(plant.CB @ w)
    assert abs(rng_row.cost_difference - Mw**2) <= TOL["cost"] * max(1.0, rng_row.max_r**2)
    assert abs(rng_row.max_dy - Mw) <= scale
    assert abs(ker.cost_difference) <= TOL["cost"] * max(1.0, ker.max_r**2)
    for row in report:
        assert row.steps == STEPS and row.message == "" and row.failed_step is None
        assert row.time_per_step > 0 and row.time_max >= row.time_per_step
    assert report.rank_CB == 2 and report.mode == mode
    assert np.isclose(report.sigma_r, np.linalg.svd(plant.CB, compute_uv=False)[1])


def test_paper_plants_kernel_offset_does_not_move_the_closed_loop():
    # Example C meets Theorem 2 (rank C = n): ker(CB) = ker(B), so B v = 0 and the run is the law's.
    plant, x0 = paper_example("C")
    N, _ = _kernel_and_range(plant)
    report = compare_runs(plant, {"kernel": Offset(plant, N[:, 0])}, x0, STEPS, mode="closed-loop")
    row = report["kernel"]
    assert row.verdict == NOT_MINIMUM_NORM
    assert row.run_max_dy <= TOL["offset"] * 10
    assert abs(row.run_max_du - 1.0) <= TOL["offset"] * 10


def _plant_with_B_ker_CB_outside_ker_B():
    """n = 4, nu = ny = 3, rank B = rank C = 3 but rank CB = 2: B's first column spans ker(C).

    Then a kernel offset v of CB moves the state (B v != 0, in ker C), and since
    range(C) = R^3 is larger than range(CB), the law cannot cancel its later effect.
    """
    rng = rng_for(4, 3, 3, 2)
    A = rng.standard_normal((4, 4))
    A *= 0.5 / np.abs(np.linalg.eigvals(A)).max()
    C = rng.standard_normal((3, 4))
    B = np.column_stack([sla.null_space(C)[:, 0], rng.standard_normal((4, 2))]) @ rng.standard_normal((3, 3))
    return Plant(A, B, C, delay=2, name="B ker(CB) != 0")


def test_kernel_offset_moves_the_closed_loop_when_B_ker_CB_is_not_zero():
    plant = _plant_with_B_ker_CB_outside_ker_B()
    assert np.linalg.matrix_rank(plant.B) == 3 and np.linalg.matrix_rank(plant.C) == 3
    N, _ = _kernel_and_range(plant)
    assert N.shape[1] == 1 and np.linalg.norm(plant.B @ N[:, 0]) > 0.1
    x0 = np.ones(4)
    kernel = {"kernel": Offset(plant, N[:, 0])}
    cl = compare_runs(plant, kernel, x0, STEPS, y_ref=np.ones(3), mode="closed-loop")
    along = compare_runs(plant, kernel, x0, STEPS, y_ref=np.ones(3), mode="along")
    # Each step is still a minimiser (the verdict is per step) ...
    assert cl["kernel"].verdict == NOT_MINIMUM_NORM and along["kernel"].verdict == NOT_MINIMUM_NORM
    # ... but the state it leaves behind differs, and with it the later outputs of the run.
    assert cl["kernel"].run_max_dy > 1e-3
    assert along["kernel"].run_max_dy is None


def test_cost_is_judged_on_the_scale_of_r_not_of_the_law_cost():
    # Example A meets Theorem 2, so f lies in range(C) = range(CB); with y_ref along an output
    # direction CB cannot reach, the law's cost is O(1) while ||r|| ~ 1e8. J(u) then carries rounding
    # of ~eps ||r|| sqrt(J) ~ 1e-8 in its cross term: a kernel offset must stay "not minimum-norm",
    # which judging dJ against 1e-9 J_law (instead of 1e-9 ||r||^2) would miss.
    plant, x0 = paper_example("A")
    N, _ = _kernel_and_range(plant)
    w = sla.null_space(plant.CB.T)[:, 0]  # unreachable output direction
    states = [(1e8 * x0, None, w), (-3e8 * x0, None, 2 * w)]
    # du and its range part carry rounding of a few eps ||u|| (||u|| ~ 1e9): relative tolerances.
    tol = AgreementTolerance(u_rtol=1e-13, range_rtol=1e-13, reason="u ~ 1e9: rounding of a few eps ||u||")
    row = compare_at_states(plant, {"kernel": Offset(plant, 1e7 * N[:, 0])}, states, tolerance=tol)["kernel"]
    assert 1.0 <= row.max_cost_law <= 5.0 and row.max_r > 1e8
    assert abs(row.cost_difference) > 1e-10 + 1e-9 * row.max_cost_law  # the rounding is really there
    assert row.verdict == NOT_MINIMUM_NORM


def test_tolerance_is_data_and_moves_the_verdict():
    plant, x0 = paper_example("B")
    states = [(x0, None, np.ones(3)), (2 * x0, np.ones((1, 3)), None)]
    noisy = {"noisy": Noisy(plant, 1e-6)}
    assert compare_at_states(plant, noisy, states)["noisy"].verdict == DISAGREES
    loose = AgreementTolerance(u_atol=1e-4, reason="a first-order solver at eps 1e-5")
    report = compare_at_states(plant, noisy, states, tolerance=loose)
    assert report["noisy"].verdict == AGREES and report.tolerance is loose
    assert "first-order solver" in str(report)
    # relative tolerance: scaled by max ||u_law||
    rel = AgreementTolerance(u_atol=0.0, u_rtol=1e-4)
    assert compare_at_states(plant, {"noisy": Noisy(plant, 1e-6)}, states, tolerance=rel)["noisy"].verdict == AGREES


def test_verdict_rule_at_its_boundaries():
    tol = AgreementTolerance(u_atol=1e-7, range_atol=1e-7, cost_atol=1e-10, cost_rtol=0.0)
    assert tol.verdict(1e-7, 1e-7, 0.0, 1.0, 1.0) == AGREES
    assert tol.verdict(2e-7, 1e-7, 1e-10, 1.0, 1.0) == NOT_MINIMUM_NORM
    assert tol.verdict(2e-7, 1e-7, -1e-10, 1.0, 1.0) == NOT_MINIMUM_NORM  # |dJ| is compared
    assert tol.verdict(2e-7, 1.1e-7, 0.0, 1.0, 1.0) == DISAGREES
    assert tol.verdict(2e-7, 0.0, 2e-10, 1.0, 1.0) == DISAGREES
    assert tol.verdict(float("nan"), 0.0, 0.0, 1.0, 1.0) == DISAGREES  # nan never agrees
    with pytest.raises(InvalidParameterError):
        AgreementTolerance(u_atol=-1.0)
    with pytest.raises(InvalidParameterError):
        AgreementTolerance(cost_rtol=float("nan"))


def test_rejection_keeps_solver_status_and_message_and_does_not_crash(mode):
    plant, x0 = paper_example("C")
    controllers = {"at-once": Rejecting(plant), "later": Rejecting(plant, good_steps=3), "ok": Noisy(plant, 0.0)}
    report = compare_runs(plant, controllers, x0, STEPS, mode=mode)
    first, later = report["at-once"], report["later"]
    assert first.verdict == REJECTED and later.verdict == REJECTED
    assert first.steps == 0 and first.failed_step == 0 and np.isnan(first.max_du)
    assert later.steps == 3 and later.failed_step == 3 and later.max_du <= TOL["offset"]
    for row in (first, later):
        assert row.solver == "fake-solver" and row.status == "dual infeasible"
        assert "Hessian is not positive definite" in row.message and row.message.startswith("SolverError")
        assert not row.answered
    assert report["ok"].verdict == AGREES
    text = str(report)
    assert "at-once: rejected at step 0: SolverError: fake-solver failed" in text


@pytest.mark.parametrize(
    ("kind", "error"), [("raise", "ZeroDivisionError"), ("nan", "NonFiniteError"), ("shape", "DimensionError")]
)
def test_broken_controllers_are_failed_not_crashes(kind, error, mode):
    plant, x0 = paper_example("A")
    report = compare_runs(plant, {"broken": Broken(plant, kind)}, x0, STEPS, mode=mode)
    row = report["broken"]
    assert row.verdict == FAILED and row.message.startswith(error) and row.failed_step == 0


def test_reference_by_name_or_object():
    plant, x0 = paper_example("C")
    N, _ = _kernel_and_range(plant)
    a, b = Offset(plant, N[:, 0]), Offset(plant, N[:, 0] + 1e-12)
    report = compare_runs(plant, {"a": a, "b": b}, x0, STEPS, reference="a")
    assert report.reference == "a" and [r.controller for r in report] == ["b"]
    assert report["b"].verdict == AGREES
    report = compare_runs(plant, {"b": b}, x0, STEPS, reference=a)
    assert report.reference == "Offset" and report["b"].verdict == AGREES
    # the law as an explicit object is named "law"
    assert compare_runs(plant, {"b": b}, x0, STEPS, reference=PerfectControl(plant)).reference == "law"


def test_a_reference_that_fails_is_an_error():
    plant, x0 = paper_example("A")
    with pytest.raises(SolverError, match="reference 'bad'"):
        compare_runs(plant, {"bad": Rejecting(plant), "ok": Noisy(plant, 0)}, x0, STEPS, reference="bad")
    with pytest.raises(SolverError, match="reference"):
        compare_at_states(plant, {"ok": Noisy(plant, 0)}, [x0], reference=Rejecting(plant))


def test_states_forms_and_bad_input():
    plant, x0 = paper_example("B")
    ok = {"ok": Noisy(plant, 0.0)}
    report = compare_at_states(plant, ok, [x0, (x0,), (x0, np.zeros((1, 3))), (x0, None, np.ones(3))])
    assert report.steps == 4 and report["ok"].steps == 4 and report.mode == "states"
    assert compare_at_states(plant, ok, np.array([x0, -x0])).steps == 2  # rows of an array are states
    with pytest.raises(InvalidParameterError):
        compare_at_states(plant, {}, [x0])
    with pytest.raises(InvalidParameterError):
        compare_at_states(plant, ok, [])
    with pytest.raises(InvalidParameterError):
        compare_at_states(plant, ok, [(x0, None, None, None)])
    with pytest.raises(InvalidTypeError):
        compare_at_states(plant, {"x": object()}, [x0])
    with pytest.raises(InvalidTypeError):
        compare_at_states("plant", ok, [x0])
    with pytest.raises(InvalidParameterError, match="reference 'nope'"):
        compare_at_states(plant, ok, [x0], reference="nope")
    with pytest.raises(InvalidTypeError):
        compare_at_states(plant, ok, [x0], tolerance=1e-7)
    with pytest.raises(InvalidParameterError):
        compare_runs(plant, ok, x0, 3, mode="sideways")
    with pytest.raises(InvalidParameterError):
        compare_runs(plant, ok, x0, 0)
    with pytest.raises(ValueError):  # the family's DimensionError is also a ValueError
        compare_at_states(plant, ok, [np.ones(3)])


def test_report_prints_and_saves(tmp_path):
    plant, x0 = paper_example("C")
    N, _ = _kernel_and_range(plant)
    controllers = {"kernel": Offset(plant, N[:, 0]), "rejecting": Rejecting(plant, good_steps=2)}
    report = compare_runs(plant, controllers, x0, STEPS, y_ref=np.ones(3))
    text = str(report)
    assert "paper-c" in text and "not minimum-norm" in text and "rejected" in text and "run max|dy|" in text
    md = report.to_markdown()
    first = next(block for block in md.split("\n\n") if block.startswith("|"))  # the agreement table
    table = [line for line in first.splitlines() if line.startswith("|")]
    assert len(table) == 2 + len(report) and table[1].startswith("|---")
    assert "max\\|du\\|" in table[0]  # pipes inside cells are escaped
    path = report.to_csv(tmp_path / "sub" / "agreement.csv")
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["controller"] for r in rows] == ["kernel", "rejecting"]
    assert rows[0]["plant"] == "paper-c" and rows[0]["mode"] == "closed-loop"
    assert float(rows[0]["max_du"]) == report["kernel"].max_du  # full precision
    assert rows[1]["failed_step"] == "2" and rows[0]["failed_step"] == ""
    with pytest.raises(KeyError, match="no controller named"):
        report["missing"]
    with pytest.raises(dataclasses.FrozenInstanceError):
        report.rows = ()
    with pytest.raises(dataclasses.FrozenInstanceError):
        report["kernel"].verdict = AGREES


def test_expectation_judges_rows():
    plant, x0 = paper_example("C")
    N, _ = _kernel_and_range(plant)
    report = compare_runs(
        plant,
        {"kernel": Offset(plant, N[:, 0]), "exact": Noisy(plant, 0.0), "rej": Rejecting(plant)},
        x0,
        STEPS,
    )
    equal = Expectation("= law", frozenset({AGREES}))
    equal_or_rejected = Expectation("= law or rejected", frozenset({AGREES}), rejected_ok=True)
    same_cost = Expectation("same cost", frozenset({AGREES, NOT_MINIMUM_NORM}))
    bounded = Expectation("within bound", frozenset({AGREES, DISAGREES}), max_du=0.5)
    assert [equal.judge(report[n]) for n in ("exact", "kernel", "rej")] == ["pass", "fail", "fail"]
    assert equal_or_rejected.judge(report["rej"]) == "rejected"
    assert same_cost.judge(report["kernel"]) == "pass"
    assert bounded.judge(report["exact"]) == "pass"
    assert bounded.judge(report["kernel"]) == "fail"  # verdict not accepted
    assert Expectation("", frozenset({NOT_MINIMUM_NORM}), max_du=0.5).judge(report["kernel"]) == "fail"  # |du| = 1
    with pytest.raises(InvalidParameterError):
        Expectation("x", frozenset({"fine"}))


def test_refused_stands_in_for_a_controller_that_could_not_be_built():
    plant, x0 = paper_example("B")
    controllers = {
        "refused": Refused(SolverError("osqp: the problem is non-convex at set-up", None)),
        "broken": Refused(ZeroDivisionError("a bug in a constructor")),
    }
    report = compare_runs(plant, controllers, x0, STEPS)
    assert report["refused"].verdict == REJECTED and report["refused"].failed_step == 0
    assert report["broken"].verdict == FAILED and "ZeroDivisionError" in report["broken"].message


def test_checks_of_comparison_programs_give_their_table_and_exit_code():
    checks = [Check("A", "law settles at d", "1", "1", True), Check("B", "J(50) = J(20)", "<= 1e-6", "3e-3", False)]
    heads, rows = check_table(checks, subject="plant")
    assert heads == ["plant", "check", "expected", "got", "outcome"]
    assert [r[-1] for r in rows] == ["pass", "FAIL"]
    stream = io.StringIO()
    assert exit_code(checks, stream) == 1 and "B: J(50) = J(20): expected <= 1e-6, got 3e-3" in stream.getvalue()
    assert exit_code(checks[:1], stream) == 0


# --------------------------------------------------------------------------- with OneStepQP
@pytest.mark.parametrize("y_ref", [None, "ones"])
@pytest.mark.parametrize("name", ["A", "B", "C"])
def test_min_norm_osqp_agrees_over_closed_loop_runs(name, y_ref):
    plant, x0 = paper_example(name)
    ref = None if y_ref is None else np.ones(plant.ny)
    report = compare_runs(plant, {"qp": OneStepQP(plant, "min-norm", "osqp")}, x0, STEPS, y_ref=ref)
    row = report["qp"]
    assert row.verdict == AGREES  # default tolerance: ||u_qp - u_law|| <= 1e-7
    assert row.max_du <= 1e-7 and row.run_max_dy <= 1e-7
    assert row.solver == "osqp" and row.status.startswith("solved") and row.iterations is not None


def test_mpc_rows_report_the_solver_status_from_last_record():
    from perfect_control.mpc.controller import MPC

    plant, x0 = paper_example("C")
    report = compare_runs(plant, {"mpc": MPC(plant, 5, R=1e-3, R_delta=0.0)}, x0, STEPS, y_ref=np.ones(3))
    row = report["mpc"]
    assert row.answered and row.verdict in (AGREES, NOT_MINIMUM_NORM, DISAGREES)
    # the default solver="auto" gives this condensed QP to DAQP, whose status the row carries
    assert row.solver == "daqp" and row.status == "optimal" and row.iterations is not None


@pytest.mark.parametrize("y_ref", [None, "ones"])
def test_least_squares_on_example_c_is_not_minimum_norm_not_failed(y_ref):
    plant, x0 = paper_example("C")
    ref = None if y_ref is None else np.ones(plant.ny)
    report = compare_runs(plant, {"ls": OneStepQP(plant, "least-squares", "osqp")}, x0, STEPS, y_ref=ref)
    row = report["ls"]
    assert row.verdict == NOT_MINIMUM_NORM
    assert row.max_du_kernel > 1e-3  # a real offset in ker(CB) (about 0.06 on example C) ...
    assert row.max_du_range <= 1e-7 and row.max_dy <= 1e-7  # ... with the same y(k+d), the same cost
    assert abs(row.cost_difference) <= TOL["cost"] * max(1.0, row.max_r**2)


def test_a_solver_that_rejects_the_problem_is_reported_by_name_with_its_error():
    # CasADi's built-in qrqp cannot factorise the KKT system of dependent equality rows.
    plant, x0 = paper_example("C")
    controllers = {
        "normal-equations/qrqp": OneStepQP(plant, "normal-equations", "casadi:qrqp"),
        "min-norm/qrqp": OneStepQP(plant, "min-norm", "casadi:qrqp"),  # independent rows: accepted
    }
    report = compare_runs(plant, controllers, x0, STEPS, y_ref=np.ones(3))
    rej = report["normal-equations/qrqp"]
    assert rej.verdict == REJECTED and rej.failed_step == 0
    assert rej.solver == "casadi:qrqp" and rej.status
    assert rej.message.startswith("SolverError") and "casadi:qrqp" in rej.message
    assert report["min-norm/qrqp"].verdict == AGREES
    assert "normal-equations/qrqp: rejected at step 0" in str(report)


def test_quadprog_refuses_the_singular_least_squares_hessian():
    if "qpsolvers:quadprog" not in available_solvers():
        pytest.skip("quadprog is not installed (it is in the test extra)")
    plant, x0 = paper_example("C")
    report = compare_runs(plant, {"ls": OneStepQP(plant, "least-squares", "qpsolvers:quadprog")}, x0, STEPS)
    row = report["ls"]
    assert row.verdict == REJECTED and row.solver == "qpsolvers:quadprog"
    assert "positive definite" in row.status and "positive definite" in row.message
