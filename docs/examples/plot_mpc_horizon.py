"""
MPC against the law: the horizon trade
======================================

With a positive input weight ``R``, MPC is not an inverse: it trades the law's deadbeat
response for lower input energy. On example C with ``y_ref = 0``, ``Q = I``, ``R = 0.1 I``,
``R_delta = 0``: the law has zero output cost after the delay; MPC's output cost falls with the
horizon ``N`` and it spends less input energy than the law.
"""

import matplotlib.pyplot as plt

from perfect_control import paper_example
from perfect_control.mpc.relations import compare_horizons
from perfect_control.tables import format_table

plant, x0 = paper_example("C")
horizons = [1, 2, 3, 5, 8, 12, 20]
study = compare_horizons(plant, x0, horizons, 25, Q=1.0, R=0.1, R_delta=0.0)
print(format_table(*study.table()))

# %%
# Output cost after the delay and input energy, per horizon, against the law's.
law = study.row("law")
mpc = [study.row(f"MPC N={N}") for N in horizons]
fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9, 3.8))
ax1.semilogy(horizons, [max(r.output_cost, 1e-20) for r in mpc], "o-", label="MPC")
ax1.axhline(max(law.output_cost, 1e-20), color="k", ls="--", label="law")
ax1.set_xlabel("horizon N")
ax1.set_ylabel(r"$\sum_{k \geq d} \|y(k)\|^2$")
ax1.legend()
ax2.plot(horizons, [r.energy for r in mpc], "o-", label="MPC")
ax2.axhline(law.energy, color="k", ls="--", label="law")
ax2.set_xlabel("horizon N")
ax2.set_ylabel(r"$\sum_k \|u(k)\|^2$")
ax2.legend()
fig.suptitle("Example C: MPC (Q = I, R = 0.1 I) against the perfect control law")
fig.tight_layout()

# %%
# The outputs of the law and of MPC at two horizons.
fig, ax = plt.subplots(figsize=(7, 3.8))
for r in (law, study.row("MPC N=1"), study.row("MPC N=20")):
    y = r.trajectory.y
    ax.plot(abs(y).max(axis=1), drawstyle="steps-post", label=r.label)
ax.axvline(plant.delay, color="0.5", ls=":")
ax.set_xlabel("k")
ax.set_ylabel(r"$\max_i |y_i(k)|$")
ax.set_yscale("symlog", linthresh=1e-6)
ax.legend()
fig.tight_layout()
plt.show()
