"""The least total input energy of perfect regulation, and a controller that spends no more.

Write ``xi(k) = x(k+d-1)``, the state the input ``u(k)`` first acts on, and
``M = C B``. Then ``xi(k+1) = A xi(k) + B u(k)``, ``y(k+d) = C A xi(k) + M
u(k)``, and the inputs given before ``k = 0`` fix

.. math::  \\xi(0) = A^{d-1} x_0 + \\sum_{p=1}^{d-1} A^{p-1} B \\, u(-p).

*Perfect regulation*, ``y(k) = 0`` for every ``k >= d``, is ``C A xi(k) + M
u(k) = 0`` for every ``k >= 0``; the problem is to meet it with the least
``E = sum_{k>=0} ||u(k)||^2`` (``u(-d+1), ..., u(-1)`` are given, not
counted; ``y(0), ..., y(d-1)`` no input can move).

**When it is possible.** With ``r = rank M`` and ``U_perp`` spanning the
orthogonal complement of ``range(M)``, the part ``U_perp^T C A xi(k)`` is
beyond every input, so perfect regulation from every initial state needs
``range(C A)`` inside ``range(M)``. That holds when ``rank M = ny`` and when
``rank M = rank C`` (then ``range M = range C``; e.g. under Theorem 2); other
plants are refused (:class:`~perfect_control.errors.RankConditionError`).

**The reduction to an LQ problem.** The inputs that meet the constraint are
``u(k) = -M^+ C A xi(k) + N w(k)``, ``N`` an orthonormal basis of ``ker M``
(``nu - r`` columns, the *degrees of freedom*), and then

.. math::

    \\xi(k+1) = \\Phi_0 \\, \\xi(k) + B N w(k), \\qquad \\Phi_0 = (I - B M^+ C) A,

    \\lVert u(k) \\rVert^2 = \\lVert G \\xi(k) \\rVert^2 + \\lVert w(k) \\rVert^2,
    \\qquad G = M^+ C A,

because ``M^+ C A xi`` lies in ``range(M^T)``, orthogonal to ``ker M``. So
``E`` is the cost of the infinite-horizon LQ problem with state ``xi``, input
``w``, ``Q = G^T G`` and ``R = I``; ``w = 0`` is the Moore–Penrose law.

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
   so its stabilising solution ``P_W`` is the smallest one. Then ``E =
   eta^T P_W eta`` with ``eta`` the coordinates of ``xi(0)`` in ``W``, and
   ``w = -K xi`` attains it.

**Special cases.** Without degrees of freedom (``rank M = nu``) the
perfect-regulating input is unique, the law's, and ``E`` is the sum of its
``||u||^2``: finite iff the seen part of ``xi(0)`` lies in the stable modal
subspace of ``Phi_0``. Under Theorem 2 (``rank B = rank C = n``) ``ker M = ker
B``, so ``B N = 0`` and ``Phi_0 = (I - B B^+) A = 0``: the free inputs cannot
help, the Moore–Penrose law is the minimum-energy one and ``E = ||B^+ A
xi(0)||^2``, which is ``||B^+ A^d x_0||^2`` for a zero history.

Rounding: the zero tests (``U_perp^T C A = 0``, the unobservable and
reachable subspaces) count a singular value as zero when it is at most
``RTOL_FACTOR`` times the first-order rounding of the data it comes from
(see the helpers); a pole is inside the unit circle when ``|lambda| < 1 -
UNIT_CIRCLE_BAND`` (:mod:`~perfect_control.core._closed_loop`); ``xi(0)`` lies
in ``W`` when its component outside is at most ``SUBSPACE_RTOL ||xi_seen||``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from ..errors import NonFiniteError, RankConditionError, SolverError
from ._closed_loop import RTOL_FACTOR, UNIT_CIRCLE_BAND, loop_matrix
from .law import PerfectControl
from .plant import Plant, as_plant

__all__ = ["MinimumEnergy", "MinimumEnergyControl", "minimum_energy", "SUBSPACE_RTOL"]

#: Relative size of the component of ``xi(0)`` outside the stabilisable
#: subspace below which it counts as inside: ``1e-8``, far above the rounding
#: of an orthonormal basis (``n eps`` times the conditioning of the subspace)
#: and far below a component a user would put in on purpose.
SUBSPACE_RTOL = 1e-8

_EPS = float(np.finfo(np.float64).eps)


def _norm(M: np.ndarray) -> float:
    return float(np.linalg.norm(M, 2)) if M.size else 0.0


def _range_basis(M: np.ndarray, tol: float) -> np.ndarray:
    """An orthonormal basis of ``range(M)``: the left singular vectors whose singular value exceeds ``tol``."""
    if M.size == 0:
        return np.zeros((M.shape[0], 0))
    U, s, _ = np.linalg.svd(M, full_matrices=False)
    return U[:, s > tol]


def _complement(V: np.ndarray) -> np.ndarray:
    """An orthonormal basis of the orthogonal complement of the columns of ``V`` (orthonormal)."""
    n, k = V.shape
    if k == 0:
        return np.eye(n)
    U = np.linalg.svd(V, full_matrices=True)[0]
    return U[:, k:]


def _seen_subspace(Phi: np.ndarray, G: np.ndarray, a_scale: float) -> np.ndarray:
    """An orthonormal basis of the orthogonal complement of the unobservable subspace of ``(G, Phi)``.

    The unobservable subspace is the kernel of ``[G; G Phi; ...; G Phi^(n-1)]``,
    computed with ``G`` scaled to unit norm and ``Phi`` divided by
    ``max(||Phi||, a_scale)`` (a positive scaling per block leaves the kernel
    unchanged; ``a_scale = ||A||`` keeps a ``Phi`` that is rounding of zero,
    as under Theorem 2, from being blown up to unit norm). Block ``j`` carries a rounding of about
    ``(j + 1) n eps``, so a singular value counts as zero when it is at most
    ``RTOL_FACTOR n^2 max(rows) eps`` (the stacked matrix has norm at most
    ``sqrt(n)``).
    """
    n = Phi.shape[0]
    g, p = _norm(G), max(_norm(Phi), a_scale)
    if g == 0.0:
        return np.zeros((n, 0))
    Gs, Ps = G / g, (Phi / p if p > 0 else Phi)
    blocks = [Gs]
    for _ in range(n - 1):
        blocks.append(blocks[-1] @ Ps)
    O = np.vstack(blocks)
    _, s, Vt = np.linalg.svd(O, full_matrices=False)
    tol = RTOL_FACTOR * n * n * max(O.shape) * _EPS
    return Vt[s > tol].T


def _reachable_subspace(A: np.ndarray, B: np.ndarray, b_scale: float) -> np.ndarray:
    """An orthonormal basis of ``range [B, A B, ..., A^(n-1) B]`` (orthonormal Krylov iteration).

    ``B`` counts as zero below ``RTOL_FACTOR max(n, m) eps b_scale`` (``b_scale``
    the size of its rounding: for ``B N``, ``||B||`` times the conditioning
    ``||C|| ||B|| / sigma_r`` of the computed ``N``); each new
    direction ``A V`` (``V`` orthonormal) below ``RTOL_FACTOR n eps max(1, ||A||)``.
    """
    n, m = B.shape
    R = _range_basis(B, RTOL_FACTOR * max(n, m, 1) * _EPS * b_scale)
    tol = RTOL_FACTOR * max(n, 1) * _EPS * max(1.0, _norm(A))
    while 0 < R.shape[1] < n:
        grown = _range_basis(np.hstack([R, A @ R]), tol)
        if grown.shape[1] <= R.shape[1]:
            break
        R = grown
    return R


def _stable_subspace(A: np.ndarray) -> np.ndarray:
    """An orthonormal basis of the modal subspace of the poles with ``|lambda| < 1 - UNIT_CIRCLE_BAND`` (ordered Schur)."""
    if A.shape[0] == 0:
        return np.zeros((0, 0))
    inside = (1.0 - UNIT_CIRCLE_BAND) ** 2
    _, Z, sdim = scipy.linalg.schur(A, output="real", sort=lambda re, im: re * re + im * im < inside)
    return Z[:, :sdim]


@dataclass(frozen=True)
class _EnergyReduction:
    """The LQ problem on the degrees of freedom, solved once per plant (module docstring).

    ``basis`` (n x w) is ``W`` in the coordinates of ``xi``; ``cost`` (w x w)
    is ``P_W``; ``gain`` (m x n) is ``K`` of ``w = -K xi``; ``seen`` (n x o) the
    basis of the seen part; ``excluded`` the poles of the modes outside ``W``.
    """

    basis: np.ndarray
    cost: np.ndarray
    gain: np.ndarray
    seen: np.ndarray
    excluded: np.ndarray


def _solve_reduction(
    Phi: np.ndarray, BN: np.ndarray, G: np.ndarray, a_scale: float, b_scale: float
) -> _EnergyReduction:
    """Minimise ``sum ||G xi||^2 + ||w||^2`` subject to ``xi(k+1) = Phi xi + BN w`` (steps 1-3 of the module docstring)."""
    n, m = BN.shape
    T = _seen_subspace(Phi, G, a_scale)
    A_o, B_o, G_o = T.T @ Phi @ T, T.T @ BN, G @ T
    o = T.shape[1]
    reach = _reachable_subspace(A_o, B_o, b_scale)
    stable = _stable_subspace(A_o)
    span = np.hstack([reach, stable])
    W = _range_basis(span, RTOL_FACTOR * max(o, 1) * _EPS)  # both parts orthonormal: singular values <= sqrt(2)
    if W.shape[1] == o:
        W = np.eye(o)
    rest = _complement(W)
    excluded = np.linalg.eigvals(rest.T @ A_o @ rest) if rest.shape[1] else np.zeros(0, dtype=complex)
    A_w, B_w, G_w = W.T @ A_o @ W, W.T @ B_o, G_o @ W
    Q = G_w.T @ G_w
    w = W.shape[1]
    gain_w = np.zeros((m, w))
    try:
        if w == 0:
            P = np.zeros((0, 0))
        elif reach.shape[1] == 0:  # no free input reaches the seen part: the Lyapunov equation of the law's loop
            P = scipy.linalg.solve_discrete_lyapunov(A_w.T, Q)
        else:
            P = scipy.linalg.solve_discrete_are(A_w, B_w, Q, np.eye(m))
            gain_w = np.linalg.solve(np.eye(m) + B_w.T @ P @ B_w, B_w.T @ P @ A_w)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise SolverError(
            f"the Riccati equation of the minimum-energy problem could not be solved ({exc}): the loop on the "
            "degrees of freedom is too badly conditioned. Rescale the plant's states or inputs."
        ) from exc
    P = (P + P.T) / 2
    if not (np.isfinite(P).all() and np.isfinite(gain_w).all()):
        raise NonFiniteError(
            "the minimum-energy cost matrix is not finite: the Riccati solution overflowed. Rescale the plant."
        )
    V = T @ W
    for a in (V, P, excluded):
        a.setflags(write=False)
    gain = gain_w @ V.T
    gain.setflags(write=False)
    return _EnergyReduction(basis=V, cost=P, gain=gain, seen=T, excluded=excluded)


def _check_regulable(plant: Plant, r: int) -> None:
    """Refuse a plant on which ``range(C A)`` is not inside ``range(C B)`` (module docstring).

    ``U_perp`` is computed from the SVD of ``M``; its angle to the exact
    complement is about ``max(dims) eps ||C|| ||B|| / sigma_r``, so ``||U_perp^T
    C A||`` counts as zero below ``RTOL_FACTOR`` times that times ``||C A||``
    (plus ``n eps ||C|| ||A||``, the rounding of ``C A``).
    """
    M, C, A, B = plant.CB, plant.C, plant.A, plant.B
    ny = plant.ny
    if r == ny:
        return
    U, s, _ = np.linalg.svd(M, full_matrices=True)
    CA = C @ A
    E = U[:, r:].T @ CA
    dims = max(plant.n, plant.nu, ny)
    angle = dims * _EPS * _norm(C) * _norm(B) / s[r - 1] if r > 0 else 0.0
    tol = RTOL_FACTOR * (angle * _norm(CA) + dims * _EPS * _norm(C) * _norm(A))
    size = _norm(E)
    if size > tol:
        raise RankConditionError(
            f"perfect regulation from every initial state is impossible on this plant: rank CB = {r} < ny = {ny} "
            f"and C A has a part outside range(CB) (size {size:.3g}, rounding {tol:.3g}), which no input can "
            "cancel. minimum_energy needs range(C A) inside range(C B): rank CB = ny, or rank CB = rank C (e.g. "
            "under Theorem 2, rank B = rank C = n)."
        )


class MinimumEnergyControl(PerfectControl):
    """The perfect-regulation controller of least input energy: the law plus LQ feedback on its degrees of freedom.

    .. math::

        u(k) = -M^+ C A \\, \\xi(k) - N K \\xi(k) + M^+ y_{ref}(k+d), \\qquad
        \\xi(k) = A^{d-1} x(k) + \\sum_{p=1}^{d-1} A^{p-1} B \\, u(k-p),

    with ``N`` an orthonormal basis of ``ker CB`` and ``K`` the LQ gain of the
    module docstring (``K = 0`` without degrees of freedom, or when they
    cannot lower the energy: the Moore–Penrose law). Since ``C B N = 0`` the
    output is that of the law, ``y(k+d) = C B (CB)^+ y_ref`` on plants the
    module accepts; with ``y_ref = 0`` the total energy from any initial
    state is the least perfect regulation allows
    (:func:`minimum_energy`). The least-energy claim is for ``y_ref = 0``;
    a reference enters through the law's ``M^+ y_ref`` alone.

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

    Raises
    ------
    RankConditionError
        ``range(C A)`` is not inside ``range(C B)``: perfect regulation is
        impossible from some initial states.
    SolverError
        The Riccati equation could not be solved.
    """

    def __init__(self, plant: Plant, tol: float | None = None) -> None:
        super().__init__(plant, inverse="pinv", tol=tol, reference="paper")
        plant = self.plant
        r = self.rank_decision.rank
        _check_regulable(plant, r)
        A, B, C, X = plant.A, plant.B, plant.C, self.inverse
        N = np.linalg.svd(plant.CB, full_matrices=True)[2][r:].T if r < plant.nu else np.zeros((plant.nu, 0))
        Phi0 = loop_matrix(A, B, C, X)
        G, a_scale = X @ (C @ A), _norm(A)
        # B N is rounding when ker CB = ker B (Theorem 2): N's angle error is about eps ||C|| ||B|| / sigma_r
        sigma_r = self.rank_decision.sigma_above if r else 1.0
        b_scale = _norm(B) * max(1.0, _norm(C) * _norm(B) / sigma_r)
        self._reduction = _solve_reduction(Phi0, B @ N, G, a_scale, b_scale)
        self._law_reduction = _solve_reduction(Phi0, np.zeros((plant.n, 0)), G, a_scale, b_scale)
        self.kernel_basis, self.dof_gain = N, self._reduction.gain
        NK = N @ self.dof_gain
        T = self._prediction_matrix()
        n = plant.n
        self.state_gain = self.state_gain - NK @ T[:, :n]
        self.history_gain = self.history_gain - NK @ T[:, n:]
        self._check_gains(*plant.free_response_matrices)
        self._gain = np.hstack([self.state_gain, self.history_gain, self.reference_gain])
        for a in (self.kernel_basis, self.state_gain, self.history_gain, self._gain):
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
        ``W`` (module docstring); outside it (and the unseen subspace) the
        energy is infinite, which ``P`` does not show: use :func:`minimum_energy`.
        """
        V = self._reduction.basis
        return V @ self._reduction.cost @ V.T

    def __repr__(self) -> str:
        return f"MinimumEnergyControl({self.plant!r})"


