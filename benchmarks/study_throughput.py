"""Study engine throughput: one study on 1 process, 2 processes and a Dask LocalCluster of 2 workers.

    python benchmarks/study_throughput.py [STUDY.toml] [--limit N] [--out DIR] [--kill-dask-worker]

Runs the study (default: comparisons/studies/rank-deficient-10k.toml) from scratch with each
engine into its own folder, then checks that the three give identical rows (every column but
the timings, the worker and the cache hits; order aside), and prints the cells per second, the
time inside the cells and the per-cell overhead of each engine as a Markdown table.

``--kill-dask-worker`` also kills one Dask worker process (SIGKILL) once a third of the
cells are written: the nanny restarts it, the scheduler gives its batches to the workers left,
and the rows must still be those of the serial run, each cell once.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

import pandas as pd

from perfect_control.analysis.studies import RUN_COLUMNS, load_study, read_results, run_study
from perfect_control.analysis.studies.store import part_files

ROOT = Path(__file__).resolve().parent.parent


def _killer(out: Path, total_parts: int, killed: list) -> None:
    """Kill one Dask worker process once a third of the parts are written (the nanny's child)."""
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and len(part_files(out)) < max(1, total_parts // 3):
        time.sleep(0.05)
    me = os.getpid()
    for pid in sorted(int(p) for p in os.listdir("/proc") if p.isdigit()):
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_text(errors="replace")
            parent = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        # a LocalCluster's nannies live in this process; each starts its worker process by spawn
        if parent == me and "spawn_main" in cmd and "resource_tracker" not in cmd:
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)
            return


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("study", nargs="?", default=str(ROOT / "comparisons" / "studies" / "rank-deficient-10k.toml"))
    ap.add_argument("--limit", type=int, default=None, help="only the first N cells of the study")
    ap.add_argument("--out", default=None, help="folder for the three result folders (default: a temporary one)")
    ap.add_argument("--kill-dask-worker", action="store_true")
    args = ap.parse_args()
    study = load_study(args.study)
    base = Path(args.out or tempfile.mkdtemp(prefix="study-throughput-"))
    engines = [("1 process", {"workers": 1}), ("2 processes", {"workers": 2}),
               ("Dask LocalCluster, 2 workers", {"workers": 2, "scheduler": "local"})]
    runs, frames = [], []
    for i, (label, kw) in enumerate(engines):
        out = base / f"engine{i}"
        shutil.rmtree(out, ignore_errors=True)
        killed: list[int] = []
        if args.kill_dask_worker and kw.get("scheduler"):
            cells = args.limit or len(study)
            threading.Thread(target=_killer, args=(out, cells // 50, killed), daemon=True).start()
        run = run_study(study, out, limit=args.limit, **kw)
        print(f"{label}: " + "; ".join(run.lines()[:3]), file=sys.stderr)
        if killed:
            print(f"  killed Dask worker process {killed[0]} during the run", file=sys.stderr)
        runs.append((label, run, killed))
        raw = read_results(out, dedupe=False)
        assert raw["cell_id"].is_unique, f"{label}: a cell was written twice"
        frames.append(raw.drop(columns=list(RUN_COLUMNS)).sort_values("cell_id").reset_index(drop=True))
    for (label, _, _), frame in zip(runs[1:], frames[1:]):
        pd.testing.assert_frame_equal(frames[0], frame)
        print(f"{label}: {len(frame)} rows identical to the serial run (all {frame.shape[1]} columns but timings)",
              file=sys.stderr)
    print(f"\n{study.name}: {runs[0][1].ran} cells, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, Python {platform.python_version()}\n")
    print("| engine | wall time | cells/s | inside a cell (mean) | of which controller build/copy | "
          "engine overhead per cell | raised | notes |")
    print("|---|---|---|---|---|---|---|---|")
    for label, run, killed in runs:
        per = run.cell_time / run.ran
        note = f"one worker SIGKILLed mid-run, {run.lost_batches} batches lost" if killed else ""
        print(f"| {label} | {run.elapsed:.1f} s | {run.cells_per_second:.1f} | {per * 1e3:.2f} ms | "
              f"{run.build_time / run.ran * 1e3:.2f} ms | {run.overhead_per_cell * 1e3:.2f} ms | {run.failed} | "
              f"{note} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
