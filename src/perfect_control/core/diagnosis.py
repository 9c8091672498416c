"""What the paper's theory says about a plant: ranks, the rank case, theorem conditions.

With ``M = C B``:

- *full rank* means ``rank M = min(nu, ny)``. If moreover ``rank M = ny``
  (so ``nu >= ny``, Remark 3) any right inverse gives ``y(k+d) = y_ref(k+d)``.
- *non-full rank* means ``rank M < min(nu, ny)``; the law then uses ``M^+``
  and only the part of the error in ``range(M)`` is cancelled:
  ``y(k+d) - y_ref = (I - M M^+)(f - y_ref)``, i.e.
  ``y(k+d) = M M^+ y_ref + (I - M M^+) f(k)``.
- *where a constant reference settles*: since ``f(k)`` lies in ``range(C)``,
  the second term vanishes when ``range(M) = range(C)``, i.e. when
  ``rank CB = rank C``; the output then settles after ``d`` steps at
  ``M M^+ y_ref``, the orthogonal projection of ``y_ref`` onto ``range(C)``.
  When ``rank CB < rank C`` it does not in general: ``(I - M M^+) f(k)``
  stays, and where the output settles (if it does) depends on the closed
  loop's dynamics. (Example: the ``A`` and ``C`` of the paper's example B
  with ``B = [1, .5]' [.5, -.3, .8]``, ``rank CB = 1 < rank C = 2``, settles
  ``4.2e-3`` away from that projection.) The theorem conditions imply
  ``rank CB = rank C = n``.
- *Theorem 2 / Theorem 4*: if ``rank B = n`` and ``rank C = n`` (the paper's
  "det B != 0, det C != 0"), then ``B M^+ C = I_n`` and the law with
  ``y_ref = 0`` drives the state to zero in ``d`` steps (deadbeat, all
  closed-loop poles at the origin), whether ``M`` has full rank or not.
- *Remark 1*: the plant is assumed controllable,
  ``rank [B, AB, ..., A^{n-1} B] = n``.
- *rank CB* is decided by the rule relative to the data ``C B`` is computed
  from, ``max(ny, n, nu) eps ||C|| ||B||``
  (:func:`~perfect_control.core.inverses.cb_rank`); a ``C B`` that is zero to
  rounding has rank 0, and the law then gives ``u = 0``. ``rank B``,
  ``rank C`` and the controllability rank use the rule relative to the
  matrix itself.
- *the closed loop* (beyond the paper): with ``Phi = (I - B X C) A``, the
  law's loop on ``xi(k) = x(k+d-1)``, and ``T = [A^(d-1), A^(d-2) B, ...,
  B]``, the loop is *output deadbeat* (``y(k) = 0`` for ``k >= d``, every
  initial state and history, ``y_ref = 0``) iff ``C Phi^j T = 0`` for
  ``j = 1..n``; *state deadbeat* (eq. 26: ``x(k) = 0`` for ``k >= d``) iff
  ``Phi T = 0``; *nilpotent* iff ``Phi^n T = 0``. Each ``= 0`` is decided
  against the rounding of the norms involved
  (:mod:`perfect_control.core._closed_loop` states the tolerance). The
  augmented closed loop's poles are ``eig(Phi)`` and ``(d-1) nu`` zeros; the
  loop is unstable when the spectral radius ``rho(Phi) > 1``. A
  non-minimum-phase plant makes the law's poles its transmission zeros, and
  ``diagnose`` says "unstable" with the growth factor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._closed_loop import loop_tests
from .delays import DelayStructure
from .inverses import cb_rank, law_inverse, numerical_rank, pinv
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
        Numerical ranks (see :mod:`perfect_control.core.inverses`): ``rank_CB``
        by the rule relative to the data, ``max(ny, n, nu) eps ||C|| ||B||``,
        the others relative to the matrix itself; ``tol`` overrides both.
    singular_values_CB:
        All singular values of ``C B``, largest first, so the margin of the
        rank decision can be seen.
    rank_tolerance_CB:
        The threshold used for ``rank_CB``.
    rank_rule_CB:
        How that threshold was obtained, e.g. ``"3 eps ||C|| ||B||"`` or ``"tol given"``.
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
        reach, ``range(C B)``.
    settles_at_projection:
        ``rank CB = rank C``: then ``range(C B) = range(C)``,
        ``output_projector`` is the projector onto ``range(C)``, and a
        constant reference settles after ``d`` steps at
        ``output_projector @ y_ref``. When False it does not in general (see
        the module docstring); compute the closed loop rather than assume.
    structure:
        How the state was built (:class:`~perfect_control.core.delays.DelayStructure`):
        the model's states, the delay-line states, the per-channel dead times.
        The ranks above are those of the realised plant the law acts on.
    output_deadbeat:
        ``C Phi^j T = 0`` for ``j = 1..n`` with ``Phi = (I - B X C) A``: under
        the law (``X = M^+``, or the inverse given to :func:`diagnose`) and
        ``y_ref = 0`` the output is zero from ``k = d`` on, for every initial
        state and input history.
    state_deadbeat:
        ``Phi T = 0`` (eq. 26): the state is zero from ``k = d`` on.
    nilpotent:
        ``Phi^n T = 0``: the augmented closed loop is nilpotent (all poles at 0).
    spectral_radius:
        ``max |eig(Phi)|``, the largest closed-loop pole modulus (the other
        ``(d-1) nu`` poles are 0); exactly 0 for a nilpotent loop, whose
        computed poles are rounding of zero poles.
    stable:
        ``spectral_radius < 1`` (beyond a relative band of ``1e-9`` around 1).
    stability:
        The verdict in words: ``"unstable: spectral radius 1.067 > 1, ..."``
        with the growth factor per step and what may help,
        ``"stable (spectral radius 0.73)"``, or ``"deadbeat: all poles at 0
        (...)"``.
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
    rank_rule_CB: str = ""
    settles_at_projection: bool = False
    output_deadbeat: bool = False
    state_deadbeat: bool = False
    nilpotent: bool = False
    spectral_radius: float = float("nan")
    stable: bool = False
    stability: str = ""

    @property
    def sigma_above_tolerance(self) -> float:
        """``sigma_r`` of ``C B``: the smallest singular value counted in ``rank_CB`` (``nan`` for rank 0)."""
        r = self.rank_CB
        return float(self.singular_values_CB[r - 1]) if r > 0 else float("nan")

    @property
    def sigma_below_tolerance(self) -> float:
        """``sigma_{r+1}`` of ``C B``: the largest singular value not counted (``nan`` when all are)."""
        s, r = self.singular_values_CB, self.rank_CB
        return float(s[r]) if r < s.size else float("nan")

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
        if self.rank_CB == 0:
            return (
                f"CB is zero to rounding ({shape}, rank CB = 0): no input reaches the outputs in d steps, "
                "and the law gives u = 0"
            )
        if not self.full_rank:
            return f"non-full rank ({shape}, rank CB = {self.rank_CB} < min(nu, ny) = {min(self.nu, self.ny)})"
        if self.output_tracking:
            return f"full rank, right-invertible ({shape}, rank CB = ny = {self.ny})"
        return f"full column rank, not right-invertible ({shape}, rank CB = nu = {self.nu} < ny)"

    def __str__(self) -> str:
        sv = ", ".join(f"{s:.3g}" for s in self.singular_values_CB)
        yes = {True: "yes", False: "no"}
        margin = self.rank_decision_margin
        close = "; a close call: a small change of the data or of tol would change rank CB" if margin < 100 else ""
        rule = f" = {self.rank_rule_CB}" if self.rank_rule_CB else ""
        around = ", ".join(
            f"{label} = {value:.3g}"
            for label, value in (("sigma_r", self.sigma_above_tolerance), ("sigma_r+1", self.sigma_below_tolerance))
            if value == value
        )
        decision = f"rank tolerance {self.rank_tolerance_CB:.2g}{rule}; {around}; margin {margin:.2g}{close}"
        projection = "yes (rank CB = rank C)" if self.settles_at_projection else "not in general (rank CB < rank C)"
        rows = [
            ("sizes", f"n = {self.n}, nu = {self.nu}, ny = {self.ny}, delay d = {self.delay}"),
            ("rank B, rank C, rank CB", f"{self.rank_B}, {self.rank_C}, {self.rank_CB}"),
            ("singular values of CB", sv or "(none)"),
            ("rank decision on CB", decision),
            ("case", self.case),
            ("exact output tracking", yes[self.output_tracking]),
            ("const. y_ref settles at C C^+ y_ref", projection),
            ("Theorem 2: rank B = rank C = n", yes[self.theorem_conditions]),
            ("deadbeat guaranteed (y_ref = 0)", yes[self.deadbeat_guaranteed]),
            ("controllable (Remark 1)", yes[self.controllable]),
        ]
        if self.stability:
            rows += [
                ("closed loop (law, y_ref = 0)", self.stability),
                ("output zero from k = d", yes[self.output_deadbeat]),
                ("state zero from k = d (eq. 26)", yes[self.state_deadbeat]),
            ]
        if self.structure is not None and (self.structure.delay_states or self.structure.dt is not None):
            rows.append(("state (realised)", str(self.structure)))
        width = max(len(k) for k, _ in rows)
        return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def _controllability_matrix(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``[B, (A/a) B, ..., (A/a)^{n-1} B]`` with ``a = max |A_ij|``: the rank of ``[B, AB, ..., A^{n-1} B]``.

    Scaling ``A`` by a positive number scales each block by a positive
    number, which leaves the rank unchanged, and keeps the blocks of one
    size: with ``A`` of entries ``1e200`` the powers overflowed (inf), and
    the relative rank rule compared ``B`` with ``A B`` a ``1e200`` times
    larger, so that a plant whose ``B`` alone has rank ``n`` was called
    uncontrollable.
    """
    a = float(np.abs(A).max(initial=0.0))
    As = A / a if a > 0 else A
    b = float(np.abs(B).max(initial=0.0))
    blocks = [B / b if b > 0 else B]
    for _ in range(A.shape[0] - 1):
        blocks.append(As @ blocks[-1])
    return np.hstack(blocks)