def _energy(reduction: _EnergyReduction, xi: np.ndarray) -> tuple[float, np.ndarray]:
    """The least cost from ``xi`` (inf outside the stabilisable subspace) and the poles it would excite there."""
    seen = reduction.seen.T @ xi
    V = reduction.basis
    eta = V.T @ xi
    outside = seen - (reduction.seen.T @ V) @ eta
    if _norm(outside) > SUBSPACE_RTOL * _norm(seen):
        return float("inf"), reduction.excluded
    return max(float(eta @ reduction.cost @ eta), 0.0), np.zeros(0, dtype=complex)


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
        regulates perfectly).
    predicted_state:
        ``xi(0) = x(d-1)``, fixed by ``x0`` and the history.
    law_energy:
        The Moore–Penrose law's ``sum_{k>=0} ||u(k)||^2`` from the same state
        (``inf`` when it diverges); never below ``energy``.
    degrees_of_freedom:
        ``nu - rank CB``, the number of free inputs ``w``.
    spectral_radius:
        Of the controller's loop on ``xi``, ``Phi_0 - B N K``. It can be 1 or
        more with finite energy: modes the output never sees are left alone.
    """

    energy: float
    finite: bool
    reason: str
    controller: MinimumEnergyControl
    predicted_state: np.ndarray
    law_energy: float
    degrees_of_freedom: int
    spectral_radius: float


def _reason(energy: float, law: float, dof: int, excluded: np.ndarray, law_excluded: np.ndarray) -> str:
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
    ``xi(0) = x(d-1)`` in the stabilisable subspace, attained by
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
        ``rank CB < ny`` and ``range(C A)`` is not inside ``range(C B)``:
        perfect regulation is impossible from some initial states.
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
    energy, excluded = _energy(controller._reduction, xi)
    law, law_excluded = _energy(controller._law_reduction, xi)
    law = max(law, energy)  # the law is one of the candidates: rounding may put it a hair below
    dof = controller.kernel_basis.shape[1]
    n = plant.n
    loop = loop_matrix(plant.A, plant.B, plant.C, controller.inverse) - plant.B @ (
        controller.kernel_basis @ controller.dof_gain
    )
    rho = float(np.abs(np.linalg.eigvals(loop)).max()) if n else 0.0
    return MinimumEnergy(
        energy=energy,
        finite=bool(np.isfinite(energy)),
        reason=_reason(energy, law, dof, excluded, law_excluded),
        controller=controller,
        predicted_state=xi,
        law_energy=law,
        degrees_of_freedom=dof,
        spectral_radius=rho,
    )
