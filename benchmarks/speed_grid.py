"""The speed grid of issue 17: the package's MPC and one-step QP against a raw warm-started DAQP loop.

Run from the repository root (one command; the report section is written into ``--out``)::

    OPENBLAS_NUM_THREADS=1 python benchmarks/run.py --speed-grid --out benchmarks/RESULTS.md
    python benchmarks/run.py --speed-grid --quick --out /tmp/speed.md    # smoke run, well under a minute

Cells: plants example C (2, 4, 3) with d = 1 and d = 3, seeded random
(10, 4, 3) d = 3, (50, 10, 10) d = 1 and (20, 30, 25) d = 4; horizons N = 5,
20, 50, 100. Cost ``sum ||y||^2 + 1e-3 ||u||^2`` (``Q = 1``, ``R = 1e-3``,
``R_delta = 0``), ``|u| <= bound`` with the bound calibrated per cell so that
the applied input is at a bound in 55-78 % of the steps, a closed loop from
``x = 0`` driven by a seeded state disturbance. Rows per MPC cell: the raw
DAQP loop (:class:`daqp_peer.RawDaqpMPC`), a bare sparse OSQP loop on the
package's sparse QP (``peers.BareOSQP``), the package's ``MPC`` with its
defaults, and with ``solver="qpsolvers:daqp"``. Every row's closed loop is
checked against :class:`exact_reference.ExactBoxMPC` (quadprog, polished and
KKT-certified on its working set) in the same run. The one-step cells do the
same for eq. (12), unbounded and with a box.

Times: each row replays the reference trajectory's controller arguments; a
round times every call separately and keeps the median per step; rows are
interleaved round by round; a row's figure is the best (smallest) median over
``k`` rounds. Ratios are taken within the run. A peer that disagrees with the
reference beyond the tolerance is not used as a yardstick (its ratio is shown,
marked). Nothing here sets thread variables: ``run.py`` sets
``OPENBLAS_NUM_THREADS=1`` unless the environment says otherwise; the
construction and first-call figures are measured in subprocesses with the
variable unset and set to 1.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from daqp_peer import RawDaqpMPC, RawDaqpOneStep
from exact_reference import ExactBoxMPC, ExactOneStep

HERE = Path(__file__).resolve().parent
R_WEIGHT = 1e-3
HORIZONS = (5, 20, 50, 100)
ACTIVE_SHARE = (0.55, 0.78)
SECTION = "## Speed against a raw DAQP loop (issue 17)"

#: Agreement tolerances on max |Δu| against the exact reference, relative to max(1, max |u_ref|), with reasons.
TOLERANCES = {
    "mpc": (1e-6, "the package's MPC accuracy bar (its defaults agree with an exact active-set solution to 1e-6)"),
    "one-step": (1e-7, "OneStepQP('osqp') agrees with the law to 1e-7 (benchmarks/run.py, 'qp-osqp')"),
    "one-step bounded": (
        1e-6,
        "two QPs in sequence (least squares over the box, then the smallest input), each "
        "to the solver's accurate settings; the singular first stage loses some digits",
    ),
}


# --------------------------------------------------------------------------- plants and episodes
def grid_plants(quick: bool = False):
    """``[(label, plant)]`` of the grid; ``quick``: example C d = 1 and the random (10, 4, 3) only."""
    import perfect_control as pc
    from perfect_control.core.random_plants import random_plant

    c, _ = pc.paper_example("C")
    out = [
        ("paper C (2, 4, 3), d = 1", pc.Plant(c.A, c.B, c.C, 1, name="example C, d = 1")),
        ("paper C (2, 4, 3), d = 3", c),
        ("random (10, 4, 3), d = 3", random_plant(np.random.default_rng(103), 10, 4, 3, delay=3)),
        ("random (50, 10, 10), d = 1", random_plant(np.random.default_rng(501), 50, 10, 10, delay=1)),
        ("random (20, 30, 25), d = 4", random_plant(np.random.default_rng(20240606), 20, 30, 25, delay=4)),
    ]
    return [out[0], out[2]] if quick else out


def disturbance(plant, steps: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal((steps, plant.n))


def recorded_inputs(plant, traj):
    """The controller arguments ``(x(k), u_past(k), y_ref)`` along ``traj`` (zero reference: ``None``)."""
    d, nu = plant.delay, plant.nu
    allu = np.vstack([traj.u_history[::-1], traj.u])
    return [
        (np.array(traj.x[k]), np.ascontiguousarray(allu[k : k + d - 1][::-1]).reshape(d - 1, nu), None)
        for k in range(len(traj.u))
    ]


def calibrate_bound(plant, make, steps: int, w, y_ref=None, tries: int = 8) -> float:
    """A bound with the applied input at it in ACTIVE_SHARE of the steps of the closed loop ``make(bound)``."""
    import perfect_control as pc

    def share(b):
        u = pc.simulate(plant, make(b), np.zeros(plant.n), steps, y_ref=y_ref, disturbance=w).u
        return float(np.mean(np.max(np.abs(u), axis=1) >= b * (1 - 1e-7)))

    free = pc.simulate(plant, make(1e12), np.zeros(plant.n), steps, y_ref=y_ref, disturbance=w).u
    b = float(np.quantile(np.max(np.abs(free), axis=1), 0.4))
    lo, hi = 0.0, math.inf
    for _ in range(tries):
        s = share(b)
        if ACTIVE_SHARE[0] + 0.03 <= s <= ACTIVE_SHARE[1] - 0.03:
            return b
        if s > ACTIVE_SHARE[1] - 0.03:  # active too often: a larger bound
            lo = b
            b = b * 2 if hi == math.inf else math.sqrt(b * hi)
        else:
            hi = b
            b = b / 2 if lo == 0.0 else math.sqrt(b * lo)
    return b


# --------------------------------------------------------------------------- rows and cells
@dataclass
class RowResult:
    name: str
    status: str = "ok"  # "ok", "skipped", "error"
    step: float = math.nan  # best over rounds of the per-step median (s)
    construction: float = math.nan
    first_call: float = math.nan
    max_du: float = math.nan
    tolerance: float = math.nan
    note: str = ""
    medians: list = field(default_factory=list)

    @property
    def agrees(self) -> bool:
        return self.status == "ok" and self.max_du <= self.tolerance


@dataclass
class CellResult:
    kind: str  # "mpc", "one-step", "one-step bounded"
    plant: str
    N: int
    bound: float
    share: float
    steps: int
    rows: dict
    certificate: float = 0.0
    seconds: float = 0.0


#: A row whose closed loop takes at most this (seconds) is timed over CHEAP_ROUNDS_FACTOR times the rounds:
#: the best-of of a step of some 10 µs is the most exposed to bursts of load on a shared machine (seen: every
#: row of a cell 1.6x slower for one cell), and its rounds cost milliseconds. Every row of such a cell gets
#: the same number, interleaved as before.
CHEAP_ROUND = 0.05
CHEAP_ROUNDS_FACTOR = 3


def _run_rows(builders, inputs, ref_u, own_run, tol, rounds, row_budget, log):
    """Build, first call, own run (agreement) and interleaved best-of-k timing of every row.

    ``inputs``: the ``(x, u_past, y_ref)`` arguments replayed for timing; ``own_run(ctrl) -> u`` (steps, nu):
    the row's own run on a fresh controller, compared with ``ref_u``.
    """
    results, live, allowed = {}, {}, {}
    for name, build in builders:
        res = RowResult(name, tolerance=tol)
        results[name] = res
        try:
            t0 = time.perf_counter()
            ctrl = build()
            res.construction = time.perf_counter() - t0
            t0 = time.perf_counter()
            ctrl.control(*inputs[0])
            res.first_call = time.perf_counter() - t0
            if res.first_call * len(inputs) * 2 > row_budget:  # its closed loop and one round would not fit
                res.status, res.note = "skipped", f"too slow for the budget (first call {res.first_call:.2g} s)"
                log(f"    {name}: skipped ({res.note})")
                continue
            t0 = time.perf_counter()
            own_u = own_run(build())
            loop = time.perf_counter() - t0
            res.max_du = float(np.max(np.abs(own_u - ref_u)))
            live[name] = ctrl
            wanted = rounds * CHEAP_ROUNDS_FACTOR if loop <= CHEAP_ROUND else rounds
            allowed[name] = max(1, min(wanted, int((row_budget - loop) / max(loop, 1e-9))))
            if allowed[name] < rounds:
                res.note = f"{allowed[name]} of {rounds} rounds (budget)"
            log(f"    {name}: built {res.construction:.3g} s, max|du| {res.max_du:.1e}")
        except Exception as exc:  # a row that cannot run says why; the run goes on
            res.status, res.note = "error", f"{type(exc).__name__}: {str(exc)[:160]}"
            log(f"    {name}: ERROR {res.note}")
    names = list(live)
    for r in range(max(allowed.values(), default=0)):
        for name in names[r % max(len(names), 1) :] + names[: r % max(len(names), 1)]:
            if r >= allowed[name]:
                continue
            ctrl, times = live[name], []
            try:
                for args in inputs:
                    t0 = time.perf_counter()
                    ctrl.control(*args)
                    times.append(time.perf_counter() - t0)
            except Exception as exc:
                results[name].status, results[name].note = "error", f"{type(exc).__name__}: {str(exc)[:160]}"
                live.pop(name)
                names.remove(name)
                continue
            results[name].medians.append(float(np.median(times)))
    for name, res in results.items():
        if res.medians:
            res.step = min(res.medians)
        ctrl = live.get(name)
        if getattr(ctrl, "solves", 0):  # the hand-written peers count their solver's iterations
            its = f"mean {ctrl.iterations / ctrl.solves:.1f} iterations per solve"
            res.note = f"{res.note}; {its}" if res.note else its
    return results


def _scale_tol(kind, u):
    rel, _ = TOLERANCES[kind]
    return rel * max(1.0, float(np.max(np.abs(u), initial=0.0)))


def mpc_cell(label, plant, N, steps, rounds, row_budget, log) -> CellResult:
    import perfect_control as pc
    from perfect_control.mpc.controller import MPC

    start = time.perf_counter()
    A, B, C, d = plant.A, plant.B, plant.C, plant.delay
    w = disturbance(plant, steps, seed=17 + N)
    bound = calibrate_bound(plant, lambda b: RawDaqpMPC(A, B, C, d, N, R_WEIGHT, b), steps, w)
    ref = ExactBoxMPC(A, B, C, d, N, R_WEIGHT, bound)
    traj = pc.simulate(plant, ref, np.zeros(plant.n), steps, disturbance=w)
    inputs = recorded_inputs(plant, traj)
    kw = dict(Q=1.0, R=R_WEIGHT, R_delta=0.0, u_min=-bound, u_max=bound)
    sparse = {}

    def bare_osqp():
        import peers

        if "qp" not in sparse:
            sparse["qp"] = MPC(plant, N, formulation="sparse", solver="osqp", **kw).qp
        qp = sparse["qp"]
        return peers.BareOSQP(qp.problem.P, qp.problem.A, qp.base, qp.rows, qp.row_map, "mpc", plant.nu,
                              horizon=N, ny=plant.ny)  # fmt: skip

    builders = [
        ("raw DAQP", lambda: RawDaqpMPC(A, B, C, d, N, R_WEIGHT, bound)),
        ("raw DAQP, cold working set", lambda: RawDaqpMPC(A, B, C, d, N, R_WEIGHT, bound, cold=True)),
        ("bare OSQP sparse", bare_osqp),
        ("MPC default", lambda: MPC(plant, N, **kw)),
        ('MPC solver="qpsolvers:daqp"', lambda: MPC(plant, N, solver="qpsolvers:daqp", **kw)),
    ]
    log(f"  MPC {label}, N = {N}: bound {bound:.3g}, active in {np.mean(ref.first_active):.0%} of {steps} steps")
    def own_run(ctrl):
        return pc.simulate(plant, ctrl, np.zeros(plant.n), steps, disturbance=w).u

    rows = _run_rows(builders, inputs, traj.u, own_run, _scale_tol("mpc", traj.u), rounds, row_budget, log)
    try:
        rows["MPC default"].note = f"formulation {MPC(plant, N, **kw).formulation!r}" + (
            f"; {rows['MPC default'].note}" if rows["MPC default"].note else ""
        )
    except Exception:  # the row already says why it failed
        pass
    return CellResult("mpc", label, N, bound, float(np.mean(ref.first_active)), steps, rows, ref.certificate,
                      time.perf_counter() - start)  # fmt: skip


def one_step_arguments(plant, count: int, seed: int):
    """Seeded independent arguments ``(x, u_past, y_ref)``, all entries N(0, 1).

    Not a closed loop: the one-step law inverts the plant, and on plants with zeros outside the unit disc
    (most random ones) its loop diverges; independent arguments keep every call a problem of the same size.
    """
    rng = np.random.default_rng(seed)
    return [
        (rng.standard_normal(plant.n), rng.standard_normal((plant.delay - 1, plant.nu)), rng.standard_normal(plant.ny))
        for _ in range(count)
    ]


def one_step_cell(label, plant, bounded, steps, rounds, row_budget, log) -> CellResult:
    import peers

    from perfect_control.qp.one_step import OneStepQP
    from perfect_control.qp.one_step_problem import build_one_step_qp

    start = time.perf_counter()
    A, B, C, d = plant.A, plant.B, plant.C, plant.delay
    inputs = one_step_arguments(plant, steps, seed=5)

    def own_run(ctrl):
        return np.array([ctrl.control(*args) for args in inputs])

    bound = None
    if bounded:  # the box is at 40 % of the spread of the unbounded inputs, then adjusted
        free = np.max(np.abs(own_run(ExactOneStep(A, B, C, d))), axis=1)
        bound = float(np.quantile(free, 0.4))
        for _ in range(8):
            u = own_run(ExactOneStep(A, B, C, d, bound))
            share = float(np.mean(np.max(np.abs(u), axis=1) >= bound * (1 - 1e-9)))
            if ACTIVE_SHARE[0] + 0.03 <= share <= ACTIVE_SHARE[1] - 0.03:
                break
            bound *= 1.25 if share > ACTIVE_SHARE[1] - 0.03 else 0.8
    ref = ExactOneStep(A, B, C, d, bound)
    ref_u = own_run(ref)
    box = {} if bound is None else dict(u_min=-bound, u_max=bound)

    def bare_osqp():
        problem = build_one_step_qp(plant, "min-norm", **box)
        if bounded:
            return peers.BareOSQPLexicographic(problem)
        stage = problem.stages[0]
        return peers.BareOSQP(stage.problem.P, stage.problem.A, *peers.one_step_affine(stage), "one-step", plant.nu)

    builders = [
        ("raw DAQP", lambda: RawDaqpOneStep(A, B, C, d, bound)),
        ("bare OSQP", bare_osqp),
        ("OneStepQP default", lambda: OneStepQP(plant, **box)),
        ('OneStepQP solver="osqp"', lambda: OneStepQP(plant, solver="osqp", **box)),
    ]
    kind = "one-step bounded" if bounded else "one-step"
    share = float(np.mean(ref.first_active)) if bounded else math.nan
    log(f"  {kind} {label}" + (f": bound {bound:.3g}, active in {share:.0%}" if bounded else ""))
    rows = _run_rows(builders, inputs, ref_u, own_run, _scale_tol(kind, ref_u), rounds, row_budget, log)
    return CellResult(kind, label, 1, math.nan if bound is None else bound, share, steps, rows, 0.0,
                      time.perf_counter() - start)  # fmt: skip


# --------------------------------------------------------------------------- construction, first call, batch
def construction_probe(quick: bool) -> dict:
    """Build times and first-call latencies (package MPC default vs the raw loop), and simulate_batch vs simulate."""
    import perfect_control as pc
    from perfect_control.mpc.controller import MPC

    plants = dict(grid_plants(quick=False))
    cells = [("paper C (2, 4, 3), d = 3", 20), ("random (50, 10, 10), d = 1", 20), ("random (20, 30, 25), d = 4", 20)]
    cells += [] if quick else [("random (50, 10, 10), d = 1", 100)]
    if quick:
        cells = cells[:1]
    out = {"threads": os.environ.get("OPENBLAS_NUM_THREADS", "unset"), "cells": []}
    # once per process: numba's import and the compiled per-step kernels loaded from their cache (compiled on
    # the first run on a machine), paid by the first controller; measured apart so the cells below do not
    c, _ = pc.paper_example("C")
    t0 = time.perf_counter()
    MPC(c, 2, u_min=-0.05, u_max=0.05).control(np.ones(c.n), np.zeros((c.delay - 1, c.nu)))
    out["first controller"] = time.perf_counter() - t0
    for label, N in cells:
        plant = plants[label]
        x, up = np.ones(plant.n), np.zeros((plant.delay - 1, plant.nu))
        row = {"plant": label, "N": N}
        for name, build in (
            ("package", lambda p=plant, N=N: MPC(p, N, Q=1.0, R=R_WEIGHT, R_delta=0.0, u_min=-0.05, u_max=0.05)),
            ("raw", lambda p=plant, N=N: RawDaqpMPC(p.A, p.B, p.C, p.delay, N, R_WEIGHT, 0.05)),
        ):
            t0 = time.perf_counter()
            ctrl = build()
            t1 = time.perf_counter()
            ctrl.control(x, up)
            t2 = time.perf_counter()
            row[f"{name} build"], row[f"{name} first"] = t1 - t0, t2 - t1
        out["cells"].append(row)
    plant = plants["random (20, 30, 25), d = 4"]
    law = pc.PerfectControl(plant)
    sizes = [(16, 5)] if quick else [(256, 40), (1000, 200)]
    out["batch"] = [batch_against_loop(pc, plant, law, batch, steps, 3 if quick else 5) for batch, steps in sizes]
    return out


def batch_against_loop(pc, plant, law, batch: int, steps: int, rounds: int) -> dict:
    """Best of ``rounds`` of ``simulate_batch`` over ``batch`` seeded initial states and of a loop of
    ``simulate`` over the same runs (at most 3 rounds of a loop over more than 1e5 plant-steps, 2-3 s each),
    in two blocks each, batch, loop, batch, loop: a burst of load during one block leaves the other, and the
    rounds within a block run one after the other, as a benchmark of either alone would (rounds interleaved
    one by one left every batch round after a loop's, on cold caches: 2.95 ms instead of 1.9-2.4 ms)."""
    X0 = np.random.default_rng(2).standard_normal((batch, plant.n))
    y_ref = np.random.default_rng(3).standard_normal(plant.ny)
    runs = {
        "batch": (rounds, lambda: pc.simulate_batch(plant, law, X0, steps, y_ref=y_ref)),
        "loop": (min(rounds, 3) if batch * steps > 10**5 else rounds,
                 lambda: [pc.simulate(plant, law, x0, steps, y_ref=y_ref) for x0 in X0]),
    }  # fmt: skip
    times: dict[str, list[float]] = {name: [] for name in runs}
    for block in (0, 1):
        for name, (count, fn) in runs.items():
            for _ in range((count + 1) // 2 if block == 0 else count // 2):
                t0 = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t0)
    best = {name: min(ts) for name, ts in times.items()}
    u_b = pc.simulate_batch(plant, law, X0, steps, y_ref=y_ref).u
    u_l = np.stack([pc.simulate(plant, law, x0, steps, y_ref=y_ref).u for x0 in X0])
    return {"batch": batch, "steps": steps, "batch s": best["batch"], "loop s": best["loop"],
            "max du": float(np.max(np.abs(u_b - u_l)))}  # fmt: skip


def construction_in_subprocesses(quick: bool, log) -> list[dict]:
    """:func:`construction_probe` in fresh processes with OPENBLAS_NUM_THREADS unset and = 1."""
    code = (
        f"import json, sys; sys.path.insert(0, {str(HERE)!r}); import speed_grid; "
        f"print('JSON' + json.dumps(speed_grid.construction_probe({quick})))"
    )
    out = []
    for threads in (None, "1"):
        env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS",
                                                                  "MKL_NUM_THREADS")}  # fmt: skip
        if threads is not None:
            env["OPENBLAS_NUM_THREADS"] = threads
        log(f"  construction and first call, OPENBLAS_NUM_THREADS={threads or 'unset'}")
        proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=1800)
        line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("JSON")), None)
        if line is None:
            raise RuntimeError(f"construction probe failed: {proc.stderr[-2000:]}")
        out.append(json.loads(line[4:]))
    return out


