"""The study engine: definitions and cell ids, one cell's row, the results folder, the engines, resume.

Small studies only (law and one-step QP cells on plants with n <= 3): the big studies are
opt-in (``-m slow``, and ``benchmarks/study_throughput.py``).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from perfect_control.analysis.studies import (
    RUN_COLUMNS,
    Study,
    StudyError,
    StudyInterrupted,
    load_study,
    read_results,
    rerun_cell,
    run_cell,
    run_study,
    store,
)
from perfect_control.analysis.studies import cell as cell_module
from perfect_control.analysis.studies import engine as engine_module
from perfect_control.analysis.studies.engine import batches
from perfect_control.analysis.studies.summary import summarize
from perfect_control.cli.main import main

pytest.importorskip("pyarrow")


def small(count: int = 4, *, controllers=None, scenarios=None, seeds=(0,), steps: int = 8) -> dict:
    return {
        "study": {"name": "small", "steps": steps, "seeds": list(seeds)},
        "plants": [
            {
                "kind": "random",
                "family": "rank_deficient",
                "count": count,
                "seed": 7,
                "n": [2, 3],
                "nu": [2, 3],
                "ny": [2, 3],
                "delay": [1, 2],
                "spectral_radius": [0.5, 1.1],
            }
        ],
        "controllers": controllers or [{"kind": "law"}, {"kind": "qp", "solver": "osqp"}],
        "scenarios": scenarios or [{"name": "mm", "mismatch": [0.0, 0.05]}],
    }


def _cell_rows(frame) -> pd.DataFrame:
    return frame.drop(columns=list(RUN_COLUMNS)).sort_values("cell_id").reset_index(drop=True)


def _toml(path: Path, data: dict) -> Path:
    """A study as a TOML file (only the value types the small studies use)."""

    def value(v):
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    lines = ["[study]"] + [f"{k} = {value(v)}" for k, v in data["study"].items()]
    for table in ("plants", "controllers", "scenarios"):
        for item in data.get(table, []):
            lines += ["", f"[[{table}]]"] + [f"{k} = {value(v)}" for k, v in item.items()]
    if data.get("tolerances"):
        lines += ["", "[tolerances]"] + [f"{k} = {value(v)}" for k, v in data["tolerances"].items()]
    path.write_text("\n".join(lines) + "\n")
    return path


# ------------------------------------------------------------------ definitions
def test_a_study_expands_its_sweeps_and_families_into_cells_with_stable_distinct_ids():
    study = Study.from_dict(
        small(5, controllers=[{"kind": "law"}, {"kind": "mpc", "horizon": [2, 4], "R": 1e-3}], seeds=(0, 1))
    )
    cells = study.cells()
    assert len(cells) == len(study) == 5 * 3 * 2 * 2
    assert len({c.id for c in cells}) == len(cells)
    assert [
        c.id
        for c in Study.from_dict(
            small(5, controllers=[{"kind": "law"}, {"kind": "mpc", "horizon": [2, 4], "R": 1e-3}], seeds=(0, 1))
        ).cells()
    ] == [c.id for c in cells]
    # plant-major: the cells of one plant follow each other
    keys = [c.plant_key for c in cells]
    assert keys == sorted(keys, key=keys.index)
    assert sorted({c.definition["controller"].get("horizon") for c in cells}, key=str) == [2, 4, None]
    # the sizes drawn per plant lie in their ranges and satisfy the family
    for p in study.plants:
        assert 2 <= p["n"] <= 3 and 1 <= p["delay"] <= 2 and 0.5 <= p["spectral_radius"] <= 1.1
        assert min(p["n"], p["nu"], p["ny"]) >= 2


def test_a_plant_file_enters_the_id_by_its_content_not_its_place(tmp_path):
    plant = tmp_path / "a" / "plant.toml"
    plant.parent.mkdir()
    text = "A = [[0.5, 0.1], [0.0, 0.3]]\nB = [[1.0, 0.0], [0.0, 1.0]]\nC = [[1.0, 0.0], [0.0, 1.0]]\ndelay = 2\n"
    plant.write_text(text)
    other = tmp_path / "b" / "plant.toml"
    other.parent.mkdir()
    other.write_text(text)
    data = small(1)
    ids = []
    for folder in ("a", "b"):
        data["plants"] = [{"kind": "file", "path": "plant.toml"}]
        ids.append([c.id for c in Study.from_dict(data, base_dir=tmp_path / folder).cells()])
    assert ids[0] == ids[1]
    other.write_text(text.replace("0.3", "0.4"))
    changed = [c.id for c in Study.from_dict(data, base_dir=tmp_path / "b").cells()]
    assert set(changed).isdisjoint(ids[0])
    rows = [run_cell(c.definition) for c in Study.from_dict(data, base_dir=tmp_path / "b").cells()]
    assert {r["status"] for r in rows} == {"ok"} and rows[0]["n"] == 2


@pytest.mark.parametrize(
    ("change", "field"),
    [
        (lambda d: d["controllers"].append({"kind": "pid"}), "controllers[2].kind"),
        (lambda d: d["controllers"].append({"kind": "mpc", "horizon": 0}), "controllers[2].horizon"),
        (lambda d: d["controllers"].append({"kind": "qp", "solvr": "osqp"}), "controllers[2].solvr"),
        (lambda d: d["plants"][0].update(family="chaotic"), "plants[0].family"),
        (lambda d: d["plants"][0].update(n=[3, 2]), "plants[0].n"),
        (lambda d: d["plants"][0].update(family="theorem", n=3, nu=2), "plants[0] (plant 0)"),
        (lambda d: d["scenarios"][0].update(noise=-1.0), "scenarios[0].noise"),
        (lambda d: d["scenarios"][0].update(mode="open-loop"), "scenarios[0].mode"),
        (lambda d: d["study"].update(seeds=[]), "study.seeds"),
        (lambda d: d.update(extra={}), "extra"),
        (lambda d: d["controllers"].append({"kind": "law"}), "controllers"),
    ],
)
def test_a_bad_study_names_its_field(change, field):
    data = small()
    change(data)
    with pytest.raises(StudyError) as info:
        Study.from_dict(data, source="s.toml")
    assert info.value.where == field
    assert str(info.value).startswith("s.toml: ")


def test_batches_cut_only_between_plants():
    cells = Study.from_dict(small(6)).cells()  # 4 cells per plant
    got = list(batches(cells, 6))
    assert [c for b in got for c in b] == cells
    for b in got:
        assert len(b) in (8, 4) or b is got[-1]
        assert b[-1] is cells[-1] or b[-1].plant_key != cells[cells.index(b[-1]) + 1].plant_key


# ------------------------------------------------------------------ one cell
def test_a_cell_row_measures_the_loop_and_the_agreement_and_reruns_to_the_same_row():
    cells = Study.from_dict(small(2)).cells()
    rows = [run_cell(c.definition) for c in cells]
    frame = pd.DataFrame(rows)
    assert (frame["status"] == "ok").all()
    law, qp = frame[frame["controller"] == "law"], frame[frame["controller"] == "qp:min-norm:osqp"]
    assert (law["max_du"] == 0).all() and (law["verdict"] == "agrees").all()
    assert (qp["max_du_range"] <= 1e-7 + 1e-9 * qp["max_u_law"]).all()
    assert (qp["solver_status"].str.startswith("solved")).all()
    # every controller of a plant, scenario and seed meets the same draws: the same law cost
    assert frame.groupby(["plant_index", "mismatch"])["cost_law"].nunique().max() == 1
    assert np.allclose(law["cost"], law["cost_law"])
    # mismatch moves the true closed loop, not the model's
    nominal, moved = frame[frame["mismatch"] == 0], frame[frame["mismatch"] > 0]
    assert (nominal["spectral_radius"] == nominal["spectral_radius_true"]).all()
    assert (moved["spectral_radius"] != moved["spectral_radius_true"]).all()
    assert set(frame["cell_id"]) == {c.id for c in cells}
    cell_module.clear_cache()
    again = pd.DataFrame([rerun_cell(r) for r in rows])
    pd.testing.assert_frame_equal(_cell_rows(frame), _cell_rows(again))


def test_a_cell_that_raises_is_recorded_with_its_error():
    # MPC without input weights on a rank-deficient plant: the minimiser is not unique, MPC refuses
    data = small(1, controllers=[{"kind": "mpc", "horizon": 2, "R": 0.0, "R_delta": 0.0}])
    row = run_cell(Study.from_dict(data).cells()[0].definition)
    assert row["status"] == "error"
    assert "Error" in row["error"] and row["cell_id"]


def test_a_per_state_cell_compares_at_random_states():
    data = small(1, scenarios=[{"name": "st", "mode": "states", "states": 6}])
    rows = [run_cell(c.definition) for c in Study.from_dict(data).cells()]
    assert [r["compared_steps"] for r in rows] == [6, 6]
    assert all(np.isnan(r["cost"]) for r in rows) and rows[1]["max_du_range"] < 1e-7


# ------------------------------------------------------------------ the results folder
def test_a_part_is_whole_or_absent_and_reading_counts_each_cell_once(tmp_path, monkeypatch):
    rows = [run_cell(c.definition) for c in Study.from_dict(small(1)).cells()]
    store.write_part(tmp_path, rows, "parquet", seq=0)
    store.write_part(tmp_path, rows[:2], "csv", seq=1)  # the same cells again, another format

    def broken(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(store.os, "replace", broken)
    with pytest.raises(OSError):
        store.write_part(tmp_path, rows, "parquet", seq=2)
    monkeypatch.undo()
    assert len(store.part_files(tmp_path)) == 2
    assert list((tmp_path / "parts").glob("*.tmp")) == []
    assert len(read_results(tmp_path, dedupe=False)) == len(rows) + 2
    frame = read_results(tmp_path)
    assert len(frame) == len(rows) and frame["cell_id"].is_unique
    only_parquet = pd.DataFrame(rows).astype({"cache_hit": bool})
    pd.testing.assert_frame_equal(_cell_rows(frame), _cell_rows(only_parquet[list(store.COLUMNS)]), check_dtype=False)


# ------------------------------------------------------------------ engines and resume
def test_a_rerun_does_only_the_missing_cells(tmp_path):
    study = Study.from_dict(small(3))
    first = run_study(study, tmp_path, limit=5, batch_size=2)
    assert (first.ran, first.complete) == (5, False)
    second = run_study(study, tmp_path, batch_size=2)
    assert (second.skipped, second.ran, second.complete) == (5, len(study) - 5, True)
    third = run_study(study, tmp_path)
    assert (third.ran, third.parts) == (0, 0)
    raw = read_results(tmp_path, dedupe=False)
    assert sorted(raw["cell_id"]) == sorted(c.id for c in study.cells())


def test_ctrl_c_keeps_the_finished_batches(tmp_path, monkeypatch):
    study = Study.from_dict(small(4))
    calls = {"n": 0}
    real = engine_module.run_batch

    def interrupted_on_the_third(defs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(defs)

    monkeypatch.setattr(engine_module, "run_batch", interrupted_on_the_third)
    with pytest.raises(StudyInterrupted) as info:
        run_study(study, tmp_path, batch_size=4)
    assert info.value.run.ran == 8 and len(read_results(tmp_path)) == 8
    monkeypatch.undo()
    done = run_study(study, tmp_path)
    assert done.skipped == 8 and done.complete
    assert read_results(tmp_path, dedupe=False)["cell_id"].is_unique


def test_retry_failed_runs_the_failed_cells_again_and_the_new_row_wins(tmp_path, monkeypatch):
    study = Study.from_dict(small(1))
    real = cell_module._measure

    def fails_for_qp(definition):
        if definition["controller"]["kind"] == "qp":
            raise RuntimeError("solver library missing")
        return real(definition)

    monkeypatch.setattr(cell_module, "_measure", fails_for_qp)
    run = run_study(study, tmp_path)
    assert run.failed == 2 and "RuntimeError: solver library missing" in run.errors[0]
    monkeypatch.undo()
    assert run_study(study, tmp_path).ran == 0  # failed cells count as done ...
    assert run_study(study, tmp_path, retry_failed=True).ran == 2  # ... unless asked
    frame = read_results(tmp_path)
    assert len(frame) == len(study) and (frame["status"] == "ok").all()


def test_local_processes_and_dask_give_the_serial_rows(tmp_path):
    pytest.importorskip("distributed")
    study = Study.from_dict(small(4))
    run_study(study, tmp_path / "serial")
    procs = run_study(study, tmp_path / "procs", workers=2, batch_size=4)
    dask = run_study(study, tmp_path / "dask", workers=2, scheduler="local", batch_size=4)
    assert (procs.engine, dask.engine) == ("processes", "dask") and procs.complete and dask.complete
    serial = _cell_rows(read_results(tmp_path / "serial"))
    for name in ("procs", "dask"):
        frame = read_results(tmp_path / name)
        assert len({w.split(":")[1] for w in frame["worker"]}) >= 1
        pd.testing.assert_frame_equal(serial, _cell_rows(frame))


def _spawn_driver(args: list[str], log: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "perfect_control", *args],
        stdout=log.open("w"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
        env=env,
    )


def _wait_for_parts(out: Path, proc: subprocess.Popen, at_least: int, timeout: float = 120.0) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        n = len(store.part_files(out))
        if n >= at_least or proc.poll() is not None:
            return n
        time.sleep(0.01)
    return len(store.part_files(out))


def _end_group(proc: subprocess.Popen) -> None:
    """End what is left of the driver's process group (the driver itself, workers it started)."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait(timeout=30)


