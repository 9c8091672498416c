"""Do the one-step QP and the closed-form perfect control law agree, and where not, why?

Every formulation of the one-step QP of eq. (12) (``OneStepQP``) is run with
every solver installed here, in closed loop, on the paper's three examples, a
seeded family of random rank-deficient plants and one near-rank-deficient
plant, with a zero and a time-varying reference. Each run is compared with the
law ``u = (CB)^+ [y_ref(k+d) - f(k)]`` by
:func:`perfect_control.analysis.agreement.compare_runs` (the law is asked at the QP's own
states, so each verdict is a per-step statement; the deviation of the whole run
is reported beside it).

What is expected of each formulation is data (:data:`EXPECTED`, :data:`STRICT`),
with the reason:

- ``min-norm``: equal to the law (``||u - u_law|| <= tolerance``);
- ``normal-equations``: equal to the law in exact arithmetic (its rows are
  dependent, and ``M'M`` squares the conditioning): "agrees", or
  "formulation loses accuracy" where its own error bound exceeds the
  tolerance (the near-rank-deficient plant);
- ``least-squares``: the same cost (``du`` in ``ker(CB)``: "not minimum-norm"),
  or equal to the law by chance (its Hessian is singular);
- ``tikhonov``: within the bias bound ``eps ||r|| / sigma_r^3`` plus the
  solver's tolerance;

and any of them may be rejected by a solver (``SolverError``), except min-norm
with OSQP. A row outside its expectation is "accuracy" when :func:`explain`
shows the solver's accuracy on the problem it was given accounts for it, and
"FAIL" otherwise.

Then the Tikhonov curve: at one state of example C, the error against eps for
every solver, beside the bound and the exact bias, showing where solver
accuracy takes over from the bias.

Writes to ``--out`` (default ``comparison-output/``): ``qp_vs_analytic.csv``
and ``.md`` (all tables), ``tikhonov_curve.csv`` and ``.png``. Exit code 0 when
no row FAILs, 1 on an unexpected disagreement or rejection, 2 on bad input.

Run: ``python comparisons/qp_vs_analytic.py [--quick] [--out DIR] [--solvers osqp,qpsolvers:daqp]``.
"""

from __future__ import annotations

import argparse
import sys
import textwrap
from collections.abc import Sequence
from dataclasses import astuple, dataclass, fields
from pathlib import Path

import numpy as np

from perfect_control import PerfectControl, Plant, paper_example, rank_factorization
from perfect_control.analysis.agreement import (
    AGREES,
    DISAGREES,
    FORMULATION_LOSES_ACCURACY,
    NOT_MINIMUM_NORM,
    AgreementRow,
    AgreementTolerance,
    Expectation,
    Refused,
    compare_runs,
)
from perfect_control.core.random_plants import random_plant, theorem_plant
from perfect_control.errors import PerfectControlError, SolverError
from perfect_control.io.atomic import atomic_write
from perfect_control.io.plant_files import load_plant
from perfect_control.plotting import save_figure
from perfect_control.qp.one_step import OneStepQP
from perfect_control.qp.one_step_problem import DEFAULT_TIKHONOV_EPS
from perfect_control.solvers import available_solvers, expected_accuracy, primal_tolerance
from perfect_control.tables import format_number, format_seconds, format_table, markdown_table, write_csv

SEED = 2020
STEPS, QUICK_STEPS = 20, 8
FORMULATIONS = ("min-norm", "normal-equations", "least-squares", "tikhonov")

#: The random family: (n, nu, ny, d, rank_B, rank_C), each with rank CB < min(nu, ny).
#: Shapes nu < ny, nu = ny and nu > ny, delays 1..5; deficiency in B, in C, or (theorem
#: plants: rank B = rank C = n < min(nu, ny)) in the shape itself. The first three are the quick set.
RANDOM_SHAPES: tuple[tuple[int, int, int, int, int | None, int | None], ...] = (
    (4, 2, 3, 1, 1, None),  # nu < ny, rank B = 1 -> rank CB = 1 < 2
    (3, 3, 3, 2, None, 2),  # nu = ny, rank C = 2 -> rank CB = 2 < 3
    (5, 4, 3, 3, 2, None),  # nu > ny, rank B = 2 -> rank CB = 2 < 3
    (6, 3, 5, 4, 2, None),  # nu < ny, d = 4
    (4, 5, 2, 5, None, 1),  # nu > ny, d = 5, rank C = 1 -> rank CB = 1 < 2
    (2, 4, 4, 5, None, None),  # theorem plant: rank B = rank C = n = 2 < 4, d = 5
)
QUICK_SHAPES = 3


