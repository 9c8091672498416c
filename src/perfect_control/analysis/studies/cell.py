"""One cell of a study: build its plant and controller, run it, reduce it to a row of metrics.

A closed-loop cell (``mode = "closed-loop"``)
    The controller is built on the *model* (the cell's plant) and runs on the
    *true* plant: the model with a relative error ``mismatch`` (``A_true = A (I +
    eps E_A)``, ``B_true = (I + eps E_B) B``, ``E`` Gaussian scaled to unit spectral
    norm, so ``||A_true - A|| <= eps ||A||`` and ``rank B`` is kept), a state
    disturbance ``w(k) ~ N(0, disturbance^2)`` and a measurement noise: the
    controller sees ``x(k) + v(k)``, ``v ~ N(0, noise^2)``. The law runs the same
    loop (same draws) for the reference cost. The agreement with the law is
    measured by :func:`~perfect_control.analysis.agreement.compare_at_states`
    at the states the controller saw, with the answers it gave (replayed, not
    solved again): ``du`` split into ``ker(CB)`` / ``range(CB^T)``, the cost
    difference, the verdict, the solver's statuses.
A per-state cell (``mode = "states"``)
    ``states`` random questions ``(x, u_past, y_ref)`` asked of the controller
    and of the law (``compare_at_states``); closed-loop metrics are NaN.

Random draws come from streams seeded by the cell's seed and its plant, not its
controller, so every controller of one plant, scenario and seed meets the
same initial state, reference, disturbance, noise and model error.

Controllers are built inside the worker that runs the cell. A pristine
controller per (plant, controller) definition is kept in a small LRU cache
of the process (:data:`CACHE_SIZE`), and each cell runs on a deep copy of it: the copy
costs a fraction of the construction (no CasADi model, no QP assembly) and
starts from the same state as a fresh controller (no warm start carried from
another cell), so a cell's row does not depend on which worker ran it or what
ran before.
"""

from __future__ import annotations

import copy
import hashlib
import os
import socket
import time
import traceback
from collections import OrderedDict
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ...core import random_plants
from ...core.examples import paper_example
from ...core.law import PerfectControl
from ...core.plant import Plant
from ...core.simulate import simulate
from ..agreement import compare_at_states
from ..mismatch import linear_feedback, spectral_radius
from .spec import canonical_json, cell_id, controller_label

__all__ = ["run_cell", "run_batch", "rerun_cell", "build_plant", "build_controller", "clear_cache", "CACHE_SIZE"]

#: Pristine controllers (and plants) kept per worker process.
CACHE_SIZE = 64

_controllers: OrderedDict[str, Any] = OrderedDict()
_plants: OrderedDict[str, tuple[Plant, np.ndarray | None]] = OrderedDict()


def clear_cache() -> None:
    """Forget the cached plants and controllers of this process."""
    _controllers.clear()
    _plants.clear()


def _remember(cache: OrderedDict, key: str, value: Any) -> Any:
    cache[key] = value
    cache.move_to_end(key)
    while len(cache) > CACHE_SIZE:
        cache.popitem(last=False)
    return value


# ------------------------------------------------------------------ plants and controllers
def build_plant(p: Mapping[str, Any]) -> tuple[Plant, np.ndarray | None]:
    """The plant of a plant definition, and its own initial state (examples and files) or ``None``."""
    key = canonical_json(p)
    if key in _plants:
        _plants.move_to_end(key)
        return _plants[key]
    if p["kind"] == "example":
        plant, x0 = paper_example(p["name"])
    elif p["kind"] == "file":
        from ...io.plant_files import load_plant

        spec = load_plant(p["path"])
        digest = hashlib.sha256(Path(p["path"]).read_bytes()).hexdigest()
        if digest != p["sha256"]:
            raise ValueError(f"plant file {p['path']} changed since the study was expanded (content hash differs).")
        plant, x0 = spec.plant, np.array(spec.x0)
    else:
        rng = np.random.default_rng([p["seed"], p["index"]])
        n, nu, ny, d = p["n"], p["nu"], p["ny"], p["delay"]
        rho = p["spectral_radius"]
        if p["family"] == "theorem":
            plant = random_plants.random_plant(rng, n, nu, ny, d, spectral_radius=rho)
        elif p["family"] == "rank_deficient":
            r = p.get("rank", min(n, nu, ny) - 1)
            plant = random_plants.random_plant(rng, n, nu, ny, d, rank_B=r, spectral_radius=rho)
        else:
            plant = random_plants.random_plant(rng, n, nu, ny, d, p.get("rank_B"), p.get("rank_C"), rho)
        x0 = None
    return _remember(_plants, key, (plant, x0))


