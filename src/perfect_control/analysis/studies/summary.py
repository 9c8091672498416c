"""Summaries of a study's rows: tables per controller, the law's stability per mismatch, checks.

:func:`summarize` takes the rows (:func:`~.store.read_results`) and the study's
``[tolerances]`` and returns a :class:`StudySummary`: the tables as headers and
rows (printed with :mod:`perfect_control.tables`), and the pass/fail checks:

``error_share`` (default 0)
    per controller, the share of cells that raised is at most this;
``agree_share`` (default 1)
    per one-step QP controller, the share of cells that agree with the law is at
    least this. A cell agrees when its controller answered every step (no solver
    refusal) and the part of ``du`` in ``range(CB^T)`` (the part
    that costs; a ``du`` in ``ker(CB)`` is another minimiser) is at most
    ``du_atol + du_rtol max ||u_law||`` over its steps (defaults ``1e-7`` and ``0``:
    the verdicts' own thresholds; a family with unstable loops, whose inputs grow
    to ``1e8``, asks a relative ``du_rtol`` instead);
``mpc_cost_ratio`` (only when given)
    per MPC controller, the median closed-loop cost over the law's is at most this;
``unstable_share`` (only when given)
    per mismatch level, the share of plants whose closed loop under the law
    (the law of the model, on the true plant) is unstable is at most this.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ...tables import format_number, format_table, markdown_table

__all__ = ["StudySummary", "Check", "summarize", "DEFAULT_TOLERANCES"]

DEFAULT_TOLERANCES = {"error_share": 0.0, "agree_share": 1.0, "du_atol": 1e-7, "du_rtol": 0.0}


def _agreeing(rows, tol) -> np.ndarray:
    """Cells that answered every step (not rejected or failed) with ``du_range`` within the tolerance."""
    limit = tol["du_atol"] + tol["du_rtol"] * np.asarray(rows["max_u_law"], float)
    answered = ~np.asarray(rows["verdict"].isin(("rejected", "failed")))
    return answered & (np.asarray(rows["max_du_range"], float) <= limit)


@dataclass(frozen=True)
class Check:
    """One pass/fail line: what, for whom, the measured value, the limit."""

    name: str
    subject: str
    value: float
    limit: float
    passed: bool


@dataclass
class StudySummary:
    """Tables (``title -> (headers, rows)``) and checks of a study's rows."""

    cells: int
    expected: int | None
    tables: dict[str, tuple[list[str], list[list[str]]]] = field(default_factory=dict)
    checks: list[Check] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    def text(self, markdown: bool = False) -> str:
        fmt = markdown_table if markdown else format_table
        expected = f" of {self.expected}" if self.expected is not None else ""
        parts = [f"{self.cells}{expected} cells"]
        for title, (headers, rows) in self.tables.items():
            parts.append(("## " if markdown else "") + title + "\n\n" + fmt(headers, rows))
        checks = [[c.name, c.subject, format_number(c.value, ".3g"), format_number(c.limit, ".3g"),
                   "pass" if c.passed else "FAIL"] for c in self.checks]
        parts.append(("## " if markdown else "") + "Checks\n\n" + fmt(["check", "for", "value", "limit", "result"],
                                                                     checks))
        parts.append("all checks pass" if self.passed else f"{sum(not c.passed for c in self.checks)} check(s) fail")
        return "\n\n".join(parts) + "\n"


def _g(values, spec: str = ".2e") -> str:
    values = np.asarray(values, dtype=float)
    return format_number(float(values[0]), spec) if values.size == 1 and np.isfinite(values[0]) else "-"


def _median(series) -> float:
    v = np.asarray(series, dtype=float)
    v = v[np.isfinite(v)]
    return float(np.median(v)) if v.size else math.nan


def _max(series) -> float:
    v = np.asarray(series, dtype=float)
    v = v[np.isfinite(v)]
    return float(np.max(v)) if v.size else math.nan


def _cost_ratio(group) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.asarray(group["cost"], float) / np.asarray(group["cost_law"], float)


