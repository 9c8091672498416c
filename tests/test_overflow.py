"""Overflow never leaves the law as NaN or inf: gains refuse at construction, results at the step.

Every case here returned NaN/inf without an error before (the law's ``control``), or returned
NaN/inf rows (``simulate_batch``) where ``simulate`` raised.
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from perfect_control import PerfectControl, Plant, load_plant, paper_example, simulate, simulate_batch
from perfect_control.errors import NonFiniteError


def test_a_power_of_a_that_overflows_refuses_the_state_gain():
    plant, _ = paper_example("C")  # d = 3: A^3 of entries 4e199 overflows
    with pytest.raises(NonFiniteError, match=r"state gain .* C A\^3 overflowed"):
        PerfectControl(Plant(plant.A * 1e200, plant.B, plant.C, 3))


def test_an_inverse_that_overflows_refuses_the_reference_gain():
    plant, _ = paper_example("C")  # CB ~ 1e-320 (subnormal) is of full rank 2, and 1 / sigma_r overflows
    with pytest.raises(NonFiniteError, match=r"reference gain X = \(CB\)\^\+ is not finite"):
        PerfectControl(Plant(plant.A, plant.B * 1e-320, plant.C, 3))


def test_a_plant_file_with_entries_of_1e308_refuses_cb(tmp_path):
    path = tmp_path / "huge.json"
    data = {"A": [[0.5, 0.0], [0.0, 0.5]], "B": [[1e308, 0.0], [0.0, 1e308]], "C": [[2.0, 0.0], [0.0, 2.0]], "delay": 1}
    path.write_text(json.dumps(data))
    plant = load_plant(path).plant
    with pytest.raises(NonFiniteError, match="CB = C B holds NaN or inf"):
        PerfectControl(plant)
    with pytest.raises(NonFiniteError, match="CB = C B"):
        plant.diagnose()


def _amplifying_plant() -> Plant:
    base, _ = paper_example("A")
    return Plant(base.A * 100.0, base.B, base.C, 1)  # state gain ~ 29: 1e308 in, inf out


def test_a_result_that_overflows_raises_instead_of_returning_inf():
    law = PerfectControl(_amplifying_plant())
    assert np.abs(law.state_gain).max() > 10
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # numpy's own overflow warning, before the error
        with pytest.raises(NonFiniteError, match="law's input u = X .* overflowed"):
            law.control(np.array([1e308, -1e308]))
    u = law.control(np.array([1.0, -1.0]))  # and an ordinary step is untouched
    np.testing.assert_allclose(u, law.gain @ np.concatenate([[1.0, -1.0], np.zeros(4)]), rtol=1e-15)


def _diverging():
    # x2 is unobservable through CB's action: the law cancels x1 and x2 grows tenfold per step
    return Plant(np.diag([10.0, 10.0]), [[1.0], [0.0]], [[1.0, 0.0]], 1)


def test_simulate_names_the_step_at_which_the_loop_overflows():
    plant = _diverging()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        with pytest.raises(NonFiniteError, match=r"diverged: the state became non-finite at step 9, x\(9\)"):
            simulate(plant, PerfectControl(plant), [0.0, 1e300], 20)


def test_simulate_batch_raises_where_simulate_does_naming_the_run():
    plant = _diverging()
    law = PerfectControl(plant)
    x0s = np.array([[0.0, 1.0], [0.0, 1e300], [0.0, 2.0]])
    with pytest.raises(NonFiniteError, match=r"run 1 \(row 1 of x0s\) overflowed at step 8: the state x\(9\)"):
        simulate_batch(plant, law, x0s, 20)
    ok = simulate_batch(plant, law, x0s[[0, 2]], 20)  # the finite runs alone are returned
    assert np.isfinite(ok.x).all() and np.isfinite(ok.u).all()


def test_diagnose_of_a_plant_with_entries_of_1e200_decides_controllability_without_overflow():
    rng = np.random.default_rng(3)
    A, B, C = 0.5 * rng.standard_normal((3, 3)), rng.standard_normal((3, 1)), rng.standard_normal((1, 3))
    K = np.hstack([B, A @ B, A @ A @ B])  # numpy's rank of the unscaled controllability matrix: the oracle
    assert np.linalg.matrix_rank(K) == 3
    big = Plant(A * 1e200, B, C).diagnose()  # A^2 B overflows: old code refused it ("M must be finite")
    assert big.controllable and big.rank_CB == 1
    # B alone has rank n = 2, but A B is 1e200 times larger: old code called the plant uncontrollable
    plant, _ = paper_example("C")
    assert Plant(np.full((2, 2), 1e200), plant.B, plant.C).diagnose().controllable
