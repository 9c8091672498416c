"""One class per mistake, wherever it is made.

Each row is ``(callable, bad input, expected class, words the message must
contain)``. The class is pinned exactly (``type(error) is cls``), so the same
mistake cannot drift to different classes in different entry points again.
The helpers of :mod:`perfect_control._validation` (and ``as_plant`` of
:mod:`perfect_control.core.plant`) are the single source of these errors.
"""

from __future__ import annotations

import numpy as np
import pytest

from perfect_control import (
    MPC,
    OneStepQP,
    PerfectControl,
    Plant,
    PredictionModel,
    available_solvers,
    make_solver,
    paper_example,
    simulate,
    simulate_batch,
    write_trajectory,
)
from perfect_control._validation import as_bounds, as_preview, as_sample_time, as_solver_options, as_weight
from perfect_control.analysis.agreement import compare_runs
from perfect_control.core.plant import as_plant
from perfect_control.errors import (
    DimensionError,
    InvalidParameterError,
    InvalidTypeError,
    NonFiniteError,
    NonFiniteSettingError,
    PerfectControlError,
    SolverError,
)
from perfect_control.mpc.problem import condensed_qp, mpc_bounds, mpc_weights, sparse_qp
from perfect_control.qp.one_step_problem import build_one_step_qp, input_bounds

PLANT, X0 = paper_example("C")  # n = 2, nu = 4, ny = 3, d = 3


def one_step(**kwargs):
    return OneStepQP(PLANT, **kwargs)


def mpc(**kwargs):
    return MPC(PLANT, 3, R=1e-3, **kwargs)


def mpc_plan(y_ref):
    return MPC(PLANT, 3, R=1e-3).plan(X0, None, y_ref)


def solver(options):
    return make_solver("osqp", build_one_step_qp(PLANT).stages[0].problem, options)


def as_kwargs(make):
    """A row's callable taking one dict of keyword arguments."""
    return lambda kwargs: make(**kwargs)


def from_dlti(dt):
    from scipy import signal

    return Plant.from_statespace(signal.dlti(np.eye(2), np.eye(2), np.eye(2), np.zeros((2, 2)), dt=dt))


def write_with_metadata(metadata):
    write_trajectory(simulate(PLANT, PerfectControl(PLANT), X0, 3), "never.json", metadata=metadata)


def named_solver(name):
    """A row's callable: ``make_solver(name, ...)`` of the one-step QP with the options given."""
    return lambda options: make_solver(name, build_one_step_qp(PLANT).stages[0].problem, options)


def masked(values, mask):
    return np.ma.masked_array(np.asarray(values, dtype=float), mask=mask)


class _Raising:
    """OSQP's per-step calls, with a solve that raises the library's own exception."""

    direct = True

    def __init__(self, calls, exc):
        self._calls, self._exc = calls, exc

    def update(self, **vectors):
        return self._calls.update(**vectors)

    def solve(self):
        raise self._exc

    def result(self):
        return self._calls.result()


def raising_mid_loop(exc):
    """A OneStepQP whose OSQP raises ``exc`` at the third step of a closed loop."""
    qp = OneStepQP(PLANT, solver="osqp")
    simulate(PLANT, qp, X0, 2)
    qp.solvers[0]._calls = _Raising(qp.solvers[0]._calls, exc)
    return simulate(PLANT, qp, X0, 3)


def raising_backend(name):
    """A solver of the family ``name`` whose backend call raises the exception given (qpsolvers, CasADi)."""

    def make(exc):
        solver = named_solver(name)(None)
        if name.startswith("casadi"):
            solver._conic = lambda **_: (_ for _ in ()).throw(exc)
        else:
            import qpsolvers

            original = qpsolvers.solve_problem
            qpsolvers.solve_problem = lambda *a, **k: (_ for _ in ()).throw(exc)
            try:
                return solver.solve()
            finally:
                qpsolvers.solve_problem = original
        return solver.solve()

    return make


