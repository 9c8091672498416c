"""Real plants in: sample times, per-input and per-element dead times, continuous time, transfer functions, .mat.

Every realised plant is checked against an independent computation of the original model's step
responses: scipy's ``dstep`` / ``lsim`` of the model as given (the dead time applied by shifting the
response, never through the package), the closed-form first-order step response
``K (1 - exp(-(t - theta) / T))`` of the Wood-Berry column, and python-control's SISO ``step_response``.
"""

from __future__ import annotations

import csv

import numpy as np
import pytest
from scipy import io as sio
from scipy import signal

from perfect_control import MPC, Plant, PlantFileError, load_plant, read_trajectory, simulate, write_trajectory
from perfect_control.cli.main import main
from perfect_control.core.transfer import minimal_realisation
from perfect_control.errors import InvalidParameterError

#: Agreement of step responses: both sides are a few matrix exponentials and products
#: (relative rounding ~1e-15 per operation over < 100 steps); 1e-10 leaves room and still
#: catches a wrong tap, a lost fraction of a sample or a shifted response.
STEP_RTOL = 1e-10

#: The Wood-Berry distillation column (minutes): gains, time constants, dead times.
WB_K = np.array([[12.8, -18.9], [6.6, -19.4]])
WB_T = np.array([[16.7, 21.0], [10.9, 14.4]])
WB_THETA = np.array([[1.0, 3.0], [7.0, 3.0]])
WB_NUM = [[[WB_K[i, j]] for j in range(2)] for i in range(2)]
WB_DEN = [[[WB_T[i, j], 1.0] for j in range(2)] for i in range(2)]

#: The quadruple tank (Johansson 2000, minimum-phase operating point), no dead times.
QT_NUM = [[[2.6], [1.5]], [[1.4], [2.8]]]
QT_DEN = [
    [[62.0, 1.0], list(np.polymul([23.0, 1.0], [62.0, 1.0]))],
    [list(np.polymul([30.0, 1.0], [90.0, 1.0])), [90.0, 1.0]],
]


class Hold:
    """An open-loop controller: a constant input."""

    def __init__(self, u):
        self.u = np.asarray(u, dtype=float)

    def control(self, x, u_past, y_ref):
        return self.u


def step_responses(plant: Plant, steps: int) -> np.ndarray:
    """``(steps + 1, ny, nu)``: unit step on each input from k = 0, the realised plant at rest."""
    out = np.empty((steps + 1, plant.ny, plant.nu))
    for j in range(plant.nu):
        traj = simulate(plant, Hold(np.eye(plant.nu)[j]), np.zeros(plant.n), steps)
        out[:, :, j] = traj.y
    return out


def rel_error(got: np.ndarray, want: np.ndarray) -> float:
    return float(np.max(np.abs(got - want)) / np.max(np.abs(want)))


def shifted(response: np.ndarray, samples: int) -> np.ndarray:
    """``response`` delayed by whole samples (zeros first)."""
    out = np.zeros_like(response)
    out[samples:] = response[: response.shape[0] - samples]
    return out


def continuous_step(A, b, C, tau: float, times: np.ndarray, grid: float) -> np.ndarray:
    """``y(t)`` of ``x' = A x + b u(t - tau)`` with a unit step at t = 0, by scipy's ``lsim`` on a fine grid."""
    indices = np.round((times - tau) / grid).astype(int)
    assert np.allclose(indices * grid, times - tau)  # the grid holds every shifted time exactly
    T = np.arange(max(indices.max(), 1) + 1) * grid
    _, y, _ = signal.lsim((A, b.reshape(-1, 1), C, np.zeros((C.shape[0], 1))), np.ones_like(T), T, interp=False)
    y = np.asarray(y).reshape(T.size, -1)
    return np.where(indices[:, None] >= 0, y[np.maximum(indices, 0)], 0.0)


def wood_berry_reference(times: np.ndarray) -> np.ndarray:
    """The closed-form step responses of the Wood-Berry column, ``(times, 2, 2)``."""
    t = times[:, None, None] - WB_THETA[None]
    return np.where(t >= 0, WB_K * (1.0 - np.exp(-np.maximum(t, 0.0) / WB_T)), 0.0)


# ---------------------------------------------------------------- discrete time, per-input delays
A3 = np.array([[0.7, 0.2, 0.0], [-0.1, 0.5, 0.3], [0.0, 0.1, 0.8]])
B3 = np.array([[1.0, 0.0], [0.5, 1.0], [0.0, -0.7]])
C3 = np.array([[1.0, 0.0, 1.0], [0.0, 1.0, -0.5]])


