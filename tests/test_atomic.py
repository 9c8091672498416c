"""Every file is written whole or not at all: an error, a full disk or Ctrl-C leaves the old file as it was.

The writers all go through :func:`perfect_control.io.atomic.atomic_write`; a
full disk is simulated by a file object whose ``write`` raises ``ENOSPC``
after a few bytes, so part of the new content has reached the temporary file
when the failure comes.
"""

from __future__ import annotations

import ast
import errno
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import matplotlib
import pytest

matplotlib.use("Agg")

from perfect_control import PerfectControl, compare_runs, paper_example, simulate  # noqa: E402
from perfect_control.analysis.paper import run_paper_examples, write_paper_outputs  # noqa: E402
from perfect_control.cli.main import main  # noqa: E402
from perfect_control.io import atomic  # noqa: E402
from perfect_control.io.atomic import TEMPORARY_SUFFIX, atomic_write  # noqa: E402
from perfect_control.io.results import write_trajectory  # noqa: E402
from perfect_control.plotting import plot_trajectory, save_figure  # noqa: E402
from perfect_control.tables import write_csv  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
OLD = b"the previous content\n"
PLANT, X0 = paper_example("C")


def temporaries(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if p.name.endswith(TEMPORARY_SUFFIX)]


class _FullDisk:
    """A file object that accepts ``room`` bytes (characters) and then fails as a full disk does."""

    def __init__(self, fh, room: int) -> None:
        self._fh, self._room = fh, room

    def write(self, data):
        if len(data) > self._room:
            self._fh.write(data[: self._room])
            self._room = 0
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self._room -= len(data)
        return self._fh.write(data)

    def __getattr__(self, name):
        return getattr(self._fh, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return self._fh.__exit__(*exc)

    def __iter__(self):
        return iter(self._fh)


@pytest.fixture
def full_disk(monkeypatch):
    """Every atomic write runs out of space after 100 bytes."""
    real = os.fdopen
    monkeypatch.setattr(atomic.os, "fdopen", lambda fd, *a, **k: _FullDisk(real(fd, *a, **k), 100))


# ----------------------------------------------------------------------------- the helper
def test_the_old_file_is_replaced_only_by_a_complete_write(tmp_path):
    path = tmp_path / "f.txt"
    path.write_bytes(OLD)
    for error in (RuntimeError("boom"), KeyboardInterrupt()):
        with pytest.raises(type(error)):
            with atomic_write(path) as fh:
                fh.write("half of the new")
                assert temporaries(tmp_path)  # the new content goes beside the target, not into it
                raise error
        assert path.read_bytes() == OLD and temporaries(tmp_path) == []
    with atomic_write(path) as fh:
        fh.write("new")
    assert path.read_text() == "new" and temporaries(tmp_path) == []


def test_permissions_are_those_of_the_old_file_or_of_open(tmp_path):
    old = tmp_path / "old.txt"
    old.write_bytes(OLD)
    old.chmod(0o640)
    with atomic_write(old) as fh:
        fh.write("x")
    assert old.stat().st_mode & 0o777 == 0o640
    reference = tmp_path / "by-open.txt"
    reference.write_text("x")
    with atomic_write(tmp_path / "new.txt") as fh:
        fh.write("x")
    assert (tmp_path / "new.txt").stat().st_mode & 0o777 == reference.stat().st_mode & 0o777


def test_a_symbolic_link_keeps_pointing_at_the_rewritten_file(tmp_path):
    real = tmp_path / "real.csv"
    real.write_bytes(OLD)
    link = tmp_path / "link.csv"
    link.symlink_to(real)
    with atomic_write(link) as fh:
        fh.write("new")
    assert link.is_symlink() and real.read_text() == "new" and temporaries(tmp_path) == []


def test_errors_name_the_file_asked_for(tmp_path, full_disk):
    path = tmp_path / "f.csv"
    path.write_bytes(OLD)
    with pytest.raises(OSError) as info:
        with atomic_write(path) as fh:
            fh.write("x" * 1000)
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(path)
    assert path.read_bytes() == OLD and temporaries(tmp_path) == []
    with pytest.raises(FileNotFoundError) as info:
        with atomic_write(tmp_path / "no-such-folder" / "f.csv") as fh:
            fh.write("x")
    assert info.value.filename == str(tmp_path / "no-such-folder" / "f.csv")


# ----------------------------------------------------------------------------- every writer
def _run():
    return simulate(PLANT, PerfectControl(PLANT), X0, 50)


WRITERS = {
    "trajectory csv": ("run.csv", lambda p: write_trajectory(_run(), p)),
    "trajectory json": ("run.json", lambda p: write_trajectory(_run(), p, metadata={"plant": "paper-c"})),
    "tables.write_csv": ("t.csv", lambda p: write_csv(p, ["a", "b"], [[1.0, 2.0]] * 50)),
    "figure png": ("f.png", lambda p: save_figure(plot_trajectory(_run()), p)),
    "figure svg": ("f.svg", lambda p: save_figure(plot_trajectory(_run()), p)),
    "agreement to_csv": (
        "a.csv",
        lambda p: compare_runs(PLANT, {"law2": PerfectControl(PLANT)}, X0, 5).to_csv(p),
    ),
}


@pytest.mark.parametrize("name", WRITERS)
def test_a_full_disk_leaves_the_old_file_of_every_writer(tmp_path, name, full_disk):
    filename, write = WRITERS[name]
    path = tmp_path / filename
    path.write_bytes(OLD)
    with pytest.raises(OSError) as info:
        write(path)
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(path)
    assert path.read_bytes() == OLD and temporaries(tmp_path) == []


def test_a_full_disk_leaves_the_paper_outputs(tmp_path, monkeypatch):
    runs = run_paper_examples(steps=4)
    out = tmp_path / "figs"
    write_paper_outputs(runs, out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    real = os.fdopen
    monkeypatch.setattr(atomic.os, "fdopen", lambda fd, *a, **k: _FullDisk(real(fd, *a, **k), 100))
    with pytest.raises(OSError, match="No space left"):
        write_paper_outputs(runs, out)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


@pytest.mark.parametrize("suffix", [".csv", ".json"])
def test_the_command_line_reports_a_full_disk_in_one_line_naming_the_file(tmp_path, suffix, full_disk, capsys):
    path = tmp_path / f"run{suffix}"
    path.write_bytes(OLD)
    assert main(["simulate", "paper-c", "--steps", "30", "--out", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(path) in err and "No space left on device" in err, err
    assert path.read_bytes() == OLD and temporaries(tmp_path) == []


@pytest.mark.parametrize("suffix", [".md", ".json", ".csv"])
def test_compare_reports_keep_the_old_file_on_a_full_disk(tmp_path, suffix, full_disk, capsys):
    path = tmp_path / f"report{suffix}"
    path.write_bytes(OLD)
    assert main(["compare", "paper-c", "--controllers", "law,qp", "--steps", "3", "--out", str(path)]) == 2
    assert str(path) in capsys.readouterr().err
    assert path.read_bytes() == OLD and temporaries(tmp_path) == []


# ----------------------------------------------------------------------------- Ctrl-C
def test_ctrl_c_during_the_write_keeps_the_old_file_and_exits_130(tmp_path):
    out = tmp_path / "f.csv"
    out.write_bytes(OLD)
    env = {**os.environ, "MPLBACKEND": "Agg"}
    cmd = [sys.executable, "-m", "perfect_control", "simulate", "paper-c", "--steps", "150000", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 120
        while not temporaries(tmp_path):  # the write has begun
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline
            time.sleep(0.002)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert err.count("\n") == 1 and "interrupted" in err and "Traceback" not in err, err
    assert out.read_bytes() == OLD and temporaries(tmp_path) == []


# ----------------------------------------------------------------------------- one helper everywhere
WRITING_CALLS = {"write_text", "write_bytes", "savefig", "savetxt", "savez"}


def _direct_writes(path: Path, root: Path = ROOT) -> list[str]:
    """Calls in ``path`` that write a file other than through atomic_write."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if not isinstance(node, ast.Call):
            continue
        func = node.func
        name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
        mode = next((a for a in node.args[1:2] if isinstance(a, ast.Constant)), None)
        mode = next((k.value for k in node.keywords if k.arg == "mode"), mode)
        if name == "open" and isinstance(func, ast.Attribute):  # path.open(mode)
            mode = next((a for a in node.args[:1] if isinstance(a, ast.Constant)), mode)
        writes_mode = isinstance(mode, ast.Constant) and any(c in str(mode.value) for c in "wax+")
        first = node.args[0] if node.args else None
        to_handle = isinstance(first, ast.Name) and first.id == "fh"  # into the handle atomic_write gave
        if (name == "open" and writes_mode) or (name in WRITING_CALLS and not to_handle):
            found.append(f"{path.relative_to(root)}:{node.lineno}: {name}")
    return found


def test_every_file_the_project_writes_goes_through_atomic_write(tmp_path):
    sources = [p for d in ("src", "benchmarks", "comparisons") for p in sorted((ROOT / d).rglob("*.py"))]
    found = [hit for p in sources if p.name != "atomic.py" for hit in _direct_writes(p)]
    assert found == []
    probe = tmp_path / "probe.py"  # the scan sees the kinds of writes it must
    probe.write_text("p.write_text('x')\nopen(p, 'w')\np.open('a')\nfig.savefig(p)\nfig.savefig(fh)\nopen(p)\n")
    hits = [hit.rsplit(": ", 1)[1] for hit in _direct_writes(probe, tmp_path)]
    assert hits == ["write_text", "open", "open", "savefig"]