NAN_FOUR = [0.1, np.nan, 0.1, 0.1]

#: (id, callable, bad input, expected class, words of the message)
ROWS = [
    # ---- bounds: the same mistake, the same class, in the one-step QP and in MPC
    ("bounds/NaN/OneStepQP", as_kwargs(one_step), dict(u_min=np.nan), NonFiniteSettingError, ["u_min", "NaN"]),
    ("bounds/NaN/OneStepQP entry", as_kwargs(one_step), dict(u_max=NAN_FOUR), NonFiniteSettingError, ["index 1"]),
    ("bounds/NaN/MPC u", as_kwargs(mpc), dict(u_min=np.nan), NonFiniteSettingError, ["u_min", "NaN"]),
    ("bounds/NaN/MPC du", as_kwargs(mpc), dict(du_max=NAN_FOUR), NonFiniteSettingError, ["du_max", "NaN"]),
    ("bounds/NaN/MPC y", as_kwargs(mpc), dict(y_min=[0.0, np.nan, 0.0]), NonFiniteSettingError, ["y_min", "NaN"]),
    (
        "bounds/wrong-side inf/OneStepQP",
        as_kwargs(one_step),
        dict(u_min=np.inf),
        InvalidParameterError,
        ["u_min", "+inf", "no value can satisfy"],
    ),
    (
        "bounds/wrong-side inf/MPC",
        as_kwargs(mpc),
        dict(y_max=-np.inf),
        InvalidParameterError,
        ["y_max", "-inf", "no value can satisfy"],
    ),
    (
        "bounds/lo > hi/OneStepQP",
        as_kwargs(one_step),
        dict(u_min=[0, 0, 0, 2], u_max=1.0),
        InvalidParameterError,
        ["u_min must not exceed u_max", "u_min[3] = 2.0 > u_max[3] = 1.0"],
    ),
    (
        "bounds/lo > hi/MPC",
        as_kwargs(mpc),
        dict(du_min=0.1, du_max=-0.1),
        InvalidParameterError,
        ["du_min must not exceed du_max"],
    ),
    (
        "bounds/length/OneStepQP",
        as_kwargs(one_step),
        dict(u_min=np.zeros(3)),
        DimensionError,
        ["u_min", "length 4", "length nu = 4"],
    ),
    ("bounds/length/MPC", as_kwargs(mpc), dict(y_max=np.zeros(4)), DimensionError, ["y_max", "length ny = 3"]),
    ("bounds/bool/OneStepQP", as_kwargs(one_step), dict(u_max=True), InvalidTypeError, ["u_max", "True"]),
    ("bounds/bool/MPC", as_kwargs(mpc), dict(u_max=True), InvalidTypeError, ["u_max", "True"]),
    ("bounds/text/OneStepQP", as_kwargs(one_step), dict(u_min="low"), InvalidTypeError, ["u_min", "string"]),
    ("bounds/text/MPC", as_kwargs(mpc), dict(y_min="low"), InvalidTypeError, ["y_min", "string"]),
    # ---- weights
    ("weights/NaN scalar", as_kwargs(mpc), dict(Q=np.nan), NonFiniteSettingError, ["Q", "finite"]),
    ("weights/inf diagonal", as_kwargs(mpc), dict(Q=[1.0, np.inf, 1.0]), NonFiniteSettingError, ["Q", "finite"]),
    ("weights/NaN matrix", as_kwargs(mpc), dict(R_delta=np.full((4, 4), np.nan)), NonFiniteSettingError, ["R_delta"]),
    ("weights/negative", as_kwargs(mpc), dict(Q=-1.0), InvalidParameterError, ["Q", ">= 0"]),
    ("weights/negative diagonal", as_kwargs(mpc), dict(Q=[1, -1, 1]), InvalidParameterError, ["Q", ">= 0"]),
    ("weights/asymmetric", as_kwargs(mpc), dict(Q=np.triu(np.ones((3, 3)))), InvalidParameterError, ["symmetric"]),
    ("weights/indefinite", as_kwargs(mpc), dict(Q=np.diag([1.0, 1.0, 1.0]) - 2.0), InvalidParameterError, ["semidef"]),
    ("weights/length", as_kwargs(mpc), dict(Q=[1.0, 2.0]), DimensionError, ["Q", "length 3"]),
    ("weights/shape", as_kwargs(mpc), dict(Q=np.eye(4)), DimensionError, ["Q", "(3, 3)"]),
    ("weights/bool", as_kwargs(mpc), dict(Q=True), InvalidTypeError, ["Q", "True"]),
    ("weights/text", as_kwargs(mpc), dict(Q="heavy"), InvalidTypeError, ["Q", "string"]),
    # ---- other numeric settings
    (
        "setting/NaN eps/OneStepQP",
        as_kwargs(one_step),
        dict(formulation="tikhonov", eps=np.nan),
        NonFiniteSettingError,
        ["eps", "finite"],
    ),
    ("setting/zero eps/OneStepQP", as_kwargs(one_step), dict(formulation="tikhonov", eps=0), InvalidParameterError, []),
    (
        "setting/NaN soft_weight/MPC",
        as_kwargs(mpc),
        dict(y_max=1.0, soft_weight=np.nan),
        NonFiniteSettingError,
        ["soft_weight"],
    ),
    ("setting/NaN tol/PerfectControl", lambda t: PerfectControl(PLANT, tol=t), np.nan, NonFiniteSettingError, ["tol"]),
    ("setting/horizon 0/MPC", lambda N: MPC(PLANT, N), 0, InvalidParameterError, ["horizon", ">= 1"]),
    # ---- the MPC's reference preview
    ("preview/length", mpc_plan, [1.0, 2.0], DimensionError, ["y_ref", "length ny = 3"]),
    ("preview/columns", mpc_plan, np.zeros((4, 2)), DimensionError, ["y_ref", "(T, 3)"]),
    ("preview/empty", mpc_plan, np.zeros((0, 3)), DimensionError, ["y_ref"]),
    ("preview/NaN", mpc_plan, [[0.0, np.nan, 0.0]], NonFiniteError, ["y_ref", "finite"]),
    ("preview/text", mpc_plan, "up", InvalidTypeError, ["y_ref", "string"]),
    # ---- solver options
    (
        "options/pairs/OneStepQP",
        as_kwargs(one_step),
        dict(solver_options=[("max_iter", 10)]),
        InvalidTypeError,
        ["solver_options", "mapping", "list"],
    ),
    ("options/text/MPC", as_kwargs(mpc), dict(solver_options="fast"), InvalidTypeError, ["solver_options", "str"]),
    ("options/key/MPC", as_kwargs(mpc), dict(solver_options={1: 2}), InvalidTypeError, ["solver_options", "key 1"]),
    ("options/pairs/make_solver", solver, [("max_iter", 10)], InvalidTypeError, ["options", "mapping"]),
    # ---- the solver layer: each mistake named, at construction (not at the first solve, not a traceback)
    (
        "formulation/list/OneStepQP",
        as_kwargs(one_step),
        dict(formulation=["min-norm"]),
        InvalidTypeError,
        ["formulation must be a string", "list"],
    ),
    ("options/osqp eps_abs text", solver, {"eps_abs": "x"}, InvalidTypeError, ["'eps_abs' must be a number", "str"]),
    ("options/osqp max_iter float", solver, {"max_iter": 1.5}, InvalidTypeError, ["'max_iter' must be an integer"]),
    ("options/osqp max_iter -1", solver, {"max_iter": -1}, InvalidParameterError, ["max_iter must be positive"]),
    ("options/primal_tolerance text", solver, {"primal_tolerance": "abc"}, InvalidParameterError, ["primal_tolerance"]),
    ("options/primal_tolerance None", solver, {"primal_tolerance": None}, InvalidParameterError, ["primal_tolerance"]),
    ("options/dual_tolerance -1", solver, {"dual_tolerance": -1}, InvalidParameterError, ["'dual_tolerance'", ">= 0"]),
    ("options/dual_tolerance NaN", solver, {"dual_tolerance": np.nan}, NonFiniteSettingError, ["'dual_tolerance'"]),
    *[
        (f"options/unknown/{name}", named_solver(name), {"bogus": 1}, InvalidParameterError, [name, "bogus"])
        for name in ("qpsolvers:daqp", "casadi:qpoases")
        if name in available_solvers()
    ],
    # ---- a solver library raising its own exception mid-loop: SolverError with the solver's name and message
    ("solver raises/osqp", raising_mid_loop, ValueError("boom"), SolverError, ["osqp", "ValueError: boom"]),
    *[
        (f"solver raises/{name}", raising_backend(name), KeyError("kaboom"), SolverError, [name, "KeyError", "kaboom"])
        for name in ("qpsolvers:daqp", "casadi:qpoases")
        if name in available_solvers()
    ],
    # ---- data too large, masked arrays
    (
        "plant/1e200 entries/diagnose",
        lambda big: Plant(big, big, big).diagnose(),
        np.full((2, 2), 1e200),
        NonFiniteError,
        ["CB = C B", "Rescale the plant's units"],
    ),
    (
        "masked/A",
        lambda A: Plant(A, PLANT.B, PLANT.C),
        masked(PLANT.A, [[0, 1], [0, 0]]),
        InvalidTypeError,
        ["A must be a plain array", "masked", "A.filled"],
    ),
    ("masked/B", lambda B: Plant(PLANT.A, B, PLANT.C), masked(PLANT.B, False), InvalidTypeError, ["B", "masked"]),
    ("masked/C", lambda C: Plant(PLANT.A, PLANT.B, C), masked(PLANT.C, False), InvalidTypeError, ["C", "masked"]),
    (
        "masked/x/PerfectControl",
        lambda x: PerfectControl(PLANT).control(x),
        masked(X0, [0, 1]),
        InvalidTypeError,
        ["x must be a plain array", "x.filled"],
    ),
    (
        "masked/x0/simulate",
        lambda x: simulate(PLANT, PerfectControl(PLANT), x, 3),
        masked(X0, False),
        InvalidTypeError,
        ["masked"],
    ),
    ("masked/x/OneStepQP", lambda x: OneStepQP(PLANT).control(x), masked(X0, [1, 0]), InvalidTypeError, ["masked"]),
    # ---- the plant
    ("plant/PerfectControl", PerfectControl, "paper-c", InvalidTypeError, ["plant must be a perfect_control.Plant"]),
    ("plant/OneStepQP", OneStepQP, "paper-c", InvalidTypeError, ["plant must be a perfect_control.Plant", "str"]),
    ("plant/MPC", lambda p: MPC(p, 3), "paper-c", InvalidTypeError, ["plant must be a perfect_control.Plant"]),
    ("plant/build_one_step_qp", build_one_step_qp, 3.0, InvalidTypeError, ["plant must be", "float"]),
    ("plant/PredictionModel", PredictionModel, None, InvalidTypeError, ["plant must be", "NoneType"]),
    (
        "plant/sparse_qp",
        lambda p: sparse_qp(p, 3, mpc_weights(PLANT), mpc_bounds(PLANT)),
        "paper-c",
        InvalidTypeError,
        ["plant must be"],
    ),
    (
        "plant/simulate",
        lambda p: simulate(p, PerfectControl(PLANT), X0, 3),
        "paper-c",
        InvalidTypeError,
        ["plant must be"],
    ),
    (
        "plant/simulate_batch",
        lambda p: simulate_batch(p, PerfectControl(PLANT), [X0], 3),
        "paper-c",
        InvalidTypeError,
        ["plant must be"],
    ),
    (
        "plant/compare_runs",
        lambda p: compare_runs(p, {"law": PerfectControl(PLANT)}, X0, 3),
        "paper-c",
        InvalidTypeError,
        ["plant must be"],
    ),
    # ---- a system's time base (from_statespace): scipy accepts any dt, so the plant checks it
    ("dt/text/from_statespace", from_dlti, "x", InvalidTypeError, ["dt must be a sample time", "'x'"]),
    ("dt/NaN/from_statespace", from_dlti, np.nan, NonFiniteSettingError, ["dt", "finite"]),
    ("dt/negative/from_statespace", from_dlti, -1, InvalidParameterError, ["dt", ">= 0", "-1"]),
    ("dt/complex/as_sample_time", as_sample_time, 1j, InvalidTypeError, ["dt", "complex"]),
    # ---- sizes that cannot fit in memory
    ("size/delay/Plant", lambda d: Plant(PLANT.A, PLANT.B, PLANT.C, d), 10**9, InvalidParameterError, ["delay"]),
    ("size/horizon/MPC", lambda N: MPC(PLANT, N), 10**6, InvalidParameterError, ["horizon", "memory"]),
    ("size/steps/simulate", lambda k: simulate(PLANT, PerfectControl(PLANT), X0, k), 10**12, InvalidParameterError, []),
    # ---- trajectory files
    ("trajectory/None/write_trajectory", lambda t: write_trajectory(t, "never.csv"), None, InvalidTypeError, ["traj"]),
    ("trajectory/metadata/write_trajectory", write_with_metadata, {"x": object()}, InvalidTypeError, ["metadata['x']"]),
    ("trajectory/metadata text/write_trajectory", write_with_metadata, "paper-c", InvalidTypeError, ["mapping"]),
]