def summarize(frame, tolerances: dict[str, float] | None = None, expected: int | None = None) -> StudySummary:
    """Tables per controller and per mismatch level, and the checks against ``tolerances``."""
    tol = {**DEFAULT_TOLERANCES, **(tolerances or {})}
    summary = StudySummary(cells=len(frame), expected=expected)
    ok = frame[frame["status"] == "ok"]

    headers = ["controller", "cells", "raised", "agrees", "ker(CB)", "disagrees", "rejected/failed", "agree (tol)",
               "median max|du|", "max max|du|", "median |du_range|", "median J/J_law", "max error est.",
               "median time/step"]
    rows: list[list[str]] = []
    by_controller: dict[str, Any] = {}
    for label, group in frame.groupby("controller", sort=True):
        good = group[group["status"] == "ok"]
        verdicts = good["verdict"].value_counts()
        by_controller[label] = group
        rows.append([
            str(label), str(len(group)), str(int((group["status"] != "ok").sum())),
            str(int(verdicts.get("agrees", 0))), str(int(verdicts.get("not minimum-norm", 0))),
            str(int(verdicts.get("disagrees", 0))),
            str(int(verdicts.get("rejected", 0) + verdicts.get("failed", 0))),
            str(int(_agreeing(good, tol).sum())),
            _g([_median(good["max_du"])]), _g([_max(good["max_du"])]), _g([_median(good["max_du_range"])]),
            _g([_median(_cost_ratio(good))], ".3g"), _g([_max(good["error_estimate"])]),
            _g([_median(good["time_per_step"])], ".3g"),
        ])
    summary.tables["Per controller"] = (headers, rows)

    law = ok[ok["controller_kind"] == "law"]
    source = law if len(law) else ok
    rows = []
    unstable: dict[float, float] = {}
    for eps, group in source.groupby("mismatch", sort=True):
        rho = np.asarray(group["spectral_radius_true"], float)
        unstable[float(eps)] = float(np.mean(rho >= 1.0)) if rho.size else math.nan
        rows.append([format_number(float(eps), ".3g"), str(len(group)), format_number(unstable[float(eps)], ".3f"),
                     format_number(_median(rho), ".3g"), format_number(_max(rho), ".3g")])
    summary.tables["The law's closed loop per model mismatch"] = (
        ["mismatch", "cells", "share unstable", "median spectral radius", "max spectral radius"], rows)

    mpc = ok[ok["controller_kind"] == "mpc"]
    if len(mpc):
        rows = []
        for (n_h, eps), group in mpc.groupby(["horizon", "mismatch"], sort=True):
            ratio = _cost_ratio(group)
            finite = ratio[np.isfinite(ratio)]
            q = np.percentile(finite, [25, 50, 75]) if finite.size else [math.nan] * 3
            rows.append([str(int(n_h)), format_number(float(eps), ".3g"), str(len(group)),
                         *(format_number(float(v), ".3g") for v in q),
                         format_number(float(np.mean(finite < 1.0)) if finite.size else math.nan, ".3f")])
        summary.tables["MPC cost over the law's (closed loop, from k = d)"] = (
            ["N", "mismatch", "cells", "J/J_law q25", "median", "q75", "share below law"], rows)

    for label, group in by_controller.items():
        share = float(np.mean(group["status"] != "ok"))
        summary.checks.append(Check("error_share", label, share, tol["error_share"], share <= tol["error_share"]))
        good = group[group["status"] == "ok"]
        kind = group["controller_kind"].iloc[0]
        if kind == "qp" and len(good):
            share = float(np.mean(_agreeing(good, tol)))
            summary.checks.append(Check("agree_share", label, share, tol["agree_share"], share >= tol["agree_share"]))
        if kind == "mpc" and "mpc_cost_ratio" in tol and len(good):
            med = _median(_cost_ratio(good))
            summary.checks.append(Check("mpc_cost_ratio", label, med, tol["mpc_cost_ratio"],
                                        bool(med <= tol["mpc_cost_ratio"])))
    if "unstable_share" in tol:
        for eps, share in unstable.items():
            summary.checks.append(Check("unstable_share", f"mismatch {eps:g}", share, tol["unstable_share"],
                                        bool(share <= tol["unstable_share"])))
    return summary
