"""What the paper's theory says about a plant: ranks, the rank case, theorem conditions.

With ``M = C B``:

- *full rank* means ``rank M = min(nu, ny)``. If moreover ``rank M = ny``
  (so ``nu >= ny``, Remark 3) any right inverse gives ``y(k+d) = y_ref(k+d)``.
- *non-full rank* means ``rank M < min(nu, ny)``; the law then uses ``M^+``
  and only the part of the error in ``range(M)`` is cancelled:
  ``y(k+d) - y_ref = (I - M M^+)(f - y_ref)``.
- *Theorem 2 / Theorem 4*: if ``rank B = n`` and ``rank C = n`` (the paper's
  "det B != 0, det C != 0"), then ``B M^+ C = I_n`` and the law with
  ``y_ref = 0`` drives the state to zero in ``d`` steps (deadbeat, all
  closed-loop poles at the origin), whether ``M`` has full rank or not.
- *Remark 1*: the plant is assumed controllable,
  ``rank [B, AB, ..., A^{n-1} B] = n``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .delays import DelayStructure
from .inverses import default_tolerance, numerical_rank, pinv, singular_values
from .plant import Plant

__all__ = ["Diagnosis", "diagnose"]


@dataclass(frozen=True)
class Diagnosis:
    """The rank structure of a plant and what the paper guarantees for it.

    Attributes
    ----------
    n, nu, ny, delay:
        The plant's sizes.
    rank_B, rank_C, rank_CB:
        Numerical ranks under ``tolerance`` rule (see :mod:`perfect_control.core.inverses`).
    singular_values_CB:
        All singular values of ``C B``, largest first, so the margin of the
        rank decision can be seen.
    rank_tolerance_CB:
        The threshold used for ``rank_CB``.
    full_rank:
        ``rank CB = min(nu, ny)``.
    output_tracking:
        ``rank CB = ny``: every reference is reached exactly after ``d`` steps.
    theorem_conditions:
        ``rank B = n`` and ``rank C = n`` (Theorem 2).
    deadbeat_guaranteed:
        The paper's theorems guarantee the deadbeat closed loop (same as
        ``theorem_conditions``). When False the closed loop may still be
        deadbeat; compute its poles rather than assume.
    controllable:
        Remark 1: the controllability matrix has rank ``n``.
    output_projector:
        ``M M^+``, the orthogonal projector onto the outputs the law can
        reach, ``range(C B)``. Under the theorem conditions this equals the
        projector onto ``range(C)`` and a constant reference settles at
        ``output_projector @ y_ref``.
    structure:
        How the state was built (:class:`~perfect_control.core.delays.DelayStructure`):
        the model's states, the delay-line states, the per-channel dead times.
        The ranks above are those of the realised plant the law acts on.
    """

    n: int
    nu: int
    ny: int
    delay: int
    rank_B: int
    rank_C: int
    rank_CB: int
    singular_values_CB: np.ndarray
    rank_tolerance_CB: float
    full_rank: bool
    output_tracking: bool
    theorem_conditions: bool
    deadbeat_guaranteed: bool
    controllable: bool
    output_projector: np.ndarray
    structure: DelayStructure | None = None

    @property
    def rank_decision_margin(self) -> float:
        """How clear the rank decision on CB was: ``min(sigma_r / tol, tol / sigma_{r+1})``.

        Infinite where there is nothing on one side. A margin near 1 means a
        singular value lies close to the threshold, so a small change of data
        or of ``tol`` would change ``rank_CB``.
        """
        s, tol, r = self.singular_values_CB, self.rank_tolerance_CB, self.rank_CB
        above = s[r - 1] / tol if r > 0 and tol > 0 else np.inf
        below = tol / s[r] if r < s.size and s[r] > 0 else np.inf
        return float(min(above, below))

    @property
    def case(self) -> str:
        """A one-line description of the rank case, in the paper's terms."""
        shape = "nu < ny" if self.nu < self.ny else ("nu = ny" if self.nu == self.ny else "nu > ny")
        if not self.full_rank:
            return f"non-full rank ({shape}, rank CB = {self.rank_CB} < min(nu, ny) = {min(self.nu, self.ny)})"
        if self.output_tracking:
            return f"full rank, right-invertible ({shape}, rank CB = ny = {self.ny})"
        return f"full column rank, not right-invertible ({shape}, rank CB = nu = {self.nu} < ny)"

    def __str__(self) -> str:
        sv = ", ".join(f"{s:.3g}" for s in self.singular_values_CB)
        yes = {True: "yes", False: "no"}
        margin = self.rank_decision_margin
        close = (
            f"; values below it count as zero; a close call: the nearest singular value is only {margin:.2g}x "
            "from it, a small change of the data or of tol would change rank CB"
            if margin < 10
            else f"; values below it count as zero, the nearest is {margin:.2g}x from it"
            if np.isfinite(margin)
            else "; values below it count as zero"
        )
        rows = [
            ("sizes", f"n = {self.n}, nu = {self.nu}, ny = {self.ny}, delay d = {self.delay}"),
            ("rank B, rank C, rank CB", f"{self.rank_B}, {self.rank_C}, {self.rank_CB}"),
            ("singular values of CB", f"{sv}  (rank tolerance {self.rank_tolerance_CB:.2g}{close})"),
            ("case", self.case),
            ("exact output tracking", yes[self.output_tracking]),
            ("Theorem 2: rank B = rank C = n", yes[self.theorem_conditions]),
            ("deadbeat guaranteed (y_ref = 0)", yes[self.deadbeat_guaranteed]),
            ("controllable (Remark 1)", yes[self.controllable]),
        ]
        if self.structure is not None and (self.structure.delay_states or self.structure.dt is not None):
            rows.append(("state (realised)", str(self.structure)))
        width = max(len(k) for k, _ in rows)
        return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def _controllability_matrix(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    blocks = [B]
    for _ in range(A.shape[0] - 1):
        blocks.append(A @ blocks[-1])
    return np.hstack(blocks)


def diagnose(plant: Plant, tol: float | None = None) -> Diagnosis:
    """Diagnose ``plant``; ``tol`` overrides the rank threshold for every rank decision."""
    M = plant.CB
    s = singular_values(M, "CB")
    rank_B = numerical_rank(plant.B, tol)
    rank_C = numerical_rank(plant.C, tol)
    rank_CB = numerical_rank(M, tol)
    n = plant.n
    theorem = rank_B == n and rank_C == n
    projector = M @ pinv(M, tol)
    projector.setflags(write=False)
    return Diagnosis(
        n=n,
        nu=plant.nu,
        ny=plant.ny,
        delay=plant.delay,
        rank_B=rank_B,
        rank_C=rank_C,
        rank_CB=rank_CB,
        singular_values_CB=s,
        rank_tolerance_CB=default_tolerance(s, M.shape) if tol is None else float(tol),
        full_rank=rank_CB == min(plant.nu, plant.ny),
        output_tracking=rank_CB == plant.ny,
        theorem_conditions=theorem,
        deadbeat_guaranteed=theorem,
        controllable=numerical_rank(_controllability_matrix(plant.A, plant.B), tol) == n,
        output_projector=projector,
        structure=plant.structure,
    )