def test_per_input_delays_equal_shifted_dstep_responses():
    m = [0, 3]  # MATLAB's InputDelay, samples
    plant = Plant(A3, B3, C3, input_delay=m, dt=0.5)
    assert plant.delay == 1 and plant.n == 3 + 3 and plant.structure.delay_states == 3
    steps = 30
    _, ys = signal.dstep((A3, B3, C3, np.zeros((2, 2)), 0.5), n=steps + 1)
    want = np.stack([shifted(ys[j], m[j]) for j in range(2)], axis=2)
    got = step_responses(plant, steps)
    assert rel_error(got, want) < STEP_RTOL
    # dead times reproduced sample by sample: nothing of input 2 before k = m + 1
    assert np.all(got[: m[1] + 1, :, 1] == 0) and np.all(got[m[1] + 1, :, 1] != 0)


def test_paper_delay_and_matlab_input_delay_are_d_equals_m_plus_one():
    a = Plant(A3, B3, C3, delay=[2, 4])
    b = Plant(A3, B3, C3, input_delay=[1, 3])
    c = Plant(A3, B3, C3, delay=[2, 4], input_delay=[1, 3])
    for p in (b, c):
        assert np.array_equal(p.A, a.A) and np.array_equal(p.B, a.B) and p.delay == a.delay == 2
    assert Plant(A3, B3, C3, input_delay=2).delay == 3
    with pytest.raises(InvalidParameterError, match="d = m \\+ 1"):
        Plant(A3, B3, C3, delay=2, input_delay=2)
    with pytest.raises(InvalidParameterError, match="input_delay\\[0\\].*whole number of samples"):
        Plant(A3, B3, C3, input_delay=[0.5, 1])


def test_lift_state_puts_the_model_state_first_with_the_delay_lines_at_rest():
    plant = Plant(A3, B3, C3, input_delay=[0, 2])
    z = plant.lift_state([1.0, 2.0, 3.0])
    assert z.tolist() == [1.0, 2.0, 3.0, 0.0, 0.0]
    free = simulate(plant, Hold([0.0, 0.0]), z, 5).y
    _, y, _ = signal.dlsim((A3, B3, C3, np.zeros((2, 2)), 1), np.zeros((6, 2)), x0=[1.0, 2.0, 3.0])
    assert rel_error(free, y) < STEP_RTOL


def test_mpc_on_per_input_delays_agrees_with_mpc_on_a_hand_built_augmented_plant():
    plant = Plant(A3, B3, C3, input_delay=[1, 3])  # d = 2, input 2 two samples later: a 2-state line
    # by hand: the delay-line states first, then x; w1 = u2(k-2), w2 = u2(k-3)
    n = 3
    Ah = np.zeros((n + 2, n + 2))
    Ah[2:, 2:] = A3
    Ah[2:, 1] = B3[:, 1]  # u2(k-3) reaches x
    Ah[1, 0] = 1.0
    Bh = np.zeros((n + 2, 2))
    Bh[2:, 0] = B3[:, 0]
    Bh[0, 1] = 1.0
    Ch = np.hstack([np.zeros((2, 2)), C3])
    hand = Plant(Ah, Bh, Ch, delay=2)
    x0 = np.array([1.0, -1.0, 0.5])
    settings = dict(R=0.1, u_min=-2.0, u_max=2.0)
    ours = simulate(plant, MPC(plant, 8, **settings), plant.lift_state(x0), 15, y_ref=[0.5, -0.2])
    theirs = simulate(hand, MPC(hand, 8, **settings), np.concatenate([[0.0, 0.0], x0]), 15, y_ref=[0.5, -0.2])
    assert np.max(np.abs(ours.u - theirs.u)) < 1e-6  # two QP solves to the solver's checked accuracy
    assert np.max(np.abs(ours.y - theirs.y)) < 1e-6


# ---------------------------------------------------------------- continuous time
Ac = np.array([[-0.5, 1.0], [0.0, -0.2]])
Bc = np.array([[0.0, 1.0], [1.0, 0.5]])
Cc = np.array([[1.0, 0.0], [0.3, 1.0]])


