"""The least total input energy of perfect regulation, and a controller that spends no more.

Write ``xi(k) = x(k+d-1)``, the state the input ``u(k)`` first acts on, and
``M = C B``. Then ``xi(k+1) = A xi(k) + B u(k)``, ``y(k+d) = C A xi(k) + M
u(k)``, and the inputs given before ``k = 0`` fix

.. math::  \\xi(0) = A^{d-1} x_0 + \\sum_{p=1}^{d-1} A^{p-1} B \\, u(-p).

*Perfect regulation*, ``y(k) = 0`` for every ``k >= d``, is ``C A xi(k) + M
u(k) = 0`` for every ``k >= 0``; the problem is to meet it with the least
energy ``sum_{k>=0} ||u(k)||^2`` (``u(-d+1), ..., u(-1)`` are given, not
counted; ``y(0), ..., y(d-1)`` no input can move).

**The reduction to an LQ problem.** With ``r = rank M``, ``U_perp``
spanning the orthogonal complement of ``range(M)`` and ``N`` an orthonormal
basis of ``ker M`` (``nu - r`` columns, the *degrees of freedom*), the
constraint splits into ``E xi(k) = 0`` with ``E = U_perp^T C A`` (beyond
every input) and ``u(k) = -M^+ C A xi(k) + N w(k)``. Then

.. math::

    \\xi(k+1) = \\Phi_0 \\, \\xi(k) + B N w(k), \\qquad \\Phi_0 = (I - B M^+ C) A,

    \\lVert u(k) \\rVert^2 = \\lVert G \\xi(k) \\rVert^2 + \\lVert w(k) \\rVert^2,
    \\qquad G = M^+ C A,

because ``M^+ C A xi`` lies in ``range(M^T)``, orthogonal to ``ker M``. So
the energy is the cost of the infinite-horizon LQ problem with state ``xi``,
input ``w``, ``Q = G^T G`` and ``R = I``; ``w = 0`` is the Moore–Penrose law.

**When it is possible.** ``E = 0`` -- ``range(C A)`` inside ``range(M)`` --
when ``rank M = ny`` and when ``rank M = rank C`` (then ``range M = range C``;
e.g. under Theorem 2): perfect regulation is possible from every state, and
the Moore–Penrose law achieves it. Otherwise ``E xi(k) = 0`` must be kept
for every ``k``, which is possible exactly from the *output-nulling
subspace* ``V*``, the largest subspace inside ``ker E`` that ``Phi_0`` maps
into itself plus ``range(B N)`` (:attr:`MinimumEnergyControl.regulable_basis`);
from ``xi(0)`` outside it :func:`minimum_energy` raises
:class:`~perfect_control.errors.RankConditionError`. On ``V*`` the free
inputs that keep ``xi(k+1)`` in ``V*`` are ``w = F xi + L v`` with ``S = I -
V V^T``, ``F = -(S B N)^+ S Phi_0`` and ``L`` spanning ``ker(S B N)``;
``||w||^2 = ||F xi||^2 + ||v||^2``, so the same LQ problem is solved on ``V*``
with ``Phi_0 + B N F``, input ``B N L`` and ``G`` stacked over ``F``. The
loop across ``V*`` (the modes outside it) is not the controller's to choose:
when it is unstable, rounding that leaves ``V*`` grows.

**Which Riccati solution.** The least cost is the limit of the
finite-horizon ones, the *smallest* positive semidefinite solution of the
Riccati equation; it is the stabilising solution only when ``(G, Phi_0)`` is
detectable. The module therefore

1. removes the subspace the cost never sees (the unobservable subspace of
   ``(G, Phi_0)``: states with ``C A Phi_0^j xi = 0`` for every ``j``, on which
   ``Phi_0 = A``; free motions of the plant with zero output, left alone at no
   cost even when they grow);
2. on the rest keeps the *stabilisable subspace* ``W``: the states reachable
   by ``B N w`` plus the modal subspace of the poles inside the unit circle.
   From ``xi(0)`` outside ``W`` every perfect-regulating input has infinite
   energy: ``xi`` excites a mode with ``|lambda| >= 1`` that no free input
   reaches and that the forced input ``-M^+ C A xi`` sees, so it never decays
   (:attr:`MinimumEnergy.finite` is ``False``, ``energy`` is ``inf`` and
   :attr:`MinimumEnergy.reason` names the modes);
3. on ``W`` solves the Riccati equation
   (:func:`scipy.linalg.solve_discrete_are`; the Lyapunov equation when no
   free input reaches ``W``); ``(G, Phi_0)`` restricted to ``W`` is observable,
   so its stabilising solution ``P_W`` is the smallest one. The energy is
   then ``eta^T P_W eta`` with ``eta`` the coordinates of ``xi(0)`` in ``W``, and
   ``w = -K xi`` attains it.

**Special cases.** Without degrees of freedom (``rank M = nu``) the
perfect-regulating input is unique, the law's, and the energy is the sum of its
``||u||^2``: finite iff the seen part of ``xi(0)`` lies in the stable modal
subspace of ``Phi_0``. Under Theorem 2 (``rank B = rank C = n``) ``ker M = ker
B``, so ``B N = 0`` and ``Phi_0 = (I - B B^+) A = 0``: the free inputs cannot
help, the Moore–Penrose law is the minimum-energy one and the energy is ``||B^+ A
xi(0)||^2``, which is ``||B^+ A^d x_0||^2`` for a zero history.

Rounding: the zero tests (``U_perp^T C A = 0``, the unobservable,
reachable and output-nulling subspaces) count a singular value as zero when it is at most
``RTOL_FACTOR`` times the first-order rounding of the data it comes from
(see the helpers); a pole is inside the unit circle when ``|lambda| < 1 -
UNIT_CIRCLE_BAND`` (:mod:`~perfect_control.core._closed_loop`); ``xi(0)`` lies
in ``W`` (in ``V*``) when its component outside is at most ``SUBSPACE_RTOL``
times its norm (``SUBSPACE_RTOL = 1e-8``: far above the rounding of an
orthonormal basis, far below a component put in on purpose).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import RankConditionError
from ._closed_loop import RTOL_FACTOR, loop_matrix
from ._energy_lq import (
    SUBSPACE_RTOL,
    kernel_basis,
    norm,
    output_nulling_subspace,
    reduction_energy,
    solve_reduction,
)
from .inverses import pinv
from .law import PerfectControl
from .plant import Plant, as_plant

__all__ = ["MinimumEnergy", "MinimumEnergyControl", "minimum_energy"]

_EPS = float(np.finfo(np.float64).eps)


def _unreachable_output_map(plant: Plant, r: int) -> np.ndarray:
    """``E = U_perp^T C A``, the part of ``C A xi`` outside ``range(C B)``; an empty (0, n) matrix when it is zero.

    ``U_perp`` is computed from the SVD of ``M``; its angle to the exact
    complement is about ``max(dims) eps ||C|| ||B|| / sigma_r``, so ``||E||``
    counts as zero below ``RTOL_FACTOR`` times that times ``||C A||`` (plus
    ``n eps ||C|| ||A||``, the rounding of ``C A``).
    """
    M, C, A, B = plant.CB, plant.C, plant.A, plant.B
    ny = plant.ny
    if r == ny:
        return np.zeros((0, plant.n))
    U, s, _ = np.linalg.svd(M, full_matrices=True)
    CA = C @ A
    E = U[:, r:].T @ CA
    dims = max(plant.n, plant.nu, ny)
    angle = dims * _EPS * norm(C) * norm(B) / s[r - 1] if r > 0 else 0.0
    tol = RTOL_FACTOR * (angle * norm(CA) + dims * _EPS * norm(C) * norm(A))
    return E if norm(E) > tol else np.zeros((0, plant.n))


class MinimumEnergyControl(PerfectControl):
    """The perfect-regulation controller of least input energy: the law plus LQ feedback on its degrees of freedom.

    .. math::

        u(k) = -M^+ C A \\, \\xi(k) - N K \\xi(k) + M^+ y_{ref}(k+d), \\qquad
        \\xi(k) = A^{d-1} x(k) + \\sum_{p=1}^{d-1} A^{p-1} B \\, u(k-p),

    with ``N`` an orthonormal basis of ``ker CB`` and ``K`` the gain of the
    module docstring (``K = 0`` without degrees of freedom, or when they
    cannot lower the energy: the Moore–Penrose law). Since ``C B N = 0`` the
    output ``y(k+d)`` differs from the law's only through the states the free
    inputs move; with ``y_ref = 0``, from every state from which perfect
    regulation is possible, the output is zero from ``k = d`` and the total
    energy the least (:func:`minimum_energy`). The least-energy claim is for
    ``y_ref = 0``; a reference enters through the law's ``M^+ y_ref`` alone.

    It is a :class:`~perfect_control.core.law.PerfectControl` whose state and
    history gains carry the extra ``-N K A^(d-1)`` and ``-N K [B, A B, ...,
    A^(d-2) B]``: :meth:`control`, :meth:`closed_loop_matrix` and
    :meth:`deadbeat_steps` work as there, and :func:`~perfect_control.simulate` runs it.

    Parameters
    ----------
    plant:
        The plant.
    tol:
        Rank threshold of ``C B`` (:func:`~perfect_control.core.inverses.cb_rank`).

    Attributes
    ----------
    kernel_basis:
        ``N``, shape (nu, nu - rank CB).
    dof_gain:
        ``K``, shape (nu - rank CB, n): ``w = -K xi``.
    regulable_basis:
        An orthonormal basis of the subspace of ``xi(0)`` from which perfect
        regulation is possible, shape (n, v): the identity when ``range(C A)``
        lies inside ``range(C B)``, the output-nulling subspace ``V*``
        otherwise (module docstring).

    Raises
    ------
    SolverError
        The Riccati equation could not be solved.
    """

    def __init__(self, plant: Plant, tol: float | None = None) -> None:
        super().__init__(plant, inverse="pinv", tol=tol, reference="paper")
        plant = self.plant
        r, n, nu = self.rank_decision.rank, plant.n, plant.nu
        A, B, C, X = plant.A, plant.B, plant.C, self.inverse
        N = np.linalg.svd(plant.CB, full_matrices=True)[2][r:].T if r < nu else np.zeros((nu, 0))
        Phi0 = loop_matrix(A, B, C, X)
        G, a_scale = X @ (C @ A), norm(A)
        # B N is rounding when ker CB = ker B (Theorem 2): N's angle error is about eps ||C|| ||B|| / sigma_r
        sigma_r = self.rank_decision.sigma_above if r else 1.0
        b_scale = norm(B) * max(1.0, norm(C) * norm(B) / sigma_r)
        BN = B @ N
        E = _unreachable_output_map(plant, r)
        V = output_nulling_subspace(Phi0, BN, E, a_scale, b_scale)
        # on V: w = F xi + L v keeps xi(k+1) in V; ||w||^2 = ||F xi||^2 + ||v||^2 (orthogonal parts)
        if V.shape[1] == n:
            F, L = np.zeros((N.shape[1], n)), np.eye(N.shape[1])
        else:
            S = np.eye(n) - V @ V.T
            zero = RTOL_FACTOR * max(n, nu) * _EPS * b_scale
            F = -pinv(S @ BN, zero) @ (S @ Phi0)
            L = kernel_basis(S @ BN, zero)
        reduced = solve_reduction(V.T @ (Phi0 + BN @ F) @ V, V.T @ BN @ L, np.vstack([G, F]) @ V, a_scale, b_scale)
        self._reduction, self.regulable_basis = reduced, V
        self._perfect = E.shape[0] == 0  # range(C A) inside range(C B): the law itself regulates perfectly
        self._law_reduction = solve_reduction(Phi0, np.zeros((n, 0)), G, a_scale, b_scale)
        self.kernel_basis, self.dof_gain = N, L @ reduced.gain @ V.T - F
        NK = N @ self.dof_gain
        T = self._prediction_matrix()
        self.state_gain = self.state_gain - NK @ T[:, :n]
        self.history_gain = self.history_gain - NK @ T[:, n:]
        self._check_gains(*plant.free_response_matrices)
        self._gain = np.hstack([self.state_gain, self.history_gain, self.reference_gain])
        for a in (
            self.kernel_basis,
            self.dof_gain,
            self.regulable_basis,
            self.state_gain,
            self.history_gain,
            self._gain,
        ):
            a.setflags(write=False)

    def _prediction_matrix(self) -> np.ndarray:
        """``[A^(d-1), B, A B, ..., A^(d-2) B]``: ``xi(k) = x(k+d-1)`` from ``[x(k); vec(u_past)]`` (newest first)."""
        A, B, d = self.plant.A, self.plant.B, self.plant.delay
        blocks, AB = [], B
        for _ in range(d - 1):
            blocks.append(AB)
            AB = A @ AB
        return np.hstack([np.linalg.matrix_power(A, d - 1), *blocks])

    def predicted_state(self, x, u_past=None) -> np.ndarray:
        """``xi = x(k+d-1) = A^(d-1) x + sum_p A^(p-1) B u(k-p)``, the state ``u(k)`` first acts on."""
        return self._prediction_matrix() @ self.plant.augmented_state(x, u_past)

    @property
    def cost_matrix(self) -> np.ndarray:
        """``P`` with least energy ``xi^T P xi`` for every ``xi`` of finite energy, shape (n, n).

        ``P = V P_W V^T`` with ``V`` the basis of the stabilisable subspace
        ``W`` (module docstring), so ``P`` is zero on the states the output
        never sees (their energy is zero). For a state outside ``W`` (infinite
        energy) or outside ``V*`` (perfect regulation impossible) ``xi^T P
        xi`` is only the value of its part inside: :func:`minimum_energy` tells
        these cases apart.
        """
        V = self.regulable_basis @ self._reduction.basis
        return V @ self._reduction.cost @ V.T

    def __repr__(self) -> str:
        return f"MinimumEnergyControl({self.plant!r})"


def _poles_text(poles: np.ndarray) -> str:
    shown = sorted({round(float(abs(p)), 4) for p in poles}, reverse=True)
    return ", ".join(f"{p:.4g}" for p in shown)


@dataclass(frozen=True)
class MinimumEnergy:
    """The least total input energy of perfect regulation from an initial state, and a controller spending it.

    Attributes
    ----------
    energy:
        ``min sum_{k>=0} ||u(k)||^2`` over every input sequence with ``y(k) =
        0`` for all ``k >= d``; ``inf`` when every such input has infinite
        energy (see ``reason``).
    finite:
        Whether ``energy`` is finite.
    reason:
        One sentence: why the energy is what it is (the law already minimal,
        the degrees of freedom used, or which modes make it infinite).
    controller:
        A :class:`MinimumEnergyControl` whose closed loop, from this initial
        state and history, spends exactly ``energy`` (any perfect-regulating
        controller spends ``inf`` when ``finite`` is ``False``; this one still
        regulates perfectly). Outside ``range(C B)`` its loop across ``V*``
        may be unstable, and then the rounding that leaves ``V*`` grows in a
        long run.
    predicted_state:
        ``xi(0) = x(d-1)``, fixed by ``x0`` and the history.
    law_energy:
        The Moore–Penrose law's ``sum_{k>=0} ||u(k)||^2`` from the same state
        (``inf`` when it diverges); never below ``energy`` when ``range(C A)``
        lies inside ``range(C B)``. Otherwise the law does not keep ``y = 0``
        and its energy can be below.
    degrees_of_freedom:
        ``nu - rank CB``, the number of free inputs ``w``.
    spectral_radius:
        Of the controller's loop on ``xi``, ``Phi_0 - B N K``, on the whole
        state space. It can be 1 or more with finite energy: modes the output
        never sees are left alone, and the modes across ``V*`` are not the
        controller's to choose.
    """

    energy: float
    finite: bool
    reason: str
    controller: MinimumEnergyControl
    predicted_state: np.ndarray
    law_energy: float
    degrees_of_freedom: int
    spectral_radius: float


def _reason(
    energy: float, law: float, dof: int, excluded: np.ndarray, law_excluded: np.ndarray, regulable: tuple | None
) -> str:
    """The sentence of :attr:`MinimumEnergy.reason`; ``regulable`` is ``(dim V*, n)`` when ``range(C A)`` is not
    inside ``range(C B)``, else ``None``."""
    free = f"{dof} free input{'s' if dof != 1 else ''} in ker CB"
    if not np.isfinite(energy):
        free = (
            f"no free input reaches them (the {free} do not)"
            if dof
            else "the perfect-regulating input is unique (rank CB = nu: no degrees of freedom)"
        )
        return (
            f"infinite: x(d-1) excites modes of the loop with |pole| {_poles_text(excluded)} >= 1 that the output "
            f"sees and {free}, so every input keeping y(k >= d) = 0 persists or grows."
        )
    if regulable is not None:
        v, n = regulable
        how = (
            f"the {free} hold x(k+d-1) in it at this least energy"
            if dof
            else "the input keeping it there is unique (no degrees of freedom): the law's"
        )
        return (
            "range(C A) is not inside range(CB), so y(k >= d) = 0 can be kept only from a subspace of x(d-1) "
            f"(dimension {v} of {n}) which this x(d-1) lies in; {how}."
        )
    if dof == 0:
        return "the perfect-regulating input is unique (rank CB = nu: no degrees of freedom): it is the law's."
    if not np.isfinite(law):
        return (
            f"the Moore–Penrose law diverges here (modes at |pole| {_poles_text(law_excluded)}); the {free} "
            "stabilise them at this finite energy."
        )
    if law - energy <= SUBSPACE_RTOL * max(law, 1e-300):
        return f"the Moore–Penrose law is already of least energy: the {free} cannot lower it."
    return f"the {free} lower the energy from the Moore–Penrose law's {law:.6g}."


def minimum_energy(plant: Plant, x0, u_history=None, tol: float | None = None) -> MinimumEnergy:
    """The least input energy ``sum_{k>=0} ||u(k)||^2`` of perfect regulation (``y(k) = 0`` for ``k >= d``).

    The LQ problem on the degrees of freedom ``ker CB`` of the module
    docstring: ``energy = eta^T P_W eta`` with ``eta`` the coordinates of
    ``xi(0) = x(d-1)`` in the stabilisable subspace (inside ``V*`` when
    ``range(C A)`` is not inside ``range(C B)``), attained by
    :class:`MinimumEnergyControl`. Under Theorem 2 it is ``||B^+ A xi(0)||^2``
    (``||B^+ A^d x0||^2`` for a zero history), the Moore–Penrose law's.

    Parameters
    ----------
    plant:
        The plant.
    x0:
        The initial state ``x(0)``, length n.
    u_history:
        ``[u(-1), ..., u(-d+1)]``, shape (d-1, nu), newest first (as the
        law's ``u_past``); ``None`` means zeros. Given, not counted.
    tol:
        Rank threshold of ``C B`` (:func:`~perfect_control.core.inverses.cb_rank`).

    Returns
    -------
    MinimumEnergy
        ``energy`` (``inf`` when no perfect-regulating input has finite
        energy, with the ``reason``), the ``controller``, the law's energy.

    Raises
    ------
    RankConditionError
        Perfect regulation is impossible from this state: ``range(C A)`` is
        not inside ``range(C B)`` and ``x(d-1)`` lies outside the
        output-nulling subspace ``V*`` (module docstring).
    DimensionError, NonFiniteError
        ``x0`` or ``u_history`` of the wrong shape or not finite.

    Examples
    --------
    >>> import numpy as np
    >>> from perfect_control import minimum_energy, paper_example
    >>> plant, x0 = paper_example("C")                 # Theorem 2 holds
    >>> result = minimum_energy(plant, x0)
    >>> bool(np.isclose(result.energy, result.law_energy))
    True
    >>> B_pinv_Ad = np.linalg.pinv(plant.B) @ np.linalg.matrix_power(plant.A, plant.delay)
    >>> bool(np.isclose(result.energy, np.sum((B_pinv_Ad @ x0) ** 2)))
    True
    """
    plant = as_plant(plant)
    controller = MinimumEnergyControl(plant, tol=tol)
    xi = controller.predicted_state(x0, u_history)
    xi.setflags(write=False)
    V = controller.regulable_basis
    eta = V.T @ xi
    outside = norm(xi - V @ eta)
    if outside > SUBSPACE_RTOL * norm(xi):
        raise RankConditionError(
            f"perfect regulation is impossible from this initial state: rank CB = {controller.rank_decision.rank} "
            f"< ny = {plant.ny} and C A has a part outside range(CB) that no input reaches, so y(k >= d) = 0 can be "
            f"kept only from x(d-1) in a subspace of dimension {V.shape[1]} of {plant.n}; this x(d-1) has a part "
            f"of size {outside:.3g} (relative {outside / norm(xi):.3g}) outside it. "
            "MinimumEnergyControl(plant).regulable_basis spans the states it can start from."
        )
    energy, excluded = reduction_energy(controller._reduction, eta)
    law, law_excluded = reduction_energy(controller._law_reduction, xi)
    if controller._perfect:
        law = max(law, energy)  # the law is one of the candidates: rounding may put it a hair below
    dof = controller.kernel_basis.shape[1]
    loop = loop_matrix(plant.A, plant.B, plant.C, controller.inverse) - plant.B @ (
        controller.kernel_basis @ controller.dof_gain
    )
    rho = float(np.abs(np.linalg.eigvals(loop)).max()) if plant.n else 0.0
    return MinimumEnergy(
        energy=energy,
        finite=bool(np.isfinite(energy)),
        reason=_reason(
            energy, law, dof, excluded, law_excluded, None if controller._perfect else (V.shape[1], plant.n)
        ),
        controller=controller,
        predicted_state=xi,
        law_energy=law,
        degrees_of_freedom=dof,
        spectral_radius=rho,
    )