def solver_tolerance(solver: str) -> AgreementTolerance:
    """The accuracy asked of ``solver``: the package's table ``solvers.expected_accuracy`` (with its reason).

    That table bounds ``|u - u_law|`` relative to ``max(1, |u_law|)``, so the
    same value is used as absolute and relative tolerance, for ``du`` and for
    its part in ``range(CB^T)`` (a least-squares minimiser found to the same accuracy).
    """
    acc = expected_accuracy(solver)
    return AgreementTolerance(
        u_atol=acc.value, u_rtol=acc.value, range_atol=acc.value, range_rtol=acc.value, reason=acc.reason
    )


#: What each formulation is expected to give, and why. Rejections are accepted everywhere but in
#: STRICT: agreement is asked of every solver that accepts the problem, so a solver may refuse any
#: formulation, as long as it says so (SolverError) and is listed.
EXPECTED: dict[str, Expectation] = {
    "min-norm": Expectation(
        "= law",
        frozenset({AGREES}),
        rejected_ok=True,
        reason="min ||u||^2 s.t. G u = F^+ r has independent rows and the unique solution M^+ r",
    ),
    "normal-equations": Expectation(
        "= law, unless its bound says not",
        frozenset({AGREES, FORMULATION_LOSES_ACCURACY}),
        rejected_ok=True,
        reason="M'M u = M'r has the same unique minimum-norm solution in exact arithmetic, but rank M < nu "
        "dependent rows and cond(M)^2: where the formulation's own error bound exceeds the tolerance the answer "
        "is not called the law's",
    ),
    "least-squares": Expectation(
        "same cost, du in ker(CB)",
        frozenset({AGREES, NOT_MINIMUM_NORM, FORMULATION_LOSES_ACCURACY}),
        rejected_ok=True,
        reason="a singular Hessian M'M: any minimiser (same y(k+d)), not the minimum-norm one in general",
    ),
    "tikhonov": Expectation(
        "|du| <= eps |r|/sigma_r^3",
        frozenset({AGREES, DISAGREES, FORMULATION_LOSES_ACCURACY}),
        rejected_ok=True,
        reason="(M'M + eps I)^-1 M'r is off M^+ r by at most eps ||r|| / sigma_r^3",
    ),
}
#: (formulation, solver) pairs that must agree, never be rejected, with the reason.
STRICT: dict[tuple[str, str], str] = {
    ("min-norm", "osqp"): "min-norm with OSQP matches the law over whole closed-loop runs",
}

#: Tikhonov curve: the weights tried.
TIKHONOV_EPS = tuple(10.0**e for e in range(0, -15, -1))
QUICK_TIKHONOV_EPS = tuple(10.0**e for e in range(0, -15, -2))


# --------------------------------------------------------------------------- cases
@dataclass(frozen=True)
class Case:
    """One closed-loop run to compare: a plant, its start, a reference."""

    plant: Plant
    x0: np.ndarray
    u_history: np.ndarray | None
    reference: str  # "zero" or "varying"

    def y_ref(self):
        """``None`` (zero) or ``k -> 1 + 0.5 sin(0.7 k + i)`` on output i: never settles, so no step is trivial."""
        if self.reference == "zero":
            return None
        phases = np.arange(self.plant.ny)
        return lambda k: 1.0 + 0.5 * np.sin(0.7 * k + phases)


def _law_is_stable(plant: Plant) -> bool:
    return bool(np.abs(PerfectControl(plant).closed_loop_poles()).max() < 0.999)


def _first_stable(make, key) -> tuple[Plant, np.random.Generator]:
    """The first seed (in order) whose plant has a stable closed loop under the law."""
    for attempt in range(100):
        rng = np.random.default_rng([SEED, *key, attempt])
        plant = make(rng)
        if _law_is_stable(plant):
            return plant, rng
    raise RuntimeError(f"no stable closed loop found for {key}")  # pragma: no cover - these seeds work


def random_family(quick: bool) -> list[tuple[Plant, np.ndarray, np.ndarray]]:
    """The seeded random plants with their ``x0`` and input history.

    Seeds are tried in order until the law's closed loop is stable, so that
    an absolute tolerance means the same at every step of the run (the
    per-step comparison itself does not need it).
    """
    out = []
    shapes = RANDOM_SHAPES[:QUICK_SHAPES] if quick else RANDOM_SHAPES
    for i, (n, nu, ny, d, rank_B, rank_C) in enumerate(shapes):

        def make(rng, n=n, nu=nu, ny=ny, d=d, rank_B=rank_B, rank_C=rank_C):
            if rank_B is None and rank_C is None:
                return theorem_plant(rng, n, nu, ny, d)
            return random_plant(rng, n, nu, ny, d, rank_B=rank_B, rank_C=rank_C, spectral_radius=0.8)

        plant, rng = _first_stable(make, (i,))
        plant = Plant(plant.A, plant.B, plant.C, plant.delay, name=f"rand{i + 1} {nu}x{ny} d={d}")
        out.append((plant, rng.standard_normal(n), rng.standard_normal((d - 1, nu))))
    return out