@pytest.mark.parametrize("taus", [(0.0, 1.5), (0.75, 2.25), (0.3, 0.0)])
def test_continuous_dead_times_whole_and_fractional_equal_lsim(taus):
    dt, steps = 0.5 if taus != (0.3, 0.0) else 0.1, 40
    plant = Plant.from_continuous(Ac, Bc, Cc, dt, input_delay=list(taus))
    times = np.arange(steps + 1) * dt
    grid = dt / 4 if taus != (0.3, 0.0) else dt
    want = np.stack([continuous_step(Ac, Bc[:, j], Cc, taus[j], times, grid) for j in range(2)], axis=2)
    got = step_responses(plant, steps)
    assert rel_error(got, want) < STEP_RTOL
    # a whole dead time of m samples ends at tap m, a fractional one at m + 1 (one more state)
    whole = [int(np.floor(t / dt + 1e-9)) for t in taus]
    last = [m + (abs(t / dt - round(t / dt)) > 1e-9) for m, t in zip(whole, taus)]
    assert plant.delay == min(whole) + 1
    assert plant.structure.line_lengths == tuple(e - min(whole) for e in last)
    assert plant.n == 2 + sum(plant.structure.line_lengths)


def test_from_statespace_discretises_python_control_and_scipy_continuous_systems():
    control = pytest.importorskip("control")
    direct = Plant.from_continuous(Ac, Bc, Cc, 0.5, input_delay=[0.5, 1.25])
    for sys in (control.ss(Ac, Bc, Cc, np.zeros((2, 2))), signal.lti(Ac, Bc, Cc, np.zeros((2, 2)))):
        plant = Plant.from_statespace(sys, dt=0.5, input_delay=[0.5, 1.25])
        assert np.array_equal(plant.A, direct.A) and np.array_equal(plant.B, direct.B) and plant.dt == 0.5
    with pytest.raises(InvalidParameterError, match="dt="):
        Plant.from_statespace(signal.lti(Ac, Bc, Cc, np.zeros((2, 2))))
    discrete = Plant.from_statespace(control.ss(A3, B3, C3, 0, dt=0.25))
    assert discrete.dt == 0.25 and discrete.delay == 1


# ---------------------------------------------------------------- transfer-function matrices
@pytest.mark.parametrize("dt", [1.0, 2.0])  # 2.0: dead times of 0.5, 1.5, 3.5 samples
def test_wood_berry_equals_its_closed_form_step_responses(dt):
    plant = Plant.from_transfer_function(WB_NUM, WB_DEN, dt, io_delay=WB_THETA.tolist())
    steps = 60
    got = step_responses(plant, steps)
    want = wood_berry_reference(np.arange(steps + 1) * dt)
    assert rel_error(got, want) < STEP_RTOL
    assert plant.structure.n_model == 4  # one state per first-order element, nothing to remove
    if dt == 1.0:  # whole samples: the dead times reproduced sample by sample
        for i in range(2):
            for j in range(2):
                first = int(WB_THETA[i, j] / dt)
                assert np.all(got[: first + 1, i, j] == 0) and got[first + 1, i, j] != 0


def test_wood_berry_against_python_control_element_by_element():
    control = pytest.importorskip("control")
    dt, steps = 1.0, 40
    plant = Plant.from_transfer_function(WB_NUM, WB_DEN, dt, io_delay=WB_THETA.tolist())
    got = step_responses(plant, steps)
    for i in range(2):
        for j in range(2):
            element = control.c2d(control.tf(WB_NUM[i][j], WB_DEN[i][j]), dt, method="zoh")
            _, y = control.step_response(element, T=np.arange(steps + 1) * dt)
            want = shifted(np.asarray(y).reshape(-1), int(WB_THETA[i, j] / dt))
            assert rel_error(got[:, i, j], want) < STEP_RTOL


def hankel_rank(A, B, C, blocks: int = 8) -> int:
    markov = [C @ np.linalg.matrix_power(A, k) @ B for k in range(2 * blocks)]
    H = np.block([[markov[i + j] for j in range(blocks)] for i in range(blocks)])
    s = np.linalg.svd(H, compute_uv=False)
    return int(np.sum(s > 1e-9 * s[0]))


def test_quadruple_tank_is_realised_minimal_and_equals_lsim():
    dt, steps = 5.0, 60
    plant = Plant.from_transfer_function(QT_NUM, QT_DEN, dt)
    assert plant.n == 4 and plant.delay == 1  # six element states, two shared poles removed
    assert hankel_rank(plant.A, plant.B, plant.C) == 4  # McMillan degree, computed independently
    times = np.arange(steps + 1) * dt
    got = step_responses(plant, steps)
    for i in range(2):
        for j in range(2):
            _, y = signal.step((QT_NUM[i][j], QT_DEN[i][j]), T=times)
            assert rel_error(got[:, i, j], y) < STEP_RTOL


