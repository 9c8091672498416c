"""Timing harness of the benchmarks: interleaved rounds, medians, paired ratios, the Markdown report.

A *case* is one comparison on one plant (for example "example C, MPC N = 20").
Its *rows* are the contenders. Each row is set up once (untimed), runs its own
closed loop once (the warm-up, which also gives its agreement with the case's
reference trajectory), and then returns a *timed* function that replays a
fixed workload and returns seconds per unit (per control step, or per
plant-step for the batched simulation).

The machine is shared and noisy, so the rows of a case are measured in
interleaved rounds: round r times every row once, in an order rotated by r.
The reported time of a row is the median over rounds (with min and max), and
the ratio of a row to its baseline is the median over rounds of the paired
ratio ``t_row(r) / t_baseline(r)`` of measurements taken next to each other.
"""

from __future__ import annotations

import datetime as _dt
import math
import os
import platform
import subprocess
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from importlib import metadata

import numpy as np

from perfect_control.tables import markdown_table

__all__ = [
    "Target",
    "NotAvailable",
    "Setup",
    "Row",
    "Case",
    "Result",
    "CaseResult",
    "run_case",
    "machine_info",
    "markdown_report",
    "format_seconds",
]


class NotAvailable(Exception):  # noqa: N818 - it names a state, not an error
    """Raised by a row's setup when a package or module it needs is missing; the row says so honestly."""


@dataclass(frozen=True)
class Target:
    """A target on ``ratio = t_row / t_baseline``: ``"<="`` (within) or ``">="`` (at least that much slower)."""

    op: str
    value: float

    def met(self, ratio: float) -> bool:
        if not math.isfinite(ratio):
            return False
        return ratio <= self.value if self.op == "<=" else ratio >= self.value

    def __str__(self) -> str:
        return f"{'≤' if self.op == '<=' else '≥'} {self.value:g}"


@dataclass(frozen=True)
class Setup:
    """What a row's setup returns.

    Attributes
    ----------
    timed:
        ``timed(inner) -> seconds per unit``: replays the workload ``inner`` times.
    agreement:
        max |Δu| of the row's own closed loop against the case's reference trajectory.
    units:
        How many units (steps or plant-steps) one replay holds.
    estimate:
        Seconds per unit seen during the setup (the closed loop), used to
        choose the repetitions of a timed block; ``None``: one timed replay is
        run to find out.
    note:
        Anything worth printing beside the row (solver chosen, iterations, ...).
    """

    timed: Callable[[int], float]
    agreement: float
    units: int
    note: str = ""
    estimate: float | None = None


@dataclass(frozen=True)
class Row:
    """One contender of a case.

    Attributes
    ----------
    name:
        Unique within the case.
    setup:
        Builds the contender, runs its closed loop, returns a :class:`Setup`;
        raises :class:`NotAvailable` when a package or module is missing.
    tolerance, tolerance_reason:
        The largest acceptable agreement figure and why it is that.
    baseline, target:
        The row this one is compared with (``None`` for a baseline) and the
        target on the ratio (``None``: the ratio is shown for information).
    required:
        Whether a crash of this row fails the run. ``False`` for the
        informational rows of optional solvers: a solver that refuses a
        problem is reported by name with its error. A disagreement beyond
        the tolerance fails the run whatever this says, unless ``judged`` is False.
    judged:
        Whether a disagreement beyond the tolerance fails the run. ``False``
        only for hand-written baselines that have none of the package's
        accuracy checks (a bare OSQP loop): their disagreement is a finding
        about the baseline, reported in RESULTS.md, not a failure of the package.
    """

    name: str
    setup: Callable[[], Setup]
    tolerance: float
    tolerance_reason: str
    baseline: str | None = None
    target: Target | None = None
    required: bool = True
    judged: bool = True


@dataclass(frozen=True)
class Case:
    """A comparison on one plant: its rows and what the time unit is."""

    title: str
    plant: str
    unit: str  # "step" or "plant-step"
    rows: Sequence[Row]
    notes: tuple[str, ...] = ()