# --------------------------------------------------------------------------- the run and its report
PACKAGE_MPC, PACKAGE_QP = "MPC default", "OneStepQP default"
RAW, BARE = "raw DAQP", {"mpc": "bare OSQP sparse", "one-step": "bare OSQP", "one-step bounded": "bare OSQP"}
#: Rows whose crash fails the run (the others are reported: a solver refusing a problem is a finding).
REQUIRED = {RAW, PACKAGE_MPC, PACKAGE_QP}


def run_grid(quick: bool, rounds: int | None = None, log=print) -> tuple[list[CellResult], list[dict]]:
    """Every cell of the grid (``quick``: two plants, N = 5 and 20, few steps), then the construction probes."""
    horizons = (5, 20) if quick else HORIZONS
    rounds = rounds or (2 if quick else 5)
    cells: list[CellResult] = []
    for label, plant in grid_plants(quick):
        big = plant.n * plant.nu >= 300
        steps = 6 if quick else (20 if big else 30)
        budget = 4.0 if quick else 90.0
        for N in horizons:
            # the largest condensed QPs (N nu >= 1000 inputs) get shorter episodes: the exact reference is dense
            n_steps = steps if quick or N * plant.nu < 1000 else 10
            cells.append(mpc_cell(label, plant, N, n_steps, rounds, budget, log))
            log(f"    ({cells[-1].seconds:.0f} s)")
        for bounded in (False, True):
            cells.append(one_step_cell(label, plant, bounded, 6 if quick else 60, rounds, budget, log))
            log(f"    ({cells[-1].seconds:.0f} s)")
    return cells, construction_in_subprocesses(quick, log)