@pytest.mark.skipif(sys.platform == "win32", reason="SIGKILL")
def test_a_driver_killed_half_way_resumes_to_each_cell_exactly_once(tmp_path):
    data = small(30)  # 120 cells
    path = _toml(tmp_path / "study.toml", data)
    out = tmp_path / "results"
    total = len(load_study(path))
    proc = _spawn_driver(["study", "run", str(path), "--out", str(out), "--batch-size", "2"], tmp_path / "log")
    try:
        parts = _wait_for_parts(out, proc, 6)
        os.kill(proc.pid, signal.SIGKILL)  # the driver only, in the middle of its work
        proc.wait(timeout=30)
    finally:
        _end_group(proc)
    assert proc.returncode == -signal.SIGKILL, (tmp_path / "log").read_text()
    killed_with = len(read_results(out))
    assert parts >= 6 and 0 < killed_with < total
    assert main(["study", "run", str(path), "--out", str(out)]) == 0
    raw = read_results(out, dedupe=False)
    assert raw["cell_id"].is_unique and len(raw) == total
    assert set(raw["cell_id"]) == {c.id for c in load_study(path).cells()}


def _children(pid: int) -> list[int]:
    found = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        text = (task / "children").read_text().split()
        found += [int(t) for t in text]
    return found


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs /proc to find the worker processes")
def test_a_worker_killed_half_way_is_replaced_and_each_cell_runs_once(tmp_path):
    data = small(40)  # 160 cells
    path = _toml(tmp_path / "study.toml", data)
    out = tmp_path / "results"
    proc = _spawn_driver(
        ["study", "run", str(path), "--out", str(out), "--workers", "2", "--batch-size", "2"], tmp_path / "log"
    )
    try:
        assert _wait_for_parts(out, proc, 4) >= 4
        workers = [
            c
            for c in _children(proc.pid)
            if "spawn_main" in Path(f"/proc/{c}/cmdline").read_text(errors="replace")
            and "resource_tracker" not in Path(f"/proc/{c}/cmdline").read_text(errors="replace")
        ]
        assert workers, "no worker process found"
        os.kill(workers[0], signal.SIGKILL)
        code = proc.wait(timeout=300)
    finally:
        _end_group(proc)
    log = (tmp_path / "log").read_text()
    assert code == 0, log
    assert "a worker process died" in log
    raw = read_results(out, dedupe=False)
    assert raw["cell_id"].is_unique and len(raw) == len(load_study(path))