#: Singular values of CB of the near-rank-deficient plant: numerically full rank (the rule's
#: threshold is ~1e-15), but a QP that squares M (normal equations, least squares, Tikhonov)
#: sees sigma_min^2 = 1e-8 against sigma_max^2 = 1.
NEAR_SINGULAR_VALUES = (1.0, 0.5, 1e-4)


def near_rank_deficient() -> tuple[Plant, np.ndarray, np.ndarray]:
    """n = nu = ny = 3, d = 2, CB = U diag(NEAR_SINGULAR_VALUES) V' exactly (up to rounding)."""

    def make(rng):
        U, _ = np.linalg.qr(rng.standard_normal((3, 3)))
        V, _ = np.linalg.qr(rng.standard_normal((3, 3)))
        C = rng.standard_normal((3, 3)) + 2 * np.eye(3)
        B = np.linalg.solve(C, U @ np.diag(NEAR_SINGULAR_VALUES) @ V.T)
        A = rng.standard_normal((3, 3))
        A *= 0.8 / np.abs(np.linalg.eigvals(A)).max()
        return Plant(A, B, C, delay=2, name="near-rd 3x3 d=2")

    plant, rng = _first_stable(make, (99,))
    return plant, rng.standard_normal(3), rng.standard_normal((1, 3))


def cases(quick: bool, plant_file: str | None = None) -> list[Case]:
    """Paper examples, the random family and the near-rank-deficient plant; zero and varying reference each.

    With ``plant_file`` (a plant file or built-in name, see ``load_plant``): that plant alone, from its x0.
    """
    if plant_file is not None:
        spec = load_plant(plant_file)
        return [Case(spec.plant, spec.x0, None, ref) for ref in ("zero", "varying")]
    plants = [(*paper_example(name), None) for name in ("A", "B", "C")] + random_family(quick)
    plants.append(near_rank_deficient())
    return [Case(p, x0, h, ref) for p, x0, h in plants for ref in ("zero", "varying")]


# --------------------------------------------------------------------------- the main table
def _controller(plant: Plant, formulation: str, solver: str):
    """The QP controller, or a :class:`~perfect_control.analysis.agreement.Refused` stand-in when its set-up raised.

    So the agreement report files a solver that refuses the problem at set-up
    (SolverError: "rejected") the same way as one that refuses it at the first solve.
    """
    try:
        return OneStepQP(plant, formulation=formulation, solver=solver)
    except Exception as exc:  # noqa: BLE001 - reported as rejected (SolverError) or failed
        if isinstance(exc, SolverError):
            return Refused(type(exc)(f"at set-up: {exc}", getattr(exc, "record", None)))
        return Refused(exc)


class ExactTikhonov:
    """The Tikhonov solution ``(M'M + eps I)^-1 M' r`` of the rank-r matrix ``M``, from its SVD.

    ``u = V_r diag(s / (s^2 + eps)) U_r' r``: the object the bias bound is about
    (rounding-level singular values of the stored CB left out by the package's rank
    rule), computed without the squared condition number of ``M'M``.
    """

    def __init__(self, plant: Plant, eps: float) -> None:
        self.plant = plant
        F, G = rank_factorization(plant.CB)
        U, s, Vt = np.linalg.svd(F @ G, full_matrices=False)
        r = G.shape[0]
        self._gain = Vt[:r].T @ np.diag(s[:r] / (s[:r] ** 2 + eps)) @ U[:, :r].T

    def control(self, x, u_past, y_ref):
        y = np.zeros(self.plant.ny) if y_ref is None else y_ref
        return self._gain @ (y - self.plant.free_response(x, u_past))


@dataclass(frozen=True)
class ComparisonRow:
    """One line of the main table: a plant run, a formulation, a solver, and the judgement.

    ``outcome`` is ``"pass"``; ``"rejected"`` (the solver refused, accepted for this
    pair); ``"accuracy"`` (outside the expectation, but accounted for by the
    solver's accuracy on the problem it was given: ``explanation`` says how, see
    :func:`explain`); or ``"FAIL"``.
    ``solver_error`` is that own error where it was measured (Tikhonov: against
    :class:`ExactTikhonov`; least squares: the distance to the set of minimisers).
    """

    plant: str
    reference: str
    formulation: str
    solver: str
    expected: str
    got: str
    tolerance: float
    outcome: str
    solver_error: float | None
    explanation: str
    row: AgreementRow


def _got(row: AgreementRow) -> str:
    if not row.answered:
        return f"{row.verdict}: {row.status}" if row.status else row.verdict
    return f"{row.verdict}, |du| {row.max_du:.1e}"


@dataclass(frozen=True)
class Measured:
    """One formulation x solver on one run, as measured: what :func:`judge` and :func:`explain` work from.

    ``sigma = (sigma_max, sigma_r)`` of ``CB``; ``own_error`` is the solver's
    own error where it was measured (Tikhonov: ``max ||u - u_eps||`` against
    :class:`ExactTikhonov`; least squares: the part of ``du`` in ``range(CB^T)``,
    the distance to the set of minimisers), else ``None``.
    """

    formulation: str
    solver: str
    row: AgreementRow
    tolerance: AgreementTolerance
    sigma: tuple[float, float]
    own_error: float | None