def _ratio(a: RowResult, b: RowResult | None) -> float:
    if b is None or not (a.status == b.status == "ok") or not a.medians or not b.medians:
        return math.nan
    return a.step / b.step


def _best_peer(cell: CellResult) -> RowResult | None:
    """The faster of the raw DAQP and the bare OSQP rows among those that agree with the reference."""
    peers_ = [cell.rows[n] for n in (RAW, BARE[cell.kind]) if n in cell.rows and cell.rows[n].agrees]
    return min(peers_, key=lambda r: r.step) if peers_ else None


def _x(v: float) -> str:
    if not math.isfinite(v):
        return "—"
    return f"{v:,.0f}x" if v >= 100 else f"{v:.3g}x"


def _t(s: float) -> str:
    if not math.isfinite(s):
        return "—"
    for unit, scale in (("s", 1.0), ("ms", 1e-3), ("µs", 1e-6)):
        if s >= scale or unit == "µs":
            return f"{s / scale:.3g} {unit}"
    return f"{s:.3g} s"  # pragma: no cover


def _cell_text(cell: CellResult, row: str, against) -> str:
    r = cell.rows.get(row)
    if r is None or r.status != "ok":
        return "skipped" if r is not None and r.status == "skipped" else "error" if r is not None else "—"
    base = against(cell)
    text = _x(_ratio(r, base))
    if not r.agrees:
        text += " (**fails accuracy**)"
    return text


