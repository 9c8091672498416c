"""Interop: python-control and scipy.signal systems in, pandas and CSV/JSON files out.

The oracles are the other libraries' own simulators (control.forced_response,
scipy.signal.dlsim) and the csv/json modules of the standard library.
"""

from __future__ import annotations

import csv
import json
import sys

import numpy as np
import pytest
from scipy import signal

from perfect_control import (
    InvalidParameterError,
    InvalidTypeError,
    PerfectControl,
    Plant,
    paper_example,
    simulate,
)
from perfect_control.io.results import read_trajectory, trajectory_columns, write_trajectory

#: Our simulator against another library's on the same linear recursion: a few dozen
#: products of O(1) numbers, so agreement to rounding.
SIM_TOL = 1e-12


class _Replay:
    """An open-loop 'controller' that issues a prescribed input sequence u(0), u(1), ..."""

    def __init__(self, u: np.ndarray) -> None:
        self.u, self.k = u, 0

    def control(self, x, u_past, y_ref):
        u = self.u[self.k]
        self.k += 1
        return u


def _random_system(rng, n=3, nu=2, ny=2):
    A = rng.normal(size=(n, n))
    A *= 0.9 / max(abs(np.linalg.eigvals(A)))
    return A, rng.normal(size=(n, nu)), rng.normal(size=(ny, n))


@pytest.mark.parametrize("delay", [1, 2, 4])
def test_python_control_statespace_matches_its_own_simulation(delay):
    control = pytest.importorskip("control")
    rng = np.random.default_rng(delay)
    A, B, C = _random_system(rng)
    sys_ = control.ss(A, B, C, np.zeros((2, 2)), dt=0.1, name="rig")
    plant = Plant.from_statespace(sys_, delay=delay)
    assert plant.name == "rig" and plant.delay == delay
    steps, x0 = 15, rng.normal(size=3)
    u = rng.normal(size=(steps, 2))
    ours = simulate(plant, _Replay(u), x0, steps)
    # The delay holds each input back by d - 1 steps: feed python-control the shifted sequence.
    shifted = np.vstack([np.zeros((delay - 1, 2)), u])[: steps + 1]
    shifted = np.vstack([shifted, np.zeros((steps + 1 - len(shifted), 2))])
    resp = control.forced_response(sys_, T=np.arange(steps + 1) * 0.1, U=shifted.T, X0=x0)
    np.testing.assert_allclose(ours.y, resp.outputs.T, atol=SIM_TOL)
    np.testing.assert_allclose(ours.x, resp.states.T, atol=SIM_TOL)


@pytest.mark.parametrize("make", ["dlti", "StateSpace-dt"])
def test_scipy_discrete_systems_match_dlsim(make):
    rng = np.random.default_rng(7)
    A, B, C = _random_system(rng)
    D = np.zeros((2, 2))
    sys_ = signal.dlti(A, B, C, D) if make == "dlti" else signal.StateSpace(A, B, C, D, dt=0.5)
    plant = Plant.from_statespace(sys_, delay=1, name="scipy rig")
    assert plant.name == "scipy rig"
    steps, x0 = 12, rng.normal(size=3)
    u = rng.normal(size=(steps, 2))
    ours = simulate(plant, _Replay(u), x0, steps)
    _, y, x = signal.dlsim(sys_, np.vstack([u, np.zeros((1, 2))]), x0=x0)
    np.testing.assert_allclose(ours.y, y, atol=SIM_TOL)
    np.testing.assert_allclose(ours.x, x, atol=SIM_TOL)


def test_transfer_functions_are_realised_with_the_same_markov_parameters():
    control = pytest.importorskip("control")
    num, den = [0.5, 0.2], [1.0, -1.1, 0.3]  # strictly proper: D = 0
    for tf in (control.tf(num, den, True), signal.dlti(num, den)):
        plant = Plant.from_statespace(tf)
        markov = [float((plant.C @ np.linalg.matrix_power(plant.A, k) @ plant.B)[0, 0]) for k in range(5)]
        _, (h,) = signal.dimpulse(signal.dlti(num, den), n=6)
        np.testing.assert_allclose(markov, h[1:, 0], atol=SIM_TOL)  # h[k] = C A^(k-1) B for k >= 1