def explain(m: Measured, bound: float | None) -> str | None:
    """Why an answered row missed its expectation, when the solver's accuracy on its problem accounts for it.

    ``bound`` is the ``max_du`` the row was held to (Tikhonov). Three
    explanations, each a forward-error statement about the problem the solver was given:

    - tikhonov: ``|du| <= bound + ||u - u_eps||`` (triangle inequality through
      the exact Tikhonov solution): the excess is the solver's own error;
    - least-squares, off the minimisers: the cost equals the law's to the
      solver's accuracy on the objective scale ``max(1, max ||r||^2)`` -- with
      a singular Hessian a solver promises the objective, not ``u``;
    - normal-equations: ``|du| <= primal_tol max(1, sigma_max max||r||) / sigma_r^2``:
      the rows ``M'M u = M'r`` are accepted to the adapter's primal tolerance,
      and ``M'M`` amplifies that by ``1 / sigma_r^2`` on ``range(M')``.

    Returns ``None`` when nothing explains the miss (a real disagreement).
    """
    row, tol, own_error = m.row, m.tolerance, m.own_error
    sigma_max, sigma_r = m.sigma
    if m.formulation == "tikhonov" and own_error is not None and bound is not None and row.max_du <= bound + own_error:
        return f"solver's own Tikhonov error {own_error:.1e} > bias bound {bound:.1e}"
    if m.formulation == "least-squares" and row.verdict == DISAGREES:
        if abs(row.cost_difference) <= tol.u_atol * max(1.0, row.max_r**2):
            dj, rng = row.cost_difference, row.max_du_range
            return f"a minimiser to the objective accuracy (dJ = {dj:.1e}), du_range {rng:.1e}"
    if m.formulation == "normal-equations" and row.verdict == DISAGREES:
        amplified = primal_tolerance(m.solver).value * max(1.0, sigma_max * row.max_r) / sigma_r**2
        if row.max_du <= tol.u_threshold(row.max_u_law) + amplified:
            return f"rows M'M u = M'r met to the primal tolerance, amplified by 1/sigma_r^2 to {amplified:.1e}"
    return None


def judge(m: Measured) -> tuple[Expectation, str, str]:
    """The expectation for a row, its outcome and the explanation of an "accuracy" outcome.

    Tikhonov is held to ``eps max||r|| / sigma_r^3`` plus the solver's
    tolerance. A miss that :func:`explain` accounts for is ``"accuracy"``;
    pairs in :data:`STRICT` get no explanation and may not be rejected.
    """
    row, tol = m.row, m.tolerance
    exp = EXPECTED[m.formulation]
    strict = (m.formulation, m.solver) in STRICT
    if strict:
        exp = Expectation(exp.label, exp.verdicts, False, exp.max_du, STRICT[(m.formulation, m.solver)])
    if m.formulation == "tikhonov" and row.answered:
        bound = DEFAULT_TIKHONOV_EPS * row.max_r / m.sigma[1] ** 3 + tol.u_threshold(row.max_u_law)
        exp = Expectation(exp.label, exp.verdicts, exp.rejected_ok, bound, exp.reason)
    outcome = exp.judge(row)
    why = ""
    if outcome == "fail" and not strict and row.answered:
        why = explain(m, exp.max_du) or ""
        outcome = "accuracy" if why else outcome
    return exp, {"fail": "FAIL"}.get(outcome, outcome), why


def run_table(case_list: Sequence[Case], solvers: Sequence[str], steps: int) -> list[ComparisonRow]:
    """Compare every formulation x solver with the law on every case (closed loop)."""
    out = []
    for case in case_list:
        plant = case.plant
        run = dict(y_ref=case.y_ref(), u_history=case.u_history)
        exact = ExactTikhonov(plant, DEFAULT_TIKHONOV_EPS)
        diagnosis = plant.diagnose()
        sigma = (float(diagnosis.singular_values_CB[0]), float(diagnosis.singular_values_CB[diagnosis.rank_CB - 1]))
        for solver in solvers:
            tol = solver_tolerance(solver)
            controllers = {f: _controller(plant, f, solver) for f in FORMULATIONS}
            report = compare_runs(plant, controllers, case.x0, steps, tolerance=tol, **run)
            # The Tikhonov QP once more, against its exact solution: the solver's own error.
            own = compare_runs(
                plant, {"t": _controller(plant, "tikhonov", solver)}, case.x0, steps, reference=exact, **run
            )["t"]
            for f in FORMULATIONS:
                row = report[f]
                own_error = {"tikhonov": own.max_du if own.answered else None, "least-squares": row.max_du_range}
                exp, outcome, why = judge(Measured(f, solver, row, tol, sigma, own_error.get(f)))
                out.append(
                    ComparisonRow(
                        plant=plant.name,
                        reference=case.reference,
                        formulation=f,
                        solver=solver,
                        expected=exp.label + (", or rejected" if exp.rejected_ok else ""),
                        got=_got(row),
                        tolerance=exp.max_du if exp.max_du is not None else tol.u_threshold(row.max_u_law),
                        outcome=outcome,
                        solver_error=own_error.get(f),
                        explanation=why,
                        row=row,
                    )
                )
    return out