def _table(headers, rows) -> list[str]:
    out = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return out + [""]


def report_lines(cells: list[CellResult], probes: list[dict], info: dict[str, str], quick: bool) -> list[str]:
    """The Markdown section (its ``## `` heading first): ratio tables, accuracy, construction, first call, batch."""
    mpc = [c for c in cells if c.kind == "mpc"]
    labels = list(dict.fromkeys(c.plant for c in mpc))
    horizons = sorted({c.N for c in mpc})
    by = {(c.plant, c.N): c for c in mpc}
    threads = os.environ.get("OPENBLAS_NUM_THREADS", "unset")
    lines = [SECTION, ""]
    if quick:
        lines += ["**Smoke run (`--quick`)**: few steps and rounds; the figures only show that every row runs.", ""]
    lines += [
        f"Written by `python benchmarks/run.py --speed-grid` ({info.get('date', '')}, commit "
        f"{info.get('git commit', '?')}, {info.get('cpu', '?')}, {info.get('cores', '?')} cores shared with other "
        f"jobs, OPENBLAS_NUM_THREADS={threads}); see `benchmarks/speed_grid.py`. Cost Σ ||y||² + {R_WEIGHT:g} "
        "||u||² (`Q=1, R=1e-3, R_delta=0`), |u| ≤ bound calibrated per cell so that the applied input is at a "
        "bound in 55-78 % of the steps, closed loop from x = 0 driven by a seeded state disturbance. Time per "
        "closed-loop step: the best over rounds (rows interleaved; a row whose closed loop takes at most "
        f"{CHEAP_ROUND * 1e3:g} ms gets {CHEAP_ROUNDS_FACTOR}x the rounds, a row out of its budget fewer) of the "
        "median over the steps of a replay of the reference trajectory's arguments. Every row's own closed loop "
        "is checked in the same run against "
        "an exact reference (quadprog on the condensed QP built independently, polished and KKT-certified on "
        "its working set; for the one-step QP numpy's pinv, or bvls then quadprog with a box). A ratio "
        "`a/b` > 1 means the package is slower.",
        "",
        "Raw DAQP: `daqp.Model` set up once on the condensed QP (Hessian factorised once), `update(f=...)` and "
        "`solve()` per step, working set kept (`benchmarks/daqp_peer.py`). Bare OSQP: OSQP's own API on the "
        "package's sparse QP at the package's accurate settings (eps 1e-10, polishing). A peer that fails the "
        "accuracy check is not used as a yardstick.",
        "",
        "### MPC: package default over raw DAQP",
        "",
    ]
    hdr = ["plant (n, nu, ny), d"] + [f"N = {N}" for N in horizons]

    def grid(row, against):
        return [[lab] + [_cell_text(by[(lab, N)], row, against) if (lab, N) in by else "—" for N in horizons]
                for lab in labels]  # fmt: skip

    lines += _table(hdr, grid(PACKAGE_MPC, lambda c: c.rows.get(RAW)))
    lines += ["### MPC: package default over min(raw DAQP, bare sparse OSQP) (target ≤ 1.5x)", ""]
    lines += _table(hdr, grid(PACKAGE_MPC, _best_peer))
    lines += ['### MPC: package with `solver="qpsolvers:daqp"` over raw DAQP', ""]
    lines += _table(hdr, grid('MPC solver="qpsolvers:daqp"', lambda c: c.rows.get(RAW)))
    lines += ["### MPC: every row, with its accuracy", ""]
    detail = []
    for c in mpc:
        for r in c.rows.values():
            acc = "—" if not math.isfinite(r.max_du) else f"{r.max_du:.1e}" + ("" if r.agrees else " **FAIL**")
            detail.append((c.plant, c.N, f"{c.bound:.3g}", f"{c.share:.0%}", c.steps, r.name,
                           _t(r.step) if r.status == "ok" else r.status, _t(r.construction), _t(r.first_call),
                           acc, f"{r.tolerance:.0e}", f"{c.certificate:.0e}", r.note))  # fmt: skip
    lines += _table(("plant", "N", "bound", "active", "steps", "row", "time / step", "build", "first call",
                     "max \\|Δu\\|", "tol", "ref. KKT cert.", "note"), detail)  # fmt: skip
    for kind, title in (("one-step", "unbounded"), ("one-step bounded", "with a box |u| ≤ bound, lexicographic")):
        one = [c for c in cells if c.kind == kind]
        if not one:
            continue
        lines += [f"### One-step QP of eq. (12), {title}", ""]
        rows = []
        for c in one:
            raw, pkg = c.rows.get(RAW), c.rows.get(PACKAGE_QP)
            osq = c.rows.get('OneStepQP solver="osqp"')
            rows.append((c.plant, "—" if kind == "one-step" else f"{c.bound:.3g} ({c.share:.0%})",
                         *(_t(c.rows[n].step) if c.rows[n].status == "ok" else c.rows[n].status
                           for n in (RAW, BARE[kind], PACKAGE_QP, 'OneStepQP solver="osqp"')),
                         _x(_ratio(pkg, raw)), _x(_ratio(pkg, _best_peer(c))), _x(_ratio(osq, c.rows.get(BARE[kind]))),
                         "; ".join(f"{n}: {r.max_du:.0e}" + ("" if r.agrees else " **FAIL**") if r.status == "ok"
                                   else f"{n}: {r.status} ({r.note[:90]})" for n, r in c.rows.items()),
                         f"{next(iter(c.rows.values())).tolerance:.0e}"))  # fmt: skip
        lines += _table(("plant", "bound (active)", "raw DAQP", "bare OSQP", "OneStepQP default",
                         'OneStepQP "osqp"', "default / raw DAQP", "default / min(peers) (target ≤ 1.5x)",
                         '"osqp" / bare OSQP (target ≤ 1.5x)', "max \\|Δu\\| per row", "tol"), rows)  # fmt: skip
    lines += ["### Construction and first `control()` call (package `MPC` default against the raw DAQP loop)", ""]
    rows = []
    for p in probes:
        for c in p["cells"]:
            build = (_t(c["package build"]), _t(c["raw build"]), _x(c["package build"] / c["raw build"]))
            rows.append((p["threads"], c["plant"], c["N"], *build, _t(c["package first"]), _t(c["raw first"])))
    lines += _table(("OPENBLAS_NUM_THREADS", "plant", "N", "MPC build", "raw build (numpy condensing + DAQP setup)",
                     "build ratio", "MPC first call", "raw first call"), rows)  # fmt: skip
    once = ", ".join(f"{_t(p['first controller'])} (OPENBLAS_NUM_THREADS {p['threads']})" for p in probes)
    lines += [f"Once per process, before these rows: numba's import and the compiled per-step kernels loaded from "
              f"their on-disk cache, paid by the first controller built and called: {once}. (On a machine's first "
              "run the kernels are compiled instead, a few seconds, once.)", ""]  # fmt: skip
    lines += ["### `simulate_batch` against a loop of `simulate` (law, random (20, 30, 25), d = 4; target ≥ 50x)", ""]
    rows = [(p["threads"], f"{b['batch']} x {b['steps']}", _t(b["batch s"]), _t(b["loop s"]),
             _x(b["loop s"] / b["batch s"]), f"{b['max du']:.0e}") for p in probes for b in p["batch"]]  # fmt: skip
    lines += _table(("OPENBLAS_NUM_THREADS", "runs x steps", "simulate_batch", "loop of simulate", "loop / batch",
                     "max \\|Δu\\|"), rows)  # fmt: skip
    lines += ["Tolerances (max |Δu| relative to max(1, max |u_ref|)):", ""]
    lines += [f"- {k}: {v:.0e} — {why}" for k, (v, why) in TOLERANCES.items()]
    lines += [f"- exact MPC reference: KKT certificate ≤ {1e-9:.0e} at every step, or the run stops", ""]
    lines += [f"Wall time of the grid: {sum(c.seconds for c in cells):.0f} s.", ""]
    return lines