@dataclass
class Result:
    """The measured figures of one row."""

    row: Row
    times: list[float] = field(default_factory=list)
    agreement: float = float("nan")
    note: str = ""
    status: str = "ok"  # "ok", "not available", "error"
    message: str = ""
    ratios: list[float] = field(default_factory=list)
    setup_seconds: float = float("nan")

    @property
    def median(self) -> float:
        return float(np.median(self.times)) if self.times else float("nan")

    @property
    def minimum(self) -> float:
        return float(np.min(self.times)) if self.times else float("nan")

    @property
    def maximum(self) -> float:
        return float(np.max(self.times)) if self.times else float("nan")

    @property
    def ratio(self) -> float:
        return float(np.median(self.ratios)) if self.ratios else float("nan")

    @property
    def agrees(self) -> bool:
        return self.status == "ok" and self.agreement <= self.row.tolerance  # False for nan

    @property
    def target_state(self) -> str:
        t = self.row.target
        if t is None:
            return "—"
        if self.status != "ok" or not self.ratios:
            return "not measured"
        return "met" if t.met(self.ratio) else "**missed**"


@dataclass
class CaseResult:
    case: Case
    results: list[Result]
    rounds: int
    inner: dict[str, int]
    seconds: float


def run_case(case: Case, *, rounds: int, min_block: float, budget: float, log=print) -> CaseResult:
    """Set up every row, then time them in interleaved rounds; see the module docstring.

    Parameters
    ----------
    rounds:
        The number of rounds wanted; fewer (but at least 3, or 2 when
        ``rounds`` is 2) when one round of all rows would overrun ``budget`` seconds.
    min_block:
        Each timed block replays the workload ``inner`` times, ``inner`` chosen
        so that a block lasts at least this long (timer overhead and
        resolution then do not matter).
    """
    start = time.perf_counter()
    results = [Result(row) for row in case.rows]
    timed: dict[str, Callable[[int], float]] = {}
    inner: dict[str, int] = {}
    block: dict[str, float] = {}
    for res in results:
        t0 = time.perf_counter()
        try:
            s = res.row.setup()
        except NotAvailable as exc:
            res.status, res.message = "not available", str(exc)
            log(f"  {res.row.name}: not available ({exc})")
            continue
        except Exception as exc:  # a crash is reported as the row's result, and fails the run
            res.status, res.message = "error", f"{type(exc).__name__}: {exc}"
            log(f"  {res.row.name}: ERROR {res.message}")
            log(traceback.format_exc())
            continue
        res.setup_seconds = time.perf_counter() - t0
        res.agreement, res.note = s.agreement, s.note
        # Calibrate: one timed replay, then enough repetitions for a block of min_block seconds.
        try:
            replay_seconds = (s.timed(1) if s.estimate is None else s.estimate) * s.units
        except Exception as exc:
            res.status, res.message = "error", f"{type(exc).__name__}: {exc}"
            log(f"  {res.row.name}: ERROR while timing: {res.message}")
            continue
        inner[res.row.name] = max(1, math.ceil(min_block / max(replay_seconds, 1e-9)))
        block[res.row.name] = replay_seconds * inner[res.row.name]
        timed[res.row.name] = s.timed
        log(f"  {res.row.name}: set up in {res.setup_seconds:.2f} s, agreement {res.agreement:.2e}")

    names = [r.row.name for r in results if r.row.name in timed]
    one_round = sum(block[n] for n in names)
    if rounds > 2 and one_round > 0:
        rounds = max(3, min(rounds, int(budget / one_round)))
    by_name = {r.row.name: r for r in results}
    for r in range(rounds):
        k = r % max(len(names), 1)
        for name in names[k:] + names[:k]:
            try:
                by_name[name].times.append(timed[name](inner[name]))
            except Exception as exc:
                res = by_name[name]
                res.status, res.message = "error", f"{type(exc).__name__}: {exc}"
                timed.pop(name)
                names = [n for n in names if n != name]
                log(f"  {name}: ERROR while timing: {res.message}")
    for res in results:
        b = res.row.baseline
        if b is None or res.status != "ok":
            continue
        base = by_name.get(b)
        if base is None:
            raise KeyError(f"case {case.title!r}: row {res.row.name!r} names an unknown baseline {b!r}")
        if base.status == "ok":
            res.ratios = [t / tb for t, tb in zip(res.times, base.times)]
    return CaseResult(case, results, rounds, inner, time.perf_counter() - start)


# --------------------------------------------------------------------------- report
def format_seconds(s: float) -> str:
    """A time with a unit that keeps three significant digits."""
    if not math.isfinite(s):
        return "—"
    for unit, scale in (("s", 1.0), ("ms", 1e-3), ("µs", 1e-6), ("ns", 1e-9)):
        if s >= scale or unit == "ns":
            return f"{s / scale:.3g} {unit}"
    return f"{s:.3g} s"  # pragma: no cover


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "not installed"