# ------------------------------------------------------------------ summary, figures, command line
def test_the_summary_checks_can_fail():
    rows = [run_cell(c.definition) for c in Study.from_dict(small(2)).cells()]
    assert summarize(pd.DataFrame(rows)).passed
    rows[1] = {**rows[1], "status": "error", "error": "RuntimeError: boom"}
    rows[3] = {**rows[3], "max_du_range": 1e-3}
    summary = summarize(pd.DataFrame(rows), {"unstable_share": 0.0})
    failed = {(c.name, c.subject) for c in summary.checks if not c.passed}
    assert ("error_share", rows[1]["controller"]) in failed
    assert ("agree_share", "qp:min-norm:osqp") in failed
    assert "check(s) fail" in summary.text()


def test_the_command_line_runs_summarizes_and_plots(tmp_path, capsys):
    data = small(
        3,
        controllers=[
            {"kind": "law"},
            {"kind": "qp", "solver": "osqp"},
            {"kind": "mpc", "horizon": [1, 3], "R": 1e-4, "R_delta": 0.0},
        ],
    )
    data["tolerances"] = {"agree_share": 1.0, "du_rtol": 1e-9}
    path = _toml(tmp_path / "s.toml", data)
    out = tmp_path / "res"
    assert main(["study", "run", str(path), "--out", str(out), "--format", "csv"]) == 0
    assert "0 already done" in capsys.readouterr().out
    assert main(["study", "summarize", str(out), "--out", str(tmp_path / "summary.md")]) == 0
    text = capsys.readouterr().out
    assert "all checks pass" in text and "mpc:3:osqp" in text
    assert (tmp_path / "summary.md").read_text().startswith("24 of 24 cells")
    assert main(["study", "plot", str(out), "--out", str(tmp_path / "fig")]) == 0
    pngs = sorted(p.name for p in (tmp_path / "fig").glob("*.png"))
    assert len(pngs) == 4 and all((tmp_path / "fig" / p).stat().st_size > 10_000 for p in pngs)
    # a tolerance the rows cannot meet: exit code 1
    shutil.copy(path, out / "study.toml")
    (out / "study.toml").write_text((out / "study.toml").read_text().replace("du_rtol = 1e-09", "du_atol = 0.0"))
    assert main(["study", "summarize", str(out)]) == 1