@pytest.mark.parametrize(("make", "bad", "error", "words"), [r[1:] for r in ROWS], ids=[r[0] for r in ROWS])
def test_each_mistake_raises_its_one_class(make, bad, error, words):
    with pytest.raises(PerfectControlError) as info:
        make(bad)
    assert type(info.value) is error, f"{type(info.value).__name__}: {info.value}"
    for word in words:
        assert word in str(info.value), (word, str(info.value))


def test_a_nan_setting_is_caught_as_either_family():
    """``NonFiniteSettingError`` is a ``NonFiniteError`` and an ``InvalidParameterError`` (and a ``ValueError``)."""
    for make in (one_step, mpc):
        for catch in (NonFiniteError, InvalidParameterError, ValueError):
            with pytest.raises(catch):
                make(u_min=np.nan)


@pytest.mark.parametrize(
    ("kwargs", "error"),
    [
        (dict(u_min=np.nan), NonFiniteSettingError),
        (dict(u_max=-np.inf), InvalidParameterError),
        (dict(u_min=0.5, u_max=0.0), InvalidParameterError),
        (dict(u_min=[0.0, 0.0]), DimensionError),
        (dict(u_max=False), InvalidTypeError),
    ],
)
def test_the_one_step_qp_and_mpc_agree_on_input_bounds(kwargs, error):
    raised = []
    for make in (one_step, mpc, lambda **kw: input_bounds(kw.get("u_min"), kw.get("u_max"), PLANT.nu)):
        with pytest.raises(PerfectControlError) as info:
            make(**kwargs)
        raised.append(type(info.value))
    assert raised == [error] * 3