_MAIN_COLUMNS = ("plant", "y_ref", "formulation", "solver", "expected", "got", "tolerance", "outcome", "time/step")
OUTCOMES = ("pass", "rejected", "accuracy", "FAIL")


def _main_cells(r: ComparisonRow) -> list[str]:
    return [
        r.plant,
        r.reference,
        r.formulation,
        r.solver,
        r.expected,
        r.got,
        format_number(r.tolerance, ".1e"),
        r.outcome,
    ] + [format_seconds(r.row.time_per_step)]


def _by_pair(rows: Sequence[ComparisonRow], keep) -> list[tuple[tuple[str, str], list[ComparisonRow]]]:
    """The rows for which ``keep(row)`` holds, grouped by (solver, formulation), in sorted order."""
    groups: dict[tuple[str, str], list[ComparisonRow]] = {}
    for r in rows:
        if keep(r):
            groups.setdefault((r.solver, r.formulation), []).append(r)
    return sorted(groups.items())


def rejection_summary(rows: Sequence[ComparisonRow]) -> list[str]:
    """Which solver rejected which formulation, on how many runs, and why (first message seen)."""
    lines = []
    for (solver, formulation), rs in _by_pair(rows, lambda r: not r.row.answered):
        total = sum(1 for r in rows if r.solver == solver and r.formulation == formulation)
        first = rs[0].row
        message = " ".join(first.message.split())
        if len(message) > 200:
            message = message[:197] + "..."
        plants = sorted({r.plant for r in rs})
        lines.append(
            f"{solver} / {formulation}: {first.verdict} on {len(rs)} of {total} runs "
            f"({', '.join(plants)}); status {first.status!r}; {message}"
        )
    return lines


def accuracy_summary(rows: Sequence[ComparisonRow]) -> list[str]:
    """Per solver and formulation: the runs outside the expectation that accuracy explains, and how."""
    lines = []
    for (solver, formulation), rs in _by_pair(rows, lambda r: r.outcome in ("accuracy", "FAIL") and r.row.answered):
        worst = max(rs, key=lambda r: r.row.max_du / max(r.tolerance, 1e-300))
        plants = sorted({r.plant for r in rs})
        fails = sum(r.outcome == "FAIL" for r in rs)
        lines.append(
            f"{solver} / {formulation}: {len(rs)} run(s) ({', '.join(plants)})"
            + (f", {fails} UNEXPLAINED" if fails else "")
            + f"; worst |du| {worst.row.max_du:.1e} vs {worst.tolerance:.1e} on {worst.plant} ({worst.reference})"
            + (f": {worst.explanation}" if worst.explanation else "")
        )
    return lines


#: A run whose outputs leave the law's run by more than this is listed as drifting (outputs are O(1-10)).
DRIFT = 1e-6


def drift_summary(rows: Sequence[ComparisonRow]) -> list[str]:
    """Runs whose closed loop left the law's: ``run max ||y - y_law|| > DRIFT`` (not judged; see README).

    Tikhonov is left out: its bias lies in ``range(CB^T)``, so its outputs differ from the law's by design.
    """

    def drifts(r: ComparisonRow) -> bool:
        dy = r.row.run_max_dy
        return r.formulation != "tikhonov" and dy is not None and bool(np.isfinite(dy)) and dy > DRIFT

    lines = []
    for (solver, formulation), rs in _by_pair(rows, drifts):
        worst = max(rs, key=lambda r: r.row.run_max_dy)
        plants = sorted({r.plant for r in rs})
        lines.append(
            f"{solver} / {formulation}: {len(rs)} run(s) ({', '.join(plants)}); worst run max|y - y_law| "
            f"{worst.row.run_max_dy:.1e}, max|u - u_law| {worst.row.run_max_du:.1e} "
            f"on {worst.plant} ({worst.reference}), verdict per step: {worst.row.verdict}"
        )
    return lines


