"""What solvers' numeric exit codes mean, for the status texts of the adapters.

Two solvers report a bare integer through the interfaces used here (DAQP
through qpsolvers and CasADi, HPIPM through CasADi 3.8, which leaves CasADi's
unified status at ``SOLVER_RET_UNKNOWN`` for most of them). The tables say
which codes certify that the constraints are infeasible, so that those raise
:class:`~perfect_control.errors.InfeasibleError` instead of a plain
:class:`~perfect_control.errors.SolverError`.
"""

from __future__ import annotations

__all__ = ["DAQP_EXIT_FLAGS", "DAQP_INFEASIBLE", "HPIPM_STATUS", "HPIPM_INFEASIBLE", "exit_text"]

#: DAQP's exit flags (https://darnstrom.github.io/daqp/parameters, "Exit flags"). ``0`` is not one of
#: them: CasADi 3.8's DAQP plugin leaves it when DAQP did not complete a solve (for instance on a singular
#: Hessian, which DAQP's set-up refuses).
DAQP_EXIT_FLAGS: dict[int, str] = {
    2: "soft optimal",
    1: "optimal",
    0: "no exit flag: DAQP did not complete a solve (seen when the Hessian is singular)",
    -1: "infeasible",
    -2: "cycling detected",
    -3: "unbounded problem",
    -4: "iteration limit reached",
    -5: "nonconvex problem",
    -6: "initial working set overdetermined",
}
#: The DAQP exit flag that certifies infeasible constraints.
DAQP_INFEASIBLE = -1

#: HPIPM's ``hpipm_status`` (hpipm_common.h). An interior-point method without a homogeneous
#: embedding: only inconsistent equality rows are certified; on infeasible inequalities it typically
#: stops at the minimum step length (2) or the iteration limit (1), which prove nothing.
HPIPM_STATUS: dict[int, str] = {
    0: "success",
    1: "maximum iteration number reached",
    2: "minimum step length reached; HPIPM cannot certify infeasibility, the constraints may be infeasible",
    3: "NaN in the solution",
    4: "inconsistent equality constraints",
}
#: The HPIPM status that certifies infeasible constraints.
HPIPM_INFEASIBLE = 4


def exit_text(table: dict[int, str], code: int) -> str:
    """``table[code]``, or ``"unknown exit code"`` for a code the table does not list."""
    return table.get(int(code), "unknown exit code")
