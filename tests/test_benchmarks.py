"""Smoke test of the benchmark script: every row runs and agrees with its reference. Never a timing.

``benchmarks/run.py --quick`` is run as a program (a subprocess from the
repository root), as CI and users run it; the test reads the report it writes.
"""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "run.py"

#: Rows of the library that must be measured (not "not available", not an error) in every quick run,
#: with the module each needs: while a module is not in the package yet, its rows must say "not available".
LIBRARY_ROWS = {
    "PerfectControl.control": "perfect_control.core.law",
    "bare G @ z": "perfect_control.core.law",
    "simulate_batch": "perfect_control.core.simulate",
    "loop of simulate": "perfect_control.core.simulate",
    'OneStepQP("osqp")': "perfect_control.qp.one_step",
    "bare OSQP": "perfect_control.qp.one_step_problem",
    "MPC sparse": "perfect_control.mpc.controller",
    "MPC condensed": "perfect_control.mpc.controller",
    "bare OSQP, sparse QP": "perfect_control.mpc.problem",
    "bare OSQP, condensed QP": "perfect_control.mpc.problem",
}
PEER_ROWS = {
    "qpsolvers.solve_qp afresh (osqp)": "qpsolvers",
    "CVXPY + Parameters (OSQP)": "cvxpy",
    "do-mpc (IPOPT)": "do_mpc",
}
CASES = (
    "Law per step — example C",
    "Batched simulation — example C",
    "One-step QP per step — example C",
    "MPC per step, N = 5 — example C",
    "MPC per step, N = 20 — example C",
    "MPC per step, N = 50 — example C",
    "Law per step — random",
    "One-step QP per step — random",
    "MPC per step, N = 5 — random",
)


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "RESULTS.md"
    proc = subprocess.run(
        [sys.executable, str(SCRIPT.relative_to(ROOT)), "--quick", "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    return proc, out.read_text(encoding="utf-8") if out.exists() else ""


def _rows(report: str) -> dict[tuple[str, str], list[str]]:
    """``(case title, row name) -> cells`` of every table row under a ``### case`` heading."""
    rows: dict[tuple[str, str], list[str]] = {}
    case = None
    for line in report.splitlines():
        if line.startswith("### "):
            case = line[4:].strip()
        elif case and line.startswith("| ") and not line.startswith("| row ") and not line.startswith("|---"):
            cells = [c.strip() for c in re.split(r"(?<!\\)\|", line)[1:-1]]
            rows[(case, cells[0])] = cells
    return rows


def test_quick_run_exits_cleanly_and_writes_the_report(quick_run):
    proc, report = quick_run
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    assert "# Benchmark results" in report
    assert "Smoke run (`--quick`)" in report
    for key in ("cpu", "cores", "os", "python", "date", "version numpy", "version osqp"):
        assert f"| {key} |" in report


def test_every_case_is_in_the_report(quick_run):
    _, report = quick_run
    titles = [line[4:] for line in report.splitlines() if line.startswith("### ")]
    for case in CASES:
        assert any(t.startswith(case) for t in titles), (case, titles)


def test_library_rows_run_and_agree(quick_run):
    _, report = quick_run
    rows = _rows(report)
    for name, module in LIBRARY_ROWS.items():
        found = [cells for (case, row), cells in rows.items() if row == name]
        assert found, f"row {name!r} missing"
        for cells in found:
            if importlib.util.find_spec(module) is None:
                assert cells[1] == "not available", (name, cells)
                continue
            assert cells[1] not in ("not available", "**error**"), (name, cells)
            agreement = cells[7]
            assert "DISAGREES" not in agreement, (name, cells)
            value, tol = re.match(r"([0-9.e+-]+) \(tol ([0-9.e+-]+)\)", agreement).groups()
            assert float(value) <= float(tol), (name, cells)


def test_peer_rows_run_or_say_why(quick_run):
    _, report = quick_run
    rows = _rows(report)
    for name, module in PEER_ROWS.items():
        found = [cells for (case, row), cells in rows.items() if row == name]
        assert found, f"peer row {name!r} missing"
        installed = importlib.util.find_spec(module) is not None
        for cells in found:
            if installed:
                assert cells[1] not in ("not available", "**error**"), (name, cells)
                assert "DISAGREES" not in cells[7], (name, cells)
            else:
                assert cells[1] == "not available" and module.replace("_", "") in cells[-1].replace("_", "")


def test_targets_are_reported_not_asserted(quick_run):
    _, report = quick_run
    summary = report.split("## Summary of the targets", 1)[1].split("##", 1)[0]
    states = re.findall(r"\| (met|\*\*missed\*\*|not measured) \|\s*$", summary, flags=re.M)
    assert states, summary
    assert "MPC per step, N = 20 — example C" in summary


def _extras() -> tuple[set[str], dict[str, set[str]]]:
    """The package's dependencies and its extras, as distribution names."""
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover - Python 3.10
        import tomli as tomllib
    project = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]

    def names(requirements: list[str]) -> set[str]:
        return {re.match(r"[A-Za-z0-9_.-]+", r)[0].lower().replace("_", "-") for r in requirements}

    return names(project["dependencies"]), {k: names(v) for k, v in project["optional-dependencies"].items()}


def test_the_bench_extra_brings_what_the_benchmarks_require():
    """``pip install ".[bench]"`` then ``benchmarks/run.py`` works: each package a benchmark asks for is in it."""
    base, extras = _extras()
    sources = [p.read_text(encoding="utf-8") for p in (ROOT / "benchmarks").glob("*.py")]
    asked = {m.lower() for text in sources for m in re.findall(r"pip install ([\w-]+)\)", text)}
    assert "daqp" in asked  # the exact reference of the MPC cases
    assert asked - base - extras["bench"] == set()


def test_every_extra_the_readme_names_exists():
    _, extras = _extras()
    named = set()
    for doc in (ROOT / "README.md", ROOT / "benchmarks" / "README.md"):
        named |= set(re.findall(r"""(?:\.|perfect-control)\[(\w+)\]""", doc.read_text(encoding="utf-8")))
    assert named and named <= set(extras), named - set(extras)
