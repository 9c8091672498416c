"""The verdict on one answer, and the checks of an answer whose Hessian is singular on the free directions.

:class:`Assessment` is what :meth:`~perfect_control.solvers.checker.AnswerChecker.assess`
returns. :func:`singular_checks` judges an answer when ``P`` has no
curvature on some free direction (``mu = 0``: the minimiser is not unique)
or when the curvature was not computed (a large problem). Residuals small
relative to the size of the terms do not bound the error there: a bounded
least-squares stage was accepted that way with an error estimate of NaN.
What every minimiser shares is judged instead: ``z``'s component orthogonal
to the directions along which the minimiser is not unique
(:func:`~perfect_control.solvers.checks.curvature_parts`), bounded by
``||r||_2 / mu_plus`` with only equality rows met to rounding, otherwise
measured against the verified KKT point of the answer's active set.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .checks import kkt_residuals
from .kkt import KKTPoint

__all__ = ["Assessment", "singular_checks"]


@dataclass(frozen=True)
class Assessment:
    """The checks of one answer (see :meth:`AnswerChecker.assess`); ``failures`` names each failed one.

    ``kkt_point`` is the verified KKT point the answer was measured against, when the residual bounds
    alone could not settle the matter (``None`` otherwise); ``refined`` says whether that was attempted.
    """

    violation: float
    stationarity: float
    error_estimate: float
    failures: tuple[str, ...]
    kkt_point: KKTPoint | None = None
    refined: bool = False

    @property
    def accepted(self) -> bool:
        return not self.failures


def singular_checks(checker: Any, z: np.ndarray, y: np.ndarray, viol: float, mu: float) -> Assessment:
    """The checks of an :class:`~perfect_control.solvers.checker.AnswerChecker` for ``mu = 0`` or not computed.

    The relative residual tests first (stationarity against the size of the
    terms, complementarity against ``max(1, ||y||)``), then the error of the
    part of ``z`` that every minimiser shares against
    ``dual_tolerance * max(1, ||z||_inf)`` (see the module docstring).
    """
    dtol = checker.dual_tolerance
    why = "P is singular on the feasible directions" if mu == 0.0 else "curvature not computed (large problem)"
    failures = []
    P, q, A, l, u = checker.P, checker.q, checker.A, checker.l, checker.u
    stationarity, stat_scale, comp, comp_scale = kkt_residuals(P, q, A, l, u, z, y)
    if not stationarity <= dtol * stat_scale:
        failures.append(
            f"stationarity residual ||Pz + q + A'y||_inf = {stationarity:.3g} > tolerance {dtol:.1g} x "
            f"max(1, ||q||, ||Pz||, ||A'y||) = {dtol * stat_scale:.3g} ({why})"
        )
    if not comp <= dtol * comp_scale:
        failures.append(
            f"complementarity max |y_i| x gap_i = {comp:.3g} > tolerance {dtol:.1g} x max(1, ||y||_inf) = "
            f"{dtol * comp_scale:.3g} ({why})"
        )
    nan = float("nan")
    if failures:
        return Assessment(viol, stationarity, nan, tuple(failures))
    limit = checker._limit(z)
    if mu == 0.0:
        mu_plus, kernel = checker.singular_parts()
    else:  # not computed: no curvature, the distance to a verified KKT point alone
        mu_plus, kernel = math.inf, None
    shared = "the part of z shared by every minimiser" if kernel is not None and kernel.shape[1] else "z"
    if mu == 0.0 and not checker._has_inequalities() and checker._at_rounding(z, viol):
        # only equality rows, met to rounding: P(z - z*) = r on the free directions
        _, r2, _ = checker._error_terms(z, y, mu_plus)
        estimate = r2 / mu_plus
        if not estimate <= limit:
            return Assessment(
                viol,
                stationarity,
                estimate,
                (
                    f"estimated error of {shared} {estimate:.3g} > tolerance {dtol:.1g} x max(1, ||z||_inf) = "
                    f"{limit:.3g} (stationarity residual {stationarity:.3g} on the smallest non-zero "
                    f"curvature {mu_plus:.3g} of P; {why})",
                ),
            )
        return Assessment(viol, stationarity, estimate, ())
    point = checker.refine(z, y)
    if point is None:
        return Assessment(
            viol,
            stationarity,
            nan,
            (f"no error bound: {why}, and no verified KKT point of the answer's active set was found",),
            None,
            True,
        )
    w = z - point.z
    if kernel is not None and kernel.shape[1]:
        w = w - kernel @ (kernel.T @ w)
    distance = float(np.abs(w).max(initial=0.0))
    own_bound = 0.0
    if math.isfinite(mu_plus):
        _, r2_kkt, comp_kkt = checker._error_terms(point.z, point.y, mu_plus)
        own_bound = r2_kkt / mu_plus + comp_kkt
    measured = distance + own_bound
    failures = ()
    if not measured <= limit:
        failures = (
            f"distance {distance:.3g} of {shared} to the KKT point of its active set, plus that point's own "
            f"error bound {own_bound:.3g}, > tolerance {dtol:.1g} x max(1, ||z||_inf) = {limit:.3g} "
            f"(smallest non-zero curvature {mu_plus:.3g} of P; {why})",
        )
    return Assessment(viol, stationarity, measured, failures, point, True)