def test_minimal_realisation_removes_exactly_the_shared_pole():
    A = np.diag([-1.0, -1.0, -2.0])
    B = np.array([[1.0], [2.0], [1.0]])
    C = np.array([[1.0, 1.0, 1.0]])
    Ar, Br, Cr = minimal_realisation(A, B, C)
    assert Ar.shape == (2, 2)
    sys_full, sys_min = (A, B, C, np.zeros((1, 1))), (Ar, Br, Cr, np.zeros((1, 1)))
    T = np.linspace(0, 10, 101)
    _, y1 = signal.step(sys_full, T=T)
    _, y2 = signal.step(sys_min, T=T)
    assert rel_error(y2, y1) < STEP_RTOL


def test_transfer_functions_refuse_feedthrough_and_bad_shapes():
    with pytest.raises(InvalidParameterError, match="num\\[0\\]\\[0\\].*biproper.*D = 2"):
        Plant.from_transfer_function([[[2.0, 1.0]]], [[[1.0, 3.0]]], 1.0)
    with pytest.raises(InvalidParameterError, match="dt must be given"):
        Plant.from_transfer_function(WB_NUM, WB_DEN)
    with pytest.raises(Exception, match="io_delay must have shape"):
        Plant.from_transfer_function(WB_NUM, WB_DEN, 1.0, io_delay=[1.0, 2.0, 3.0])


def test_discrete_transfer_function_with_sample_dead_times():
    num = [[[0.5], [0.2, 0.1]]]
    den = [[[1.0, -0.6], [1.0, -1.1, 0.3]]]
    plant = Plant.from_transfer_function(num, den, continuous=False, input_delay=[2, 0])
    steps = 25
    got = step_responses(plant, steps)
    for j, m in enumerate((2, 0)):
        _, (y,) = signal.dstep((num[0][j], den[0][j], 1), n=steps + 1)
        assert rel_error(got[:, 0, j], shifted(y[:, 0], m)) < STEP_RTOL


# ---------------------------------------------------------------- time axis and files
def test_trajectory_time_axis_and_files_carry_dt(tmp_path):
    plant = Plant(A3, B3, C3, dt=0.25)
    traj = simulate(plant, Hold([1.0, 0.0]), np.zeros(3), 4)
    assert traj.t.tolist() == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert simulate(Plant(A3, B3, C3), Hold([1.0, 0.0]), np.zeros(3), 2).t.tolist() == [0, 1, 2]
    for name in ("run.csv", "run.json"):
        path = write_trajectory(traj, tmp_path / name)
        back, _ = read_trajectory(path, delay=1)
        assert back.dt == 0.25 and np.array_equal(back.y, traj.y)
    with open(tmp_path / "run.csv", newline="") as fh:
        header = next(csv.reader(fh))
    assert header[:3] == ["k", "t", "x1"]


def test_figures_are_in_seconds_when_dt_is_set():
    import matplotlib

    matplotlib.use("Agg")
    from perfect_control.plotting import plot_trajectory

    traj = simulate(Plant(A3, B3, C3, dt=0.25), Hold([1.0, 0.0]), np.zeros(3), 4)
    fig = plot_trajectory(traj)
    assert fig.axes[2].get_xlabel().startswith("t (s)")
    assert fig.axes[2].lines[0].get_xdata()[-1] == 1.0


def test_diagnose_reports_the_realised_structure():
    plant = Plant.from_transfer_function(WB_NUM, WB_DEN, 1.0, io_delay=WB_THETA.tolist())
    d = plant.diagnose()
    assert d.structure.n_model == 4 and d.structure.delay_states == plant.n - 4
    assert d.structure.io_delays == ((1.0, 3.0), (7.0, 3.0)) and d.structure.delay == 2
    assert "delay-line states" in str(d)