def test_as_bounds_accepts_scalars_vectors_columns_and_absent_sides():
    lo, hi = as_bounds(-1.0, [[1.0], [np.inf], [2.0]], ("lo", "hi"), 3)
    np.testing.assert_array_equal(lo, [-1.0, -1.0, -1.0])
    np.testing.assert_array_equal(hi, [1.0, np.inf, 2.0])
    assert not lo.flags.writeable and not hi.flags.writeable
    lo, hi = as_bounds(None, np.inf, ("lo", "hi"), 2)
    assert np.isneginf(lo).all() and np.isposinf(hi).all()
    lo, hi = as_bounds(0.5, 0.5, ("lo", "hi"), 2)  # an equality is a valid pair
    np.testing.assert_array_equal(lo, hi)


def test_as_weight_forms_and_defaults():
    np.testing.assert_array_equal(as_weight(None, "W", 2, 0.1), 0.1 * np.eye(2))
    np.testing.assert_array_equal(as_weight(2, "W", 2, 0.0), 2 * np.eye(2))
    np.testing.assert_array_equal(as_weight(np.array(3.0), "W", 2, 0.0), 3 * np.eye(2))
    np.testing.assert_array_equal(as_weight([1, 2], "W", 2, 0.0), np.diag([1.0, 2.0]))
    W = as_weight([[2.0, 1.0], [1.0, 2.0]], "W", 2, 0.0)
    assert not W.flags.writeable and np.array_equal(W, W.T)