def _make(plant: Plant, c: Mapping[str, Any]):
    kind = c["kind"]
    if kind == "law":
        return PerfectControl(plant, inverse=c["inverse"])
    if kind == "qp":
        from ...qp.one_step import OneStepQP

        extra = {} if c.get("eps") is None else {"eps": c["eps"]}
        return OneStepQP(plant, c["formulation"], c["solver"], c.get("u_min"), c.get("u_max"), keep_history=False,
                         **extra)
    from ...mpc.controller import MPC

    keys = ("Q", "R", "R_delta", "u_min", "u_max", "du_min", "du_max", "y_min", "y_max")
    return MPC(plant, c["horizon"], **{k: c.get(k) for k in keys}, formulation=c["formulation"], solver=c["solver"])


def build_controller(plant: Plant, plant_def: Mapping[str, Any], c: Mapping[str, Any]) -> tuple[Any, bool]:
    """A fresh controller for a cell, and whether it came from the cache (a copy of a pristine one)."""
    key = canonical_json([plant_def, c])
    hit = key in _controllers
    if hit:
        _controllers.move_to_end(key)
    else:
        _remember(_controllers, key, _make(plant, c))
    return copy.deepcopy(_controllers[key]), hit


# ------------------------------------------------------------------ scenario draws
def _stream(seed: int, plant_def: Mapping[str, Any], which: int) -> np.random.Generator:
    key = {k: v for k, v in plant_def.items() if k != "path"}
    h = int(hashlib.sha256(canonical_json(key).encode()).hexdigest()[:15], 16)
    return np.random.default_rng([seed, h, which])


def _unit(rng: np.random.Generator, shape) -> np.ndarray:
    E = rng.standard_normal(shape)
    return E / max(np.linalg.norm(E, 2), 1e-300)


def _true_plant(model: Plant, eps: float, rng: np.random.Generator) -> Plant:
    if eps == 0:
        return model
    n = model.n
    EA, EB = _unit(rng, (n, n)), _unit(rng, (n, n))
    return Plant(model.A @ (np.eye(n) + eps * EA), (np.eye(n) + eps * EB) @ model.B, model.C, model.delay,
                 dt=model.dt, name=f"{model.name} (mismatch {eps:g})")


def _vector(value, size: int, rng: np.random.Generator, scale: float, own: np.ndarray | None, what: str):
    if value == "random":
        return scale * rng.standard_normal(size)
    if value == "plant":
        if own is None:
            raise ValueError(f"{what} = 'plant' needs a plant with its own x0 (an example or a file).")
        return np.array(own, dtype=float)
    v = np.broadcast_to(np.asarray(value, dtype=float), (size,)) if np.ndim(value) == 0 else np.asarray(value, float)
    if v.shape != (size,):
        raise ValueError(f"{what} has {v.size} entries; the plant needs {size}.")
    return np.array(v)


# ------------------------------------------------------------------ the closed loop
class _Halt(Exception):
    """Ends the closed loop after the controller raised (the error is kept by the recorder)."""


class _Recorder:
    """Asks the controller with the measured state ``x + v(k)``; keeps questions, answers, times, records."""

    def __init__(self, controller: Any, noise: np.ndarray | None) -> None:
        self.controller, self.noise = controller, noise
        self.questions: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.answers: list[np.ndarray] = []
        self.records: list[Any] = []
        self.times: list[float] = []
        self.states: list[np.ndarray] = []
        self.error: BaseException | None = None
        self.outputs: np.ndarray | None = None  # y(0..steps) of a finished run

    def control(self, x, u_past, y_ref):
        k = len(self.answers)
        seen = x + self.noise[k] if self.noise is not None else np.array(x)
        q = (seen, np.array(u_past), np.array(y_ref))
        self.questions.append(q)
        self.states.append(np.array(x))
        t0 = time.perf_counter()
        try:
            u = self.controller.control(*(np.array(a) for a in q))
        except Exception as exc:  # noqa: BLE001 - a cell records any controller error
            self.error = exc
            self.records.append(getattr(exc, "record", None))
            raise _Halt from exc
        self.times.append(time.perf_counter() - t0)
        self.records.append(getattr(self.controller, "last_record", None))
        self.answers.append(np.array(u, dtype=float))
        return u


