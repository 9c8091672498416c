"""
A QP solver against the closed-form law
=======================================

The law ``u = (CB)^+ r`` is the minimum-norm minimiser of the one-step cost
``J(u) = ||CB u - r||^2``. Four QP formulations of that problem, solved by OSQP, in closed loop
on example C with a non-zero reference: ``min-norm`` and ``normal-equations`` agree with the law,
``least-squares`` returns another minimiser (its difference lies in ``ker(CB)``, same cost),
``tikhonov`` is biased by at most ``eps ||r|| / sigma_r^3``.
"""

import matplotlib.pyplot as plt
import numpy as np

from perfect_control import OneStepQP, PerfectControl, SolverError, compare_runs, paper_example
from perfect_control.mpc.relations import tikhonov_bound, tikhonov_input
from perfect_control.plotting import plot_agreement

plant, x0 = paper_example("C")
y_ref = np.ones(plant.ny)
controllers = {"law": PerfectControl(plant)}
for formulation in ("min-norm", "normal-equations", "least-squares", "tikhonov"):
    controllers[formulation] = OneStepQP(plant, formulation=formulation, solver="osqp")
report = compare_runs(plant, controllers, x0, 15, y_ref=y_ref)
print(report)

# %%
# The differences per controller: ``||u - u_law||`` and ``||y(k+d) - y_law(k+d)||``. The
# least-squares answer is far from the law's input but gives the same output.
rows = [r for r in report if r.controller != "law"]
fig = plot_agreement(
    [r.controller for r in rows],
    [r.max_du for r in rows],
    [r.max_dy for r in rows],
    tolerance=report.tolerance.u_threshold(max(r.max_u_law for r in rows)),
    title="Example C, OSQP: agreement with the law over 15 steps",
)

# %%
# The Tikhonov bias against its weight: the exact Tikhonov input ``(M'M + eps I)^-1 M'r`` moves
# away from the law linearly in ``eps``, under the bound ``eps ||r|| / sigma_r^3``; OSQP's
# answer follows it until the solver's own accuracy takes over at small ``eps``; where the
# package's acceptance checks find OSQP's answer inaccurate it raises ``SolverError`` instead of
# returning it (marked "refused" below).
law = PerfectControl(plant)
u_law = law.control(x0, None, y_ref)
eps_values = np.logspace(-10, -1, 10)
exact, bound, osqp, refused = [], [], [], []
for eps in eps_values:
    exact.append(np.linalg.norm(tikhonov_input(plant, eps, x0, None, y_ref) - u_law))
    bound.append(tikhonov_bound(plant, eps, x0, None, y_ref))
    try:
        u = OneStepQP(plant, formulation="tikhonov", solver="osqp", eps=eps).control(x0, None, y_ref)
        osqp.append(np.linalg.norm(u - u_law))
    except SolverError as exc:
        print(f"eps = {eps:.0e}: refused: {str(exc)[:100]}...")
        osqp.append(np.nan)
        refused.append(eps)
fig, ax = plt.subplots(figsize=(7, 4.5))
ax.loglog(eps_values, bound, "k--", label=r"bound $\varepsilon\|r\|/\sigma_r^3$")
ax.loglog(eps_values, np.maximum(exact, 1e-18), lw=4, alpha=0.5, label="exact Tikhonov bias")
ax.loglog(eps_values, np.maximum(osqp, 1e-18), "o:", label="OSQP")
if refused:
    ax.plot(refused, [min(bound)] * len(refused), "rx", ms=9, label="OSQP answer refused")
ax.set_xlabel(r"Tikhonov weight $\varepsilon$")
ax.set_ylabel(r"$\|u - u_{law}\|$")
ax.grid(True, which="both", alpha=0.3)
ax.legend()
ax.set_title("Example C: the Tikhonov bias and its bound")
fig.tight_layout()
plt.show()
