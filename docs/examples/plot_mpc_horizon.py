"""
MPC against the law: the horizon trade
======================================

With a positive input weight ``R``, MPC is not an inverse: it trades the law's deadbeat
response for lower input energy. Two plants, ``y_ref = 0``, ``Q = I``, ``R = 0.1 I``,
``R_delta = 0``:

- the paper's example C, a fast plant: the horizon stops mattering after two or three steps;
- a seeded random plant with a slow mode (spectral radius 0.97) whose inverse is internally
  unstable: the law keeps the outputs at zero with inputs that grow without bound, MPC keeps
  the inputs bounded and settles the outputs, better with a longer horizon.
"""

import matplotlib.pyplot as plt
import numpy as np

from perfect_control import Plant, paper_example
from perfect_control.core.random_plants import random_plant
from perfect_control.mpc.relations import compare_horizons
from perfect_control.tables import format_table

rng = np.random.default_rng(1)
slow = random_plant(rng, 4, 2, 2, delay=2, spectral_radius=0.97)
slow = Plant(slow.A, slow.B, slow.C, slow.delay, name="slow-random")
x0_slow = rng.normal(size=4)
plant_c, x0_c = paper_example("C")

horizons = [1, 2, 3, 5, 10, 20]
studies = {}
for plant, x0 in ((plant_c, x0_c), (slow, x0_slow)):
    studies[plant.name] = compare_horizons(plant, x0, horizons, 40, Q=1.0, R=0.1, R_delta=0.0)
    print(plant.name)
    print(format_table(*studies[plant.name].table()))
    print()

# %%
# Per horizon: the output cost from the delay on, ``sum_{k >= d} ||y(k)||^2`` (the outputs an input
# can still change; the law's is zero to rounding), and the largest input; dashed: the law.
fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9.5, 3.8))
for name, study in studies.items():
    mpc = [study.row(f"MPC N={N}") for N in horizons]
    ax1.semilogy(horizons, [r.output_cost for r in mpc], "o-", label=f"MPC, {name}")
    ax2.semilogy(horizons, [r.max_abs_u for r in mpc], "o-", label=f"MPC, {name}")
    line = ax2.axhline(study.row("law").max_abs_u, ls="--", lw=1)
    line.set_color(ax2.lines[-2].get_color())
ax1.set_xlabel("horizon N")
ax1.set_ylabel(r"output cost $\sum_{k \geq d} \|y(k)\|^2$")
ax1.legend(fontsize="small")
ax2.set_xlabel("horizon N")
ax2.set_ylabel("max |u| (dashed: the law)")
ax2.legend(fontsize="small")
fig.tight_layout()

# %%
# On the slow plant: the law's outputs are zero after the delay while its inputs explode; MPC's
# inputs stay small and its outputs settle.
study = studies["slow-random"]
fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9.5, 3.8))
for label in ("law", "MPC N=1", "MPC N=20"):
    t = study.row(label).trajectory
    ax1.plot(np.abs(t.y).max(axis=1), drawstyle="steps-post", label=label)
    ax2.semilogy(np.maximum(np.abs(t.u).max(axis=1), 1e-16), drawstyle="steps-post", label=label)
ax1.axvline(slow.delay, color="0.5", ls=":")
ax1.set_xlabel("k")
ax1.set_ylabel(r"$\max_i |y_i(k)|$")
ax1.legend()
ax2.set_xlabel("k")
ax2.set_ylabel(r"$\max_i |u_i(k)|$")
ax2.legend()
fig.suptitle("slow-random plant: law against MPC (Q = I, R = 0.1 I)")
fig.tight_layout()
plt.show()