def test_as_preview_holds_a_vector_and_a_short_preview():
    np.testing.assert_array_equal(as_preview([1.0, 2.0], "r", 3, 2), [[1.0, 2.0]] * 3)
    np.testing.assert_array_equal(as_preview([[0.0, 0.0], [1.0, 1.0]], "r", 3, 2), [[0, 0], [1, 1], [1, 1]])
    np.testing.assert_array_equal(as_preview(np.arange(10.0).reshape(5, 2), "r", 2, 2), [[0, 1], [2, 3]])
    np.testing.assert_array_equal(as_preview([[1.0], [2.0]], "r", 2, 2), [[1.0, 2.0]] * 2)  # a column
    np.testing.assert_array_equal(as_preview(None, "r", 2, 2), np.zeros((2, 2)))


def test_as_solver_options_copies_a_mapping():
    options = {"max_iter": 10}
    out = as_solver_options(options)
    assert out == options and out is not options
    assert as_solver_options(None) == {}


def test_as_plant_returns_the_plant_itself():
    assert as_plant(PLANT) is PLANT
    with pytest.raises(InvalidTypeError, match="model must be a perfect_control.Plant, got int"):
        as_plant(3, "model")


def test_the_qp_builders_take_bounds_and_weights_through_the_same_helpers():
    """mpc_bounds and the condensed QP of a validated setting: bounds as given, frozen."""
    b = mpc_bounds(PLANT, u_min=-0.1, u_max=[0.1, 0.2, 0.3, np.inf], y_min=None, y_max=1.0)
    np.testing.assert_array_equal(b.u_max, [0.1, 0.2, 0.3, np.inf])
    assert np.isneginf(b.y_min).all() and not b.u_min.flags.writeable
    qp = condensed_qp(PredictionModel(PLANT, 2), mpc_weights(PLANT, R=1e-3), b)
    assert qp.problem.n_constraints > 0


def test_as_dead_times_takes_one_number_or_one_per_channel():
    import numpy as np

    from perfect_control._validation import as_dead_times
    from perfect_control.errors import DimensionError, InvalidParameterError, InvalidTypeError, NonFiniteError

    assert as_dead_times(2, "input_delay", 3, integer=True).tolist() == [2.0, 2.0, 2.0]
    assert as_dead_times([0.5, 1.25], "input_delay", 2, integer=False).tolist() == [0.5, 1.25]
    for value, error, words in [
        ([1, 2, 3], DimensionError, "one per channel"),
        ([1.5, 2], InvalidParameterError, "input_delay\\[0\\].*whole number"),
        ([-1, 2], InvalidParameterError, "input_delay\\[0\\] must be >= 0"),
        ([np.inf, 2], NonFiniteError, "finite"),
        (True, InvalidTypeError, "a number"),
    ]:
        with pytest.raises(error, match=words):
            as_dead_times(value, "input_delay", 2, integer=True)