def machine_info() -> dict[str, str]:
    """CPU model, cores, OS, Python and package versions, date, git commit."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=False, timeout=10
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=False,
            timeout=10,
        ).stdout.strip()
        if commit and dirty:
            commit += " (work tree with uncommitted changes)"
    except (OSError, subprocess.SubprocessError):
        commit = ""
    try:
        load = ", ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        load = "unknown"
    packages = [
        "perfect-control",
        "numpy",
        "scipy",
        "osqp",
        "qpsolvers",
        "casadi",
        "cvxpy",
        "do-mpc",
        "daqp",
        "clarabel",
    ]
    return {
        "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "cpu": cpu,
        "cores": str(os.cpu_count()),
        "os": f"{platform.system()} {platform.release()} ({platform.platform()})",
        "python": f"{platform.python_implementation()} {sys.version.split()[0]}",
        "load average at start": load,
        "git commit": commit or "unknown",
        **{f"version {p}": _version(p) for p in packages},
    }


def _ratio_text(res: Result) -> str:
    if res.row.baseline is None:
        return "baseline"
    if not res.ratios:
        return "—"
    return f"{res.ratio:.3g}× {res.row.baseline}"


def _agreement_text(res: Result) -> str:
    if res.status != "ok":
        return "—"
    mark = "" if res.agrees else " **DISAGREES**"
    return f"{res.agreement:.1e} (tol {res.row.tolerance:.0e}){mark}"


def _time_cell(res: Result, t: float) -> str:
    return format_seconds(t) if res.status == "ok" else "—"


def case_table(cr: CaseResult) -> list[str]:
    """The Markdown table of one case."""
    c = cr.case
    lines = [
        f"### {c.title}",
        "",
        f"Plant: {c.plant}. Time per {c.unit}; {cr.rounds} interleaved rounds; "
        f"ratio = median over rounds of t(row) / t(baseline) measured side by side.",
        "",
    ]
    lines += [f"- {n}" for n in c.notes]
    if c.notes:
        lines.append("")
    headers = ("row", f"median / {c.unit}", "min", "max", "ratio vs baseline", "target", "met?",
               "max |Δu| vs reference", "note")  # fmt: skip
    rows = []
    for res in cr.results:
        target = res.row.target or "—"
        if res.status in ("not available", "error"):
            shown = "not available" if res.status == "not available" else "**error**"
            rows.append((res.row.name, shown, "", "", "", target, "not measured", "", res.message))
            continue
        rows.append((
            res.row.name, _time_cell(res, res.median), _time_cell(res, res.minimum), _time_cell(res, res.maximum),
            _ratio_text(res), target, res.target_state, _agreement_text(res), res.note,
        ))  # fmt: skip
    lines += [markdown_table(headers, rows), ""]
    return lines


def markdown_report(
    info: dict[str, str],
    case_results: Sequence[CaseResult],
    *,
    quick: bool,
    intro: Sequence[str],
    findings: Sequence[str],
    tolerances: Sequence[tuple[str, float, str]],
    kept: Sequence[str] = (),
) -> str:
    """The whole RESULTS.md text; ``kept``: the lines of a hand-written section, placed after the findings."""
    lines = ["# Benchmark results", ""]
    if quick:
        lines += [
            "**Smoke run (`--quick`)**: few repetitions and short episodes; the timings are not meaningful, "
            "only that every row runs and agrees.",
            "",
        ]
    lines += list(intro) + [""]
    lines += ["## Machine", "", markdown_table(("", ""), list(info.items())), ""]
    summary = [
        (cr.case.title, res.row.name, _ratio_text(res) if res.ratios else "—", res.row.target, res.target_state)
        for cr in case_results
        for res in cr.results
        if res.row.target is not None
    ]
    lines += ["## Summary of the targets", "", markdown_table(("case", "row", "ratio", "target", "met?"), summary), ""]
    if findings:
        lines += ["## Findings", ""] + list(findings) + [""]
    if kept:
        lines += [*kept, ""] if kept[-1].strip() else list(kept)
    lines += ["## Cases", ""]
    for cr in case_results:
        lines += case_table(cr)
    tolerance_rows = [(name, f"{tol:.0e}", reason) for name, tol, reason in tolerances]
    lines += ["## Agreement tolerances", "", markdown_table(("rows", "tolerance", "reason"), tolerance_rows), ""]
    total = sum(cr.seconds for cr in case_results)
    lines += [f"Wall time of this run: {total:.0f} s.", ""]
    return "\n".join(lines)