class _Replay:
    """Gives back a recorded run's answers in order (and its records), raising its error at the end."""

    def __init__(self, rec: _Recorder) -> None:
        self._rec, self._i, self.last_record = rec, 0, None

    def control(self, x, u_past, y_ref):
        i, self._i = self._i, self._i + 1
        self.last_record = self._rec.records[i] if i < len(self._rec.records) else None
        if i >= len(self._rec.answers):
            raise self._rec.error
        return self._rec.answers[i]


def _run_loop(true_plant, controller, x0, steps, y_ref, w, v) -> _Recorder:
    rec = _Recorder(controller, v)
    rec.outputs = None
    try:
        rec.outputs = simulate(true_plant, rec, x0, steps, y_ref=y_ref, disturbance=w).y
    except _Halt:
        pass
    return rec


def _loop_metrics(model: Plant, rec: _Recorder, y_ref: np.ndarray, steps: int, settle_tol: float):
    """Cost from k = d, energy, peak input, settling step of a (possibly shortened) run."""
    d = model.delay
    k = len(rec.answers)
    if k == 0:
        return {"cost": np.nan, "energy": np.nan, "peak_u": np.nan, "settling_step": np.nan}
    u = np.array(rec.answers)
    # y(0..steps) of a finished run, else y(0..k-1) of the states the controller acted on
    y = rec.outputs if rec.outputs is not None else np.array(rec.states) @ model.C.T
    with np.errstate(over="ignore", invalid="ignore"):
        cost = float(np.sum((y[d:] - y_ref) ** 2)) if len(y) > d else np.nan
    final = y[-1]
    dev = np.max(np.abs(y - final), axis=1)
    scale = max(1.0, float(np.max(np.abs(y))))
    moving = np.nonzero(dev > settle_tol * scale)[0]
    settle = 0 if moving.size == 0 else int(moving[-1]) + 1
    complete = k == steps and rec.error is None
    return {
        "cost": cost,
        "energy": float(np.sum(u**2)),
        "peak_u": float(np.max(np.abs(u))),
        "settling_step": float(settle) if complete and settle < len(y) - 1 else np.nan,
    }


def _bound_violation(u: np.ndarray, c: Mapping[str, Any]) -> float:
    if u.size == 0:
        return np.nan
    worst = 0.0
    if c.get("u_max") is not None:
        worst = max(worst, float(np.max(u - np.asarray(c["u_max"]))))
    if c.get("u_min") is not None:
        worst = max(worst, float(np.max(np.asarray(c["u_min"]) - u)))
    return worst


def _spectral_radius(law: PerfectControl, true_plant: Plant) -> tuple[float, float]:
    nominal = float(np.max(np.abs(law.closed_loop_poles())))
    return nominal, spectral_radius(linear_feedback(law), true_plant)


# ------------------------------------------------------------------ the cell
def _describe(definition: Mapping[str, Any]) -> dict[str, Any]:
    """The readable input columns of a row (the full definition is in ``definition``)."""
    p, c, s = definition["plant"], definition["controller"], definition["scenario"]
    return {
        "cell_id": cell_id(definition),
        "definition": canonical_json(definition),
        "plant_kind": p["kind"],
        "plant": p.get("family", p.get("name", "")),
        "plant_index": int(p.get("index", -1)),
        "controller": controller_label(c),
        "controller_kind": c["kind"],
        "solver": c.get("solver", "") if c["kind"] != "law" else "",
        "formulation": c.get("formulation", "") if c["kind"] != "law" else c.get("inverse", ""),
        "horizon": int(c.get("horizon") or 0),
        "scenario": s["name"],
        "mode": s["mode"],
        "mismatch": float(s["mismatch"]),
        "noise": float(s["noise"]),
        "disturbance": float(s["disturbance"]),
        "seed": int(definition["seed"]),
        "steps": int(s["steps"]),
    }


def run_cell(definition: Mapping[str, Any]) -> dict[str, Any]:
    """Run one cell and return its row (see :data:`~perfect_control.analysis.studies.store.COLUMNS`).

    Never raises for a problem of the cell itself: an error is recorded in the row
    (``status = "error"``, ``error`` = type, message and the last traceback line).
    """
    t_cell = time.perf_counter()
    row: dict[str, Any] = _describe(definition)
    row.update(status="ok", error="", worker=f"{socket.gethostname()}:{os.getpid()}")
    try:
        row.update(_measure(definition))
    except Exception as exc:  # noqa: BLE001 - a study survives any cell
        where = traceback.extract_tb(exc.__traceback__)[-1]
        row.update(status="error", error=f"{type(exc).__name__}: {exc} [{os.path.basename(where.filename)}:"
                                         f"{where.lineno}]")
    row["cell_time"] = time.perf_counter() - t_cell
    return row