def diagnose(plant: Plant, tol: float | None = None, inverse="pinv") -> Diagnosis:
    """Diagnose ``plant``; ``tol`` overrides the rank threshold for every rank decision.

    ``inverse`` is the law's inverse of ``C B`` the closed-loop tests use,
    as :class:`~perfect_control.core.law.PerfectControl` takes it
    (``"pinv"`` by default, or an array, checked there).

    Raises
    ------
    NonFiniteError
        ``C B`` overflows (entries of ``C`` and ``B`` too large to multiply): rescale the plant.
    """
    decision = cb_rank(plant.C, plant.B, tol)
    M = plant.CB
    s = decision.singular_values
    rank_B = numerical_rank(plant.B, tol)
    rank_C = numerical_rank(plant.C, tol)
    rank_CB = decision.rank
    n = plant.n
    theorem = rank_B == n and rank_C == n
    X = pinv(M, decision.tolerance)
    projector = M @ X
    projector.setflags(write=False)
    if not (isinstance(inverse, str) and inverse == "pinv"):
        X = law_inverse(M, inverse, decision.tolerance, rank_CB)
    loop = loop_tests(plant.A, plant.B, plant.C, X, plant.delay, plant.nu - rank_CB)
    return Diagnosis(
        n=n,
        nu=plant.nu,
        ny=plant.ny,
        delay=plant.delay,
        rank_B=rank_B,
        rank_C=rank_C,
        rank_CB=rank_CB,
        singular_values_CB=s,
        rank_tolerance_CB=decision.tolerance,
        full_rank=rank_CB == min(plant.nu, plant.ny),
        output_tracking=rank_CB == plant.ny,
        theorem_conditions=theorem,
        deadbeat_guaranteed=theorem,
        controllable=numerical_rank(_controllability_matrix(plant.A, plant.B), tol) == n,
        output_projector=projector,
        structure=plant.structure,
        rank_rule_CB=decision.rule,
        settles_at_projection=rank_CB == rank_C,
        output_deadbeat=loop.output_deadbeat,
        state_deadbeat=loop.state_deadbeat,
        nilpotent=loop.nilpotent,
        spectral_radius=loop.spectral_radius,
        stable=loop.stable,
        stability=loop.stability,
    )
