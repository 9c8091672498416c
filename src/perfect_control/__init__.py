"""perfect-control: inverse-model ("perfect") control of delayed MIMO state-space plants.

The closed-form law of Feliks & Hunek (IEEE Access 2020), including the
non-full-rank case through the Moore–Penrose inverse of ``C B``, checked
against QP solvers and extended to MPC.
"""

from typing import TYPE_CHECKING

from .analysis.agreement import AgreementReport, AgreementRow, AgreementTolerance, compare_at_states, compare_runs
from .core.diagnosis import Diagnosis, diagnose
from .core.examples import PAPER_EXAMPLES, paper_example, quadruple_tank
from .core.inverses import (
    h_inverse,
    least_squares_inverse,
    least_squares_left_inverse,
    min_norm_right_inverse,
    numerical_rank,
    pinv,
    rank_factorization,
    sigma_inverse,
)
from .core.law import PerfectControl, control_zeros
from .core.minimum_energy import MinimumEnergy, MinimumEnergyControl, minimum_energy
from .core.plant import Plant
from .core.simulate import BatchTrajectory, Trajectory, simulate, simulate_batch
from .core.stabilising_inverse import StabilisingInverse, stabilising_inverse
from .core.steady_state import SteadyState, steady_state
from .core.zero_placement import ZeroPlacement, place_control_zeros
from .errors import (
    DimensionError,
    InfeasibleError,
    InvalidParameterError,
    InvalidTypeError,
    NonFiniteError,
    PerfectControlError,
    RankConditionError,
    SolverError,
    ZeroPlacementError,
)
from .io.plant_files import PlantFileError, PlantSpec, load_plant
from .io.results import read_trajectory, write_trajectory

if TYPE_CHECKING:  # the names below are imported on first use (see __getattr__)
    from .mpc.controller import MPC, MPCPlan
    from .qp.one_step import OneStepQP
    from .qp.prediction import PredictionModel
    from .solvers import QPProblem, QPSolution, SolveRecord, available_solvers, make_solver

#: Names whose modules import CasADi and the QP solvers: loaded on first access (PEP 562), so that
#: ``import perfect_control`` -- and the console script's ``--help`` and ``examples`` -- stay fast.
_LAZY = {
    "OneStepQP": "qp.one_step",
    "MPC": "mpc.controller",
    "MPCPlan": "mpc.controller",
    "PredictionModel": "qp.prediction",
    "QPProblem": "solvers",
    "QPSolution": "solvers",
    "SolveRecord": "solvers",
    "available_solvers": "solvers",
    "make_solver": "solvers",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'perfect_control' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__version__ = "0.1.0"

__all__ = [
    "Plant",
    "PerfectControl",
    "OneStepQP",
    "MPC",
    "MPCPlan",
    "PredictionModel",
    "make_solver",
    "available_solvers",
    "QPProblem",
    "SolveRecord",
    "QPSolution",
    "simulate",
    "Trajectory",
    "simulate_batch",
    "BatchTrajectory",
    "paper_example",
    "quadruple_tank",
    "PAPER_EXAMPLES",
    "Diagnosis",
    "diagnose",
    "numerical_rank",
    "rank_factorization",
    "pinv",
    "min_norm_right_inverse",
    "least_squares_left_inverse",
    "h_inverse",
    "sigma_inverse",
    "least_squares_inverse",
    "control_zeros",
    "place_control_zeros",
    "ZeroPlacement",
    "stabilising_inverse",
    "StabilisingInverse",
    "steady_state",
    "SteadyState",
    "minimum_energy",
    "MinimumEnergy",
    "MinimumEnergyControl",
    "load_plant",
    "PlantSpec",
    "PlantFileError",
    "write_trajectory",
    "read_trajectory",
    "compare_runs",
    "compare_at_states",
    "AgreementReport",
    "AgreementRow",
    "AgreementTolerance",
    "PerfectControlError",
    "DimensionError",
    "NonFiniteError",
    "InvalidParameterError",
    "InvalidTypeError",
    "RankConditionError",
    "ZeroPlacementError",
    "SolverError",
    "InfeasibleError",
    "__version__",
]