def failures(cells: list[CellResult]) -> list[str]:
    """Rows that fail the run.

    A row that runs and disagrees with the reference beyond its tolerance (the bare OSQP loops, which have
    no accuracy checks, are reported only), a crash of the raw DAQP peer where the package's default
    succeeds, and a crash of the package's default where the raw DAQP peer succeeds. A cell where both
    crash is reported (a problem no one here solves), not failed.
    """
    bad = []
    for c in cells:
        pkg = c.rows.get(PACKAGE_MPC if c.kind == "mpc" else PACKAGE_QP)
        raw = c.rows.get(RAW)
        for r in c.rows.values():
            where = f"{c.kind} {c.plant} N={c.N}: {r.name}"
            if r.status == "ok" and not r.agrees and r.name != BARE[c.kind]:
                bad.append(f"{where}: max |du| {r.max_du:.2e} > {r.tolerance:.0e}")
            elif r.status == "error" and r.name in REQUIRED:
                other = raw if r is pkg else pkg
                if other is not None and other.status == "ok":
                    bad.append(f"{where}: {r.note}")
    return bad


def write_section(path: Path, lines: list[str]) -> None:
    """Put ``lines`` (a ``## `` section) into the report at ``path``, replacing the section of the same heading."""
    try:
        old = path.read_text(encoding="utf-8").splitlines()
    except OSError:
        old = ["# Benchmark results", ""]
    if SECTION in old:
        start = old.index(SECTION)
        end = next((i for i in range(start + 1, len(old)) if old[i].startswith("## ")), len(old))
        new = old[:start] + lines + old[end:]
    else:
        new = old + ([""] if old and old[-1].strip() else []) + lines
    from perfect_control.io.atomic import atomic_write

    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as fh:  # an interrupted run leaves the last report
        fh.write("\n".join(new).rstrip("\n") + "\n")


def main(quick: bool, out: Path, rounds: int | None, info: dict[str, str], log=print) -> int:
    cells, probes = run_grid(quick, rounds, log)
    write_section(out, report_lines(cells, probes, info, quick))
    log(f"wrote the section {SECTION!r} into {out}")
    bad = failures(cells)
    for b in bad:
        log(f"FAILED: {b}")
    return 1 if bad else 0
