"""
The paper's example C: deadbeat in the non-full-rank case
=========================================================

Example C of Feliks & Hunek (2020) has ``nu = 4`` inputs, ``ny = 3`` outputs, ``n = 2`` states
and a delay ``d = 3``. ``CB`` is 3 x 4 of rank 2: no input can set all three outputs. Because
``rank B = rank C = n``, Theorem 2 still applies: with a zero reference the law
``u = -(CB)^+ f(k)`` brings the state to zero after ``d`` steps, and every closed-loop pole is
at the origin.
"""

import matplotlib.pyplot as plt
import numpy as np

from perfect_control import PerfectControl, paper_example, simulate
from perfect_control.plotting import plot_trajectory

plant, x0 = paper_example("C")
print(plant.diagnose())

# %%
# The closed loop with ``y_ref = 0``: every output (and the state) is zero from ``k = d`` on.
law = PerfectControl(plant)
traj = simulate(plant, law, x0, steps=10)
print("max |y(k)| for k >= d:", np.abs(traj.y[plant.delay :]).max())
print("nilpotent after", law.deadbeat_steps(), "steps")
fig = plot_trajectory(traj, title="Example C, y_ref = 0: deadbeat after d = 3 steps")

# %%
# The computed closed-loop poles are not exactly zero: an eigenvalue solver returns an m-fold
# zero pole perturbed by about ``eps^(1/m)``. The loop is nilpotent all the same (its third
# power is zero to rounding), so the poles are all 0.
poles = law.closed_loop_poles()
print("computed |poles|:", np.sort(np.abs(poles))[::-1])
Acl = law.closed_loop_matrix()
print("||A_cl^3|| =", np.linalg.norm(np.linalg.matrix_power(Acl, 3)))

# %%
# A constant non-zero reference is not reached (Theorem 1): the output settles after ``d``
# steps at the orthogonal projection of ``y_ref`` onto ``range(C)``.
y_ref = np.array([1.0, 0.0, -1.0])
traj_ref = simulate(plant, law, x0, steps=10, y_ref=y_ref)
P = plant.diagnose().output_projector
print("projection P y_ref:", P @ y_ref)
print("max |y - P y_ref| for k >= d:", np.abs(traj_ref.y[plant.delay :] - P @ y_ref).max())
fig = plot_trajectory(traj_ref, title="Example C, y_ref = (1, 0, -1): the output settles at P y_ref")
plt.show()