def test_mat_file_in_matlabs_layout_loads_and_simulates(tmp_path):
    path = tmp_path / "plant.mat"
    # what [A,B,C,D] = ssdata(sys); Ts = sys.Ts; InputDelay = sys.InputDelay; save ... writes
    delays = np.array([[0.0], [2.0]])  # MATLAB's InputDelay is a column, one row per input
    sio.savemat(path, {"A": A3, "B": B3, "C": C3, "D": np.zeros((2, 2)), "Ts": 0.5, "InputDelay": delays})
    spec = load_plant(path)
    assert spec.plant.dt == 0.5 and spec.plant.structure.input_delays == (0.0, 2.0)
    steps = 20
    _, ys = signal.dstep((A3, B3, C3, np.zeros((2, 2)), 0.5), n=steps + 1)
    want = np.stack([shifted(ys[0], 0), shifted(ys[1], 2)], axis=2)
    assert rel_error(step_responses(spec.plant, steps), want) < STEP_RTOL
    # continuous time (Ts = 0) with the sample time to discretise with
    sio.savemat(
        path, {"A": Ac, "B": Bc, "C": Cc, "D": np.zeros((2, 2)), "Ts": 0.0, "InputDelay": [[0.25], [1.0]], "dt": 0.5}
    )
    times = np.arange(31) * 0.5
    want = np.stack([continuous_step(Ac, Bc[:, j], Cc, tau, times, 0.25) for j, tau in enumerate((0.25, 1.0))], axis=2)
    assert rel_error(step_responses(load_plant(path).plant, 30), want) < STEP_RTOL
    sio.savemat(path, {"A": A3, "B": B3, "C": C3, "D": np.ones((2, 2)), "Ts": 0.5})
    with pytest.raises(PlantFileError, match="field 'D'"):
        load_plant(path)
    sio.savemat(path, {"A": Ac, "B": Bc, "C": Cc, "Ts": 0.0})
    with pytest.raises(PlantFileError, match="field 'Ts'.*dt"):
        load_plant(path)


def test_npz_plant_file(tmp_path):
    path = tmp_path / "plant.npz"
    np.savez(path, A=A3, B=B3, C=C3, delay=2, dt=0.1, x0=[1.0, 0.0, 0.0])
    spec = load_plant(path)
    assert spec.plant.delay == 2 and spec.plant.dt == 0.1 and spec.x0.tolist() == [1.0, 0.0, 0.0]


TF_TOML = """
name = "wood-berry"
dt = 1.0
num = [[[12.8], [-18.9]], [[6.6], [-19.4]]]
den = [[[16.7, 1.0], [21.0, 1.0]], [[10.9, 1.0], [14.4, 1.0]]]
io_delay = [[1.0, 3.0], [7.0, 3.0]]
"""


def test_plant_file_keys_and_their_errors(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text(TF_TOML)
    assert load_plant(path).plant.structure.io_delays == ((1.0, 3.0), (7.0, 3.0))
    cases = {
        TF_TOML.replace("[[1.0, 3.0], [7.0, 3.0]]", "[[1.0, 3.0]]"): "field 'io_delay'",
        TF_TOML.replace("[[[12.8], [-18.9]]", "[[[12.8, 1.0, 0.0], [-18.9]]"): "field 'num'",
        TF_TOML.replace("dt = 1.0", ""): "field 'dt'",
        "A = [[0.5]]\nB = [[1.0]]\nC = [[1.0]]\ncontinuous = true\n": "field 'dt'",
        "A = [[0.5]]\nB = [[1.0]]\nC = [[1.0]]\ndelay = 2\ninput_delay = 3\n": "field 'delay'",
        "A = [[0.5]]\nB = [[1.0]]\nC = [[1.0]]\ninput_delay = -1\n": "field 'input_delay'",
        "A = [[0.5]]\nB = [[1.0]]\nC = [[1.0]]\ndt = 0.0\n": "field 'dt'",
    }
    for text, field in cases.items():
        path.write_text(text)
        with pytest.raises(PlantFileError, match=field):
            load_plant(path)
    path.write_text("A = [[-1.0]]\nB = [[1.0]]\nC = [[1.0]]\ncontinuous = true\ndt = 0.5\ninput_delay = 0.25\n")
    plant = load_plant(path).plant
    want = continuous_step(np.array([[-1.0]]), np.array([1.0]), np.array([[1.0]]), 0.25, np.arange(21) * 0.5, 0.25)
    assert rel_error(step_responses(plant, 20)[:, :, 0], want) < STEP_RTOL


def test_cli_simulates_a_transfer_function_plant_file_end_to_end(tmp_path):
    plant_file = tmp_path / "my_tf.toml"
    plant_file.write_text(TF_TOML)
    out = tmp_path / "run.csv"
    code = main(
        ["simulate", str(plant_file), "--controller", "law", "--steps", "20", "--y-ref", "1", "0", "--out", str(out)]
    )
    assert code == 0
    traj, _ = read_trajectory(out, delay=2)
    assert traj.dt == 1.0 and traj.steps == 20
    from perfect_control import PerfectControl

    plant = load_plant(plant_file).plant
    again = simulate(plant, PerfectControl(plant), np.zeros(plant.n), 20, y_ref=[1.0, 0.0])
    assert np.allclose(traj.y, again.y, rtol=1e-14, atol=1e-14)


def test_cli_help_states_the_delay_conventions(capsys):
    assert main(["simulate", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "d = m + 1" in text and ".mat" in text and "io_delay" in text