def test_the_paper_plant_round_trips_through_python_control():
    control = pytest.importorskip("control")
    plant, x0 = paper_example("C")
    back = Plant.from_statespace(control.ss(plant.A, plant.B, plant.C, 0, True), delay=plant.delay)
    np.testing.assert_array_equal(back.B, plant.B)
    t1 = simulate(plant, PerfectControl(plant), x0, 8)
    t2 = simulate(back, PerfectControl(back), x0, 8)
    np.testing.assert_array_equal(t1.y, t2.y)


def test_refusals_are_clear_errors_of_the_family():
    control = pytest.importorskip("control")
    A, B, C = np.eye(2) * 0.5, np.ones((2, 1)), np.ones((1, 2))
    cases = [
        (control.ss(A, B, C, 0), InvalidParameterError, "continuous time"),  # dt = 0
        (signal.StateSpace(A, B, C, 0), InvalidParameterError, "continuous time"),
        (signal.lti([1.0], [1.0, 1.0]), InvalidParameterError, "continuous time"),
        (control.ss(A, B, C, 0, None), InvalidParameterError, "unspecified time base"),
        (control.ss(A, B, C, [[0.3]], True), InvalidParameterError, "D != 0"),
        (signal.dlti(A, B, C, [[0.3]]), InvalidParameterError, "D[0, 0] = 0.3"),
        ("A B C", InvalidTypeError, "python-control or scipy.signal system"),
    ]
    for sys_, error, words in cases:
        with pytest.raises(error, match=words.replace("[", r"\[").replace("]", r"\]")):
            Plant.from_statespace(sys_)
    assert issubclass(InvalidParameterError, ValueError) and issubclass(InvalidTypeError, TypeError)


# ----------------------------------------------------------------------------- results out
@pytest.fixture
def run():
    plant, x0 = paper_example("C")
    return simulate(plant, PerfectControl(plant), x0, 7, y_ref=[1.0, -0.5, 0.25], u_history=np.ones((2, 4)))


def test_to_pandas_has_spreadsheet_columns_and_the_same_numbers(run):
    pytest.importorskip("pandas")
    frame = run.to_pandas()
    assert list(frame.columns) == trajectory_columns(2, 4, 3)[1:]
    assert frame.index.name == "k" and list(frame.index) == list(range(8))
    np.testing.assert_array_equal(frame[["x1", "x2"]].to_numpy(), run.x)
    np.testing.assert_array_equal(frame[["y_ref1", "y_ref2", "y_ref3"]].to_numpy(), run.y_ref)
    np.testing.assert_array_equal(frame[["u1", "u2", "u3", "u4"]].to_numpy()[:-1], run.u)
    assert frame[["u1", "u2", "u3", "u4"]].iloc[-1].isna().all()  # u(steps) is never computed


def test_to_pandas_without_pandas_says_how_to_install_it(run, monkeypatch):
    monkeypatch.setitem(sys.modules, "pandas", None)  # import pandas now raises ImportError
    with pytest.raises(ImportError, match="pip install pandas"):
        run.to_pandas()


def test_csv_is_readable_by_the_csv_module_and_reads_back_exactly(run, tmp_path):
    path = write_trajectory(run, tmp_path / "run.csv")
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["k", "x1", "x2", "u1", "u2", "u3", "u4", "y1", "y2", "y3", "y_ref1", "y_ref2", "y_ref3"]
    assert [int(r["k"]) for r in rows] == list(range(8))
    assert rows[-1]["u1"] == "" and float(rows[3]["y2"]) == run.y[3, 1]
    back, meta = read_trajectory(path, delay=3)
    assert meta == {}
    for name in ("x", "u", "y", "y_ref"):
        np.testing.assert_array_equal(getattr(back, name), getattr(run, name))
    with pytest.raises(InvalidParameterError, match="delay"):
        read_trajectory(path)