def pivot(rows: Sequence[ComparisonRow]) -> tuple[list[str], list[list[str]]]:
    """Per solver x formulation: outcome counts, largest errors over the answered runs, median time."""
    heads = ["solver", "formulation", "runs", *OUTCOMES, "max|du|", "range part", "max|dy|", "time/step"]
    body = []
    for s in dict.fromkeys(r.solver for r in rows):
        for f in FORMULATIONS:
            rs = [r for r in rows if r.solver == s and r.formulation == f]
            ok = [r.row for r in rs if r.row.answered]

            def biggest(name, ok=ok):
                return format_number(max(getattr(x, name) for x in ok), ".1e") if ok else "-"

            counts = [str(sum(r.outcome == o for r in rs)) for o in OUTCOMES]
            t = float(np.median([x.time_per_step for x in ok])) if ok else float("nan")
            body.append(
                [
                    s,
                    f,
                    str(len(rs)),
                    *counts,
                    biggest("max_du"),
                    biggest("max_du_range"),
                    biggest("max_dy"),
                    format_seconds(t),
                ]
            )
    return heads, body


def write_main_csv(rows: Sequence[ComparisonRow], path: Path) -> Path:
    """Every field of every row, the agreement measurements included, at full precision."""
    agreement_fields = [f.name for f in fields(AgreementRow)]
    heads = ["plant", "y_ref", "formulation", "solver", "expected", "got", "tolerance", "outcome", "solver_error"]
    heads += ["explanation", *agreement_fields]
    body = [
        [r.plant, r.reference, r.formulation, r.solver, r.expected, r.got, r.tolerance, r.outcome]
        + [r.solver_error, r.explanation, *astuple(r.row)]
        for r in rows
    ]
    return write_csv(path, heads, body)


# --------------------------------------------------------------------------- the Tikhonov curve
@dataclass(frozen=True)
class TikhonovPoint:
    """One solver at one eps, at one state.

    ``error = ||u - u_law||`` (what the bound is about), ``solver_error =
    ||u - u_eps||`` with ``u_eps`` the exact Tikhonov solution
    (:class:`ExactTikhonov`), ``bias = ||u_eps - u_law||``. ``status`` is
    "within bound" (``error <= bound + 1e-12 max(1, ||u_law||)``), "accuracy"
    (the solver's own error is larger than the bias: its accuracy has taken
    over), or "rejected: <status>".
    """

    eps: float
    solver: str
    bound: float
    bias: float
    error: float
    solver_error: float
    status: str


def tikhonov_curve(plant: Plant, x0, y_ref, solvers: Sequence[str], eps_values: Sequence[float]) -> list[TikhonovPoint]:
    """The Tikhonov error against eps at one state, per solver, beside the bound and the exact bias."""
    law = PerfectControl(plant)
    u_law = law.control(x0, None, y_ref)
    r = y_ref - plant.free_response(x0)
    diagnosis = plant.diagnose()
    sigma_r = diagnosis.singular_values_CB[diagnosis.rank_CB - 1]
    floor = 1e-12 * max(1.0, float(np.linalg.norm(u_law)))
    points = []
    for eps in eps_values:
        u_eps = ExactTikhonov(plant, eps).control(x0, None, y_ref)
        bias = float(np.linalg.norm(u_eps - u_law))
        bound = float(eps * np.linalg.norm(r) / sigma_r**3)
        for solver in solvers:
            try:
                u = OneStepQP(plant, formulation="tikhonov", solver=solver, eps=eps).control(x0, None, y_ref)
            except SolverError as exc:
                # the failed check with its numbers when the package refused the answer, else the solver's status
                status = getattr(exc.record, "rejection", None) or getattr(exc, "status", None) or type(exc).__name__
                points.append(TikhonovPoint(eps, solver, bound, bias, np.nan, np.nan, f"rejected: {status}"))
                continue
            err, own = float(np.linalg.norm(u - u_law)), float(np.linalg.norm(u - u_eps))
            status = "within bound" if err <= bound + floor and own <= max(bias, floor) else "accuracy"
            points.append(TikhonovPoint(eps, solver, bound, bias, err, own, status))
    return points


def takeover_eps(points: Sequence[TikhonovPoint], solver: str) -> float | None:
    """The largest eps at which ``solver`` is not "within bound": where its accuracy takes over."""
    bad = [p.eps for p in points if p.solver == solver and p.status != "within bound"]
    return max(bad) if bad else None


def plot_tikhonov_curve(points: Sequence[TikhonovPoint], title: str = "", ax=None):
    """Log-log ``||u - u_law||`` against eps per solver, with the bound and the exact bias; returns the figure."""
    if ax is None:
        from matplotlib.figure import Figure  # no pyplot, hence no GUI backend, needed

        fig = Figure(figsize=(8.0, 5.5))
        ax = fig.add_subplot()
    else:
        fig = ax.figure
    eps = sorted({p.eps for p in points})
    first = {p.eps: p for p in reversed(points)}
    ax.loglog(eps, [first[e].bound for e in eps], "k--", lw=1.5, label=r"bound $\varepsilon\|r\|/\sigma_r^3$")
    ax.loglog(eps, [max(first[e].bias, 1e-18) for e in eps], color="0.5", lw=4, alpha=0.5, label="exact Tikhonov bias")
    markers = "os^vD<>ph*xP+"
    for i, solver in enumerate(dict.fromkeys(p.solver for p in points)):
        ps = [p for p in points if p.solver == solver and np.isfinite(p.error)]
        if ps:
            ax.loglog(
                [p.eps for p in ps],
                [max(p.error, 1e-18) for p in ps],
                marker=markers[i % len(markers)],
                ls=":",
                ms=4,
                lw=0.8,
                label=solver,
            )
    ax.set_xlabel(r"Tikhonov weight $\varepsilon$")
    ax.set_ylabel(r"$\|u - u_{law}\|$")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize="x-small", ncol=2)
    if title:
        ax.set_title(title, fontsize="medium")
    fig.tight_layout()
    return fig