@pytest.mark.parametrize(
    "argv",
    [
        ["study", "run", "missing.toml", "--out", "x"],
        ["study", "summarize", "no-such-folder"],
        ["study", "run", "STUDY", "--out", "x", "--scheduler", "not an address"],
        ["study", "run", "STUDY", "--out", "x", "--workers", "0"],
        ["study", "run", "BAD", "--out", "x"],
    ],
)
def test_bad_input_at_the_command_line_is_one_line_and_exit_code_2(argv, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _toml(tmp_path / "STUDY", small(1))
    bad = small(1)
    bad["controllers"] = [{"kind": "mpc"}]
    _toml(tmp_path / "BAD", bad)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err


@pytest.mark.slow
def test_a_thousand_cells_on_three_engines_with_a_dask_worker_killed(tmp_path):
    """Opt-in (-m slow): the throughput script on the first 1,000 cells of the 10,080-cell study."""
    script = Path(__file__).resolve().parent.parent / "benchmarks" / "study_throughput.py"
    done = subprocess.run(
        [sys.executable, str(script), "--limit", "1000", "--out", str(tmp_path), "--kill-dask-worker"],
        capture_output=True,
        text=True,
        timeout=1800,
    )
    assert done.returncode == 0, done.stderr
    assert done.stderr.count("rows identical to the serial run") == 2
    assert "| Dask LocalCluster, 2 workers |" in done.stdout
