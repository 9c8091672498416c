"""The rule of ``MPC(..., formulation="auto")`` against measurement: model's prediction vs time per step.

    python benchmarks/auto_formulation.py [--rounds R] [--quick]

For each grid point (the paper's example C at N = 5, 20, 50; OSQP's quadcopter at
N = 10, 20; a seeded random plant n = 20, nu = 30, ny = 25, d = 4 at N = 5, 20)
it builds the MPC with ``formulation="condensed"`` and ``"sparse"``, runs the same
closed loop with each (a seeded state disturbance large enough that the bounds
are active), and measures the wall time of each ``control`` call. Rounds
alternate the two formulations; the table gives the median over rounds of the
mean time per step (the first step, which also builds OSQP's factorisation
cache, excluded), the mean OSQP iterations per step, the cost model of
:func:`perfect_control.mpc.formulation.formulation_costs` for each, and which
formulation the model and the measurement pick. The last column says whether
the model's pick is the faster one or within 20 % of it.

Nothing here asserts a timing; ``tests/test_mpc_formulation.py`` asserts the
model's choices.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

import perfect_control as pc
from perfect_control.core.random_plants import random_plant
from perfect_control.mpc.controller import MPC
from perfect_control.mpc.examples import osqp_quadcopter
from perfect_control.mpc.formulation import formulation_costs

U_BOUND = 0.05
R_WEIGHT = 1e-3


class Timed:
    """Wraps a controller: the wall time and OSQP iterations of each ``control`` call."""

    def __init__(self, mpc: MPC) -> None:
        self.mpc = mpc
        self.preview = mpc.preview
        self.times: list[float] = []
        self.iterations: list[int] = []

    def control(self, x, u_past, y_ref):
        t0 = time.perf_counter()
        u = self.mpc.control(x, u_past, y_ref)
        self.times.append(time.perf_counter() - t0)
        self.iterations.append(self.mpc.last_record.iterations or 0)
        return u


def grid(quick: bool):
    """``(label, plant, settings, x0, y_ref, disturbance, steps)`` per grid point."""
    plant_c, x0_c = pc.paper_example("C")
    box = {"Q": 1.0, "R": R_WEIGHT, "R_delta": 0.0, "u_min": -U_BOUND, "u_max": U_BOUND}
    rng = np.random.default_rng(4)
    w_c = 6.0 * rng.standard_normal((40, plant_c.n))
    for N in (5, 20, 50):
        yield f"example C, N = {N}", plant_c, {**box, "horizon": N}, np.asarray(x0_c, float), None, w_c, 40
    quad = osqp_quadcopter()
    for N in (10, 20):
        settings = {**quad.settings, "horizon": N}
        yield f"quadcopter, N = {N}", quad.plant, settings, quad.x0, quad.y_ref, None, 20
    big = random_plant(np.random.default_rng(20240606), 20, 30, 25, delay=4)
    rng = np.random.default_rng(4)
    for N, steps in ((5, 10), (20, 3)):
        if quick and N > 5:
            continue
        w = 0.05 * rng.standard_normal((steps, big.n))
        yield f"random 20/30/25, N = {N}", big, {**box, "horizon": N}, np.zeros(big.n), None, w, steps


def measure(plant, settings, x0, y_ref, w, steps, rounds: int) -> dict[str, dict]:
    out: dict[str, dict] = {}
    built = {f: MPC(plant, **{**settings, "formulation": f}) for f in ("condensed", "sparse")}
    per_round: dict[str, list[float]] = {f: [] for f in built}
    iters: dict[str, list[float]] = {f: [] for f in built}
    # Long steps (a second and more) are measured once.
    for r in range(rounds):
        order = list(built) if r % 2 == 0 else list(built)[::-1]
        for f in order:
            if r > 0 and per_round[f] and per_round[f][0] > 0.5:
                continue
            ctrl = Timed(built[f])
            built[f].reset()
            pc.simulate(plant, ctrl, x0, steps, y_ref=y_ref, disturbance=w)
            per_round[f].append(float(np.mean(ctrl.times[1:])))
            iters[f].append(float(np.mean(ctrl.iterations[1:])))
    for f, mpc in built.items():
        out[f] = {"time": statistics.median(per_round[f]), "iterations": statistics.median(iters[f]), "mpc": mpc}
    return out


def _fmt(t: float) -> str:
    return f"{t * 1e6:.0f} µs" if t < 1e-3 else (f"{t * 1e3:.1f} ms" if t < 1 else f"{t:.2f} s")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="one round, the random plant at N = 5 only")
    args = parser.parse_args(argv)
    rounds = 1 if args.quick else args.rounds
    print(
        "| grid point | condensed: measured | condensed: model | sparse: measured | sparse: model "
        "| iterations c / s | measured picks | model picks | old rule picks | model within 20 %? |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    ok = True
    for label, plant, settings, x0, y_ref, w, steps in grid(args.quick):
        m = measure(plant, settings, x0, y_ref, w, steps, rounds)
        mpc = m["sparse"]["mpc"]
        costs = formulation_costs(plant, settings["horizon"], mpc.weights, mpc.bounds, full=True)
        model_pick = min(costs, key=lambda f: (costs[f], f != "condensed"))
        fast = min(m, key=lambda f: m[f]["time"])
        within = m[model_pick]["time"] <= 1.2 * m[fast]["time"]
        ok &= within
        c, s = m["condensed"]["mpc"].qp.problem, mpc.qp.problem
        old = "condensed" if c.P.nnz + c.A.nnz <= s.P.nnz + s.A.nnz else "sparse"
        print(
            f"| {label} | {_fmt(m['condensed']['time'])} | {_fmt(costs['condensed'])} "
            f"| {_fmt(m['sparse']['time'])} | {_fmt(costs['sparse'])} "
            f"| {m['condensed']['iterations']:.0f} / {m['sparse']['iterations']:.0f} | {fast} | {model_pick} "
            f"| {old} | {'yes' if within else '**no**'} |",
            flush=True,
        )
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