def _tikhonov_table(points: Sequence[TikhonovPoint], solvers: Sequence[str]) -> tuple[list[str], list[list[str]]]:
    heads = ["eps", "bound", "exact bias", *solvers]
    body = []
    for eps in sorted({p.eps for p in points}, reverse=True):
        at = {p.solver: p for p in points if p.eps == eps}
        any_p = next(iter(at.values()))
        cells = [f"{eps:.0e}", f"{any_p.bound:.1e}", f"{any_p.bias:.1e}"]
        for s in solvers:
            p = at[s]
            if not np.isfinite(p.error):
                cells.append("rejected")
            else:
                cells.append(f"{p.error:.1e}" + ("" if p.status == "within bound" else " *"))
        body.append(cells)
    return heads, body


def _write_tikhonov_csv(points: Sequence[TikhonovPoint], path: Path) -> Path:
    return write_csv(path, [f.name for f in fields(TikhonovPoint)], [astuple(p) for p in points])


# --------------------------------------------------------------------------- main
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="qp_vs_analytic",
        description="One-step QP (every formulation x solver) against the closed-form perfect control law.",
    )
    p.add_argument("--out", default="comparison-output", help="output folder (default: comparison-output/)")
    p.add_argument("--quick", action="store_true", help=f"{QUICK_SHAPES} random plants, {QUICK_STEPS} steps")
    p.add_argument("--solvers", default=None, help="comma-separated subset of the available solvers")
    p.add_argument(
        "--plant", metavar="FILE", help="run on this plant file (.toml/.json/.mat/.npz or a built-in name) alone"
    )
    p.add_argument(
        "--verbose",
        action="store_true",
        help="print every table in full (default: a summary of lines <= 120 characters; the files have everything)",
    )
    return p


#: Width of the default (summary) output.
WIDTH = 120

#: Printed under the per-solver table: what its columns mean.
PIVOT_LEGEND = (
    "max|du|, max|dy|: largest ||u - u_law||, ||y(k+d) - y_law(k+d)|| over the answered runs; range part: of du,"
    " in range(CB'); time/step: median wall time of one control call"
)


def _plant_table(plants) -> tuple[list[str], list[list[str]]]:
    heads = ["plant", "n", "nu", "ny", "d", "rank B", "rank C", "rank CB", "sigma(CB)", "Thm 2", "law poles"]
    body = []
    for p in plants:
        dg = p.diagnose()
        law = PerfectControl(p)
        poles = "0 (nilpotent)" if law.deadbeat_steps() else f"|.| <= {np.abs(law.closed_loop_poles()).max():.2g}"
        sv = " ".join(f"{v:.2g}" for v in dg.singular_values_CB)
        body.append(
            [p.name, str(p.n), str(p.nu), str(p.ny), str(p.delay), str(dg.rank_B), str(dg.rank_C), str(dg.rank_CB)]
            + [sv, "yes" if dg.theorem_conditions else "no", poles]
        )
    return heads, body


def _eps_text(e: float | None) -> str:
    return "never" if e is None else f"{e:.0e}"


