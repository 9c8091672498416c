"""The rule of ``formulation="auto"``: the cost model's choices on a few sizes (never a timing).

The model's constants are calibrated against measured step times by
``benchmarks/auto_formulation.py``; here only the choices it makes are pinned.
"""

from __future__ import annotations

import numpy as np
import pytest

from perfect_control.core.examples import paper_example
from perfect_control.core.plant import Plant
from perfect_control.core.random_plants import random_plant
from perfect_control.mpc.controller import MPC
from perfect_control.mpc.examples import osqp_quadcopter
from perfect_control.mpc.formulation import _markov_gamma, choose_formulation, formulation_costs
from perfect_control.mpc.problem import mpc_bounds, mpc_weights
from perfect_control.qp.prediction import PredictionModel


def _choice(plant, N, **kw):
    bounds = {k: kw.pop(k) for k in list(kw) if k.startswith(("u_", "y_", "output"))}
    return choose_formulation(plant, N, mpc_weights(plant, **kw), mpc_bounds(plant, **bounds))


def test_quadcopter_at_its_horizon_is_condensed():
    ex = osqp_quadcopter()
    mpc = MPC(ex.plant, **ex.settings)
    assert mpc.formulation == "condensed"
    assert "formulation='condensed'" in repr(mpc) and mpc.settings()["formulation"] == "condensed"


@pytest.mark.parametrize("N", [20, 50])
def test_example_c_long_horizons_are_sparse(N):
    plant, _ = paper_example("C")
    name, qp = _choice(plant, N, Q=1.0, R=1e-3, R_delta=0.0, u_min=-0.05, u_max=0.05)
    assert name == "sparse" and qp.formulation == "sparse"


def test_large_random_plant_is_sparse_by_its_conditioning():
    """Structurally cheap enough at N = 5, but its condensed Hessian is badly conditioned."""
    plant = random_plant(np.random.default_rng(20240606), 20, 30, 25, delay=4)
    w, b = mpc_weights(plant, Q=1.0, R=1e-3, R_delta=0.0), mpc_bounds(plant, u_min=-0.05, u_max=0.05)
    for N in (5, 20):
        assert choose_formulation(plant, N, w, b)[0] == "sparse"
    costs = formulation_costs(plant, 5, w, b, full=True)
    assert costs["condensed"] > 10 * costs["sparse"]


def test_many_states_few_inputs_short_horizon_is_condensed():
    big = Plant(0.5 * np.eye(12), np.ones((12, 2)), np.ones((1, 12)))
    name, qp = choose_formulation(big, 10, mpc_weights(big, R=1e-2), mpc_bounds(big, u_min=-1, u_max=1))
    assert name == "condensed" and qp.formulation == "condensed"


def test_model_gamma_is_the_prediction_models():
    plant, _ = paper_example("C")
    np.testing.assert_allclose(_markov_gamma(plant, 6), PredictionModel(plant, 6).Gamma, atol=1e-14)