def test_json_keeps_delay_history_and_metadata(run, tmp_path):
    path = write_trajectory(run, tmp_path / "run.json", metadata={"plant": "paper-c", "controller": "law"})
    doc = json.loads(path.read_text())
    assert doc["columns"][:4] == ["k", "x1", "x2", "u1"] and doc["rows"][-1][3] is None
    back, meta = read_trajectory(path)
    assert meta == {"plant": "paper-c", "controller": "law"}
    assert back.delay == 3
    np.testing.assert_array_equal(back.u_history, run.u_history)
    np.testing.assert_array_equal(back.u, run.u)
    np.testing.assert_array_equal(back.y, run.y)


def test_unknown_output_suffix_is_refused(run, tmp_path):
    with pytest.raises(InvalidParameterError, match=r"\.csv or \.json"):
        write_trajectory(run, tmp_path / "run.xlsx")


_HEADER = "k,x1,u1,y1,y_ref1\n"
# (case, file name, contents, words of the problem): each was a ValueError, IndexError or KeyError before
BAD_TRAJECTORIES = [
    ("garbage CSV", "g.csv", "hello,world\nfoo,bar\n", "the header must be the columns k, x1.., u1"),
    ("empty CSV", "e.csv", "", "the file is empty"),
    ("header only", "h.csv", _HEADER, "no rows"),
    ("short row", "s.csv", _HEADER + "0,1,2\n", "row 0 has 3 cells, the header 5 columns"),
    ("text cell", "t.csv", _HEADER + "0,1,x,1,0\n", "row 0 (k = 0), column 'u1' holds 'x', not a number"),
    ("not text", "b.csv", b"\xff\xfe\x00k,x1", "not CSV text"),
    ("JSON without rows", "r.json", {"format": "perfect-control trajectory 1"}, "the key 'columns' is missing"),
    ("JSON rows not a list", "r2.json", "rows", "the key 'rows' is missing or not a list"),
    ("malformed JSON", "m.json", '{"format": ', "malformed JSON"),
    ("deep JSON", "d.json", "[" * 100_000 + "]" * 100_000, "malformed JSON (RecursionError"),
    ("JSON list", "l.json", [1, 2], "not a perfect-control trajectory file"),
    ("JSON delay 0", "z.json", "delay", "delay must be an integer >= 1"),
    ("JSON history", "u.json", "u_history", "u_history must have shape (2, 4)"),
]


@pytest.mark.parametrize("case,name,contents,words", BAD_TRAJECTORIES, ids=[c[0] for c in BAD_TRAJECTORIES])
def test_files_that_are_not_trajectories_get_one_clear_error(run, tmp_path, case, name, contents, words):
    path = tmp_path / name
    if contents in ("rows", "delay", "u_history"):  # a good file with one key spoilt
        doc = json.loads(write_trajectory(run, tmp_path / "good.json").read_text())
        doc[contents] = {"rows": {"a": 1}, "delay": 0, "u_history": [[1.0]]}[contents]
        contents = doc
    if isinstance(contents, (dict, list)):
        contents = json.dumps(contents)
    path.write_bytes(contents if isinstance(contents, bytes) else contents.encode())
    with pytest.raises(InvalidParameterError) as info:
        read_trajectory(path, delay=3)
    message = str(info.value)
    assert message.startswith(f"{path}: ") and words in message and "\n" not in message, message


def test_write_trajectory_refuses_what_it_cannot_write_before_touching_the_file(run, tmp_path):
    path = tmp_path / "run.json"
    path.write_text("old")
    for bad in ({"x": object()}, {"x": {1, 2}}, {3: "three"}, ["plant", "paper-c"], "paper-c"):
        with pytest.raises(InvalidTypeError, match="metadata"):
            write_trajectory(run, path, metadata=bad)
    with pytest.raises(InvalidTypeError, match="traj must be a Trajectory"):
        write_trajectory(None, path)
    assert path.read_text() == "old"
    write_trajectory(run, path, metadata={"n": np.int64(2), "x0": np.array([1.0, 2.0])})  # numpy data is JSON data
    assert read_trajectory(path)[1] == {"n": 2, "x0": [1.0, 2.0]}