def main(argv: list[str] | None = None) -> int:
    """Run the comparison; 0 if every row meets its expectation, 1 otherwise, 2 on bad input."""
    args = _parser().parse_args(argv)
    available = list(available_solvers())
    solvers = available
    if args.solvers:
        solvers = [s.strip() for s in args.solvers.split(",") if s.strip()]
        unknown = [s for s in solvers if s not in available]
        if unknown:
            print(f"qp_vs_analytic: unknown or unavailable solvers {unknown}; available: {available}", file=sys.stderr)
            return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    steps = QUICK_STEPS if args.quick else STEPS
    try:
        case_list = cases(args.quick, args.plant)
    except PerfectControlError as exc:
        print(f"qp_vs_analytic: --plant {args.plant}: {exc}", file=sys.stderr)
        return 2
    plants = {c.plant.name: c.plant for c in case_list}

    verbose = args.verbose

    def say(text: str = "") -> None:
        """Print; in the default summary mode a line longer than WIDTH characters is wrapped."""
        if not verbose:
            text = "\n".join(
                line if len(line) <= WIDTH else textwrap.fill(line, WIDTH, subsequent_indent="  ")
                for line in text.split("\n")
            )
        print(text)

    say(f"solvers: {', '.join(solvers)}")
    say(f"runs: {len(case_list)} ({len(plants)} plants x zero/varying reference), {steps} closed-loop steps each\n")
    say(format_table(*_plant_table(plants.values())))
    rows = run_table(case_list, solvers, steps)
    body = [_main_cells(r) for r in rows]
    counts = {o: sum(r.outcome == o for r in rows) for o in OUTCOMES}
    rejections = rejection_summary(rows)
    accuracy = accuracy_summary(rows)
    drift = drift_summary(rows)
    if verbose:
        say()
        say(format_table(_MAIN_COLUMNS, body))
    else:
        failed = [[r.plant, r.reference, r.formulation, r.solver, r.got] for r in rows if r.outcome == "FAIL"]
        if failed:
            say("\nrows that did not meet their expectation:")
            say(format_table(["plant", "y_ref", "formulation", "solver", "got"], failed))
    tally = ", ".join(f"{counts[o]} {o}" for o in OUTCOMES)
    say(f"\n{len(rows)} rows (plant x reference x formulation x solver): {tally}")
    if verbose:
        if rejections:
            say("\nrejections (solver / formulation):")
            say("\n".join(f"  {line}" for line in rejections))
        if accuracy:
            say("\noutside the expectation (accuracy = explained by the solver's accuracy, see explain()):")
            say("\n".join(f"  {line}" for line in accuracy))
        if drift:
            say(f"\nclosed-loop drift (the run's outputs leave the law's run by more than {DRIFT:g}):")
            say("\n".join(f"  {line}" for line in drift))
    else:
        say(
            f"{len(rejections)} solver/formulation pairs rejected some runs, {len(accuracy)} had runs outside the "
            f"expectation explained by solver accuracy, {len(drift)} drifted from the law's run by more than {DRIFT:g}"
            " (--verbose or the .md file lists them)"
        )
    heads, pbody = pivot(rows)
    say("\nper solver and formulation, over all runs:")
    say(format_table(heads, pbody))
    say(PIVOT_LEGEND)

    plant_c, x0_c = paper_example("C") if args.plant is None else (case_list[0].plant, case_list[0].x0)
    y_ref_c = np.ones(plant_c.ny)
    points = tikhonov_curve(plant_c, x0_c, y_ref_c, solvers, QUICK_TIKHONOV_EPS if args.quick else TIKHONOV_EPS)
    theads, tbody = _tikhonov_table(points, solvers)
    takeover = ", ".join(f"{s} {_eps_text(takeover_eps(points, s))}" for s in solvers)
    if verbose:
        say(
            f"\nTikhonov curve on {plant_c.name} (x0, zero history, y_ref = 1): ||u - u_law|| "
            "(* = solver accuracy has taken over)"
        )
        say(format_table(theads, tbody))
        say(f"largest eps where solver accuracy takes over: {takeover}")
    else:
        say(
            f"\nTikhonov on {plant_c.name}, the largest eps where solver accuracy takes over from the bias bound: "
            f"{takeover}"
        )

    write_main_csv(rows, out / "qp_vs_analytic.csv")
    _write_tikhonov_csv(points, out / "tikhonov_curve.csv")
    save_figure(
        plot_tikhonov_curve(points, f"Tikhonov: ||u - u_law|| vs eps, {plant_c.name}"), out / "tikhonov_curve.png"
    )
    md = ["# One-step QP vs the closed-form law", "", markdown_table(*_plant_table(plants.values())), ""]
    md += ["## Every run", "", markdown_table(_MAIN_COLUMNS, body), ""]
    md += [f"{len(rows)} rows: " + ", ".join(f"{counts[o]} {o}" for o in OUTCOMES), ""]
    if rejections:
        md += ["## Rejections", "", *(f"- {line}" for line in rejections), ""]
    if accuracy:
        md += ["## Outside the expectation", "", *(f"- {line}" for line in accuracy), ""]
    if drift:
        md += ["## Closed-loop drift", "", *(f"- {line}" for line in drift), ""]
    md += ["## Per solver and formulation", "", markdown_table(heads, pbody), "", PIVOT_LEGEND, ""]
    md += [f"## Tikhonov curve ({plant_c.name})", "", markdown_table(theads, tbody), ""]
    md += [f"Largest eps where solver accuracy takes over: {takeover}", ""]
    with atomic_write(out / "qp_vs_analytic.md") as fh:
        fh.write("\n".join(md))
    say(f"\nwrote {out}/qp_vs_analytic.csv, qp_vs_analytic.md, tikhonov_curve.csv, tikhonov_curve.png")

    if counts["FAIL"]:
        print(f"\nUNEXPECTED: {counts['FAIL']} row(s) did not meet their expectation", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