def _measure(definition: Mapping[str, Any]) -> dict[str, Any]:
    p, c, s, seed = definition["plant"], definition["controller"], definition["scenario"], definition["seed"]
    model, own_x0 = build_plant(p)
    out: dict[str, Any] = {"n": model.n, "nu": model.nu, "ny": model.ny, "delay": model.delay,
                           "rank_B": int(np.linalg.matrix_rank(model.B))}
    t0 = time.perf_counter()
    controller, hit = build_controller(model, p, c)
    out.update(build_time=time.perf_counter() - t0, cache_hit=hit)
    law = PerfectControl(model)
    true_plant = _true_plant(model, s["mismatch"], _stream(seed, p, 4))
    out["spectral_radius"], out["spectral_radius_true"] = _spectral_radius(law, true_plant)
    if s["mode"] == "states":
        rng = _stream(seed, p, 5)
        qs = [(s["x0_scale"] * rng.standard_normal(model.n),
               rng.standard_normal((model.delay - 1, model.nu)),
               _vector(s["y_ref"], model.ny, rng, s["y_ref_scale"], None, "y_ref")) for _ in range(s["states"])]
        t0 = time.perf_counter()
        report = compare_at_states(model, {"c": controller}, qs)
        elapsed = time.perf_counter() - t0
        agreement = report.rows[0]
        out.update(_agreement_columns(agreement, report, []))
        out.update(time_per_step=elapsed / len(qs), cost=np.nan, cost_law=np.nan, energy=np.nan, peak_u=np.nan,
                   settling_step=np.nan, bound_violation=np.nan)
        return out
    steps = s["steps"]
    x0 = _vector(s["x0"], model.n, _stream(seed, p, 0), s["x0_scale"], own_x0, "x0")
    y_ref = _vector(s["y_ref"], model.ny, _stream(seed, p, 1), s["y_ref_scale"], None, "y_ref")
    w = s["disturbance"] * _stream(seed, p, 2).standard_normal((steps, model.n)) if s["disturbance"] else None
    v = s["noise"] * _stream(seed, p, 3).standard_normal((steps, model.n)) if s["noise"] else None
    rec = _run_loop(true_plant, controller, x0, steps, y_ref, w, v)
    law_rec = rec if c["kind"] == "law" and c["inverse"] == "pinv" else _run_loop(true_plant, law, x0, steps, y_ref,
                                                                                   w, v)
    out.update(_loop_metrics(model, rec, y_ref, steps, s["settle_tol"]))
    out["cost_law"] = _loop_metrics(model, law_rec, y_ref, steps, s["settle_tol"])["cost"]
    out["bound_violation"] = _bound_violation(np.array(rec.answers).reshape(-1, model.nu), c)
    out["time_per_step"] = float(np.mean(rec.times)) if rec.times else np.nan
    report = compare_at_states(model, {"c": _Replay(rec)}, rec.questions)
    out.update(_agreement_columns(report.rows[0], report, rec.records))
    return out


def _agreement_columns(a, report, records) -> dict[str, Any]:
    estimates = [getattr(r, "error_estimate", np.nan) for r in records if r is not None]
    estimates = [e for e in estimates if np.isfinite(e)]
    return {
        "rank_CB": int(report.rank_CB),
        "verdict": a.verdict,
        "compared_steps": int(a.steps),
        "max_du": a.max_du,
        "max_du_kernel": a.max_du_kernel,
        "max_du_range": a.max_du_range,
        "max_dy": a.max_dy,
        "cost_difference": a.cost_difference,
        "max_u_law": a.max_u_law,
        "max_r": a.max_r,
        "solver_status": a.status,
        "iterations": float(a.iterations) if a.iterations is not None else np.nan,
        "error_estimate": float(max(estimates)) if estimates else np.nan,
        "failed_step": float(a.failed_step) if a.failed_step is not None else np.nan,
        "message": a.message,
    }


def run_batch(definitions: list[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Run cells one after the other in this process (one task of a parallel run)."""
    return [run_cell(d) for d in definitions]


def rerun_cell(row: Mapping[str, Any]) -> dict[str, Any]:
    """Run the cell of a result row again, alone, from the row's ``definition`` column.

    The new row equals the stored one in every column but the timings (and ``worker``, ``cache_hit``).
    """
    import json

    definition = json.loads(row["definition"]) if isinstance(row["definition"], str) else row["definition"]
    return run_cell(definition)

