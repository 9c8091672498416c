"""The closed-form perfect control law of the paper (eqs. 4 and 13).

With ``M = C B`` and an inverse ``X`` of ``M`` (the Moore–Penrose inverse by
default, computed through the skeleton factorisation of eq. 7):

.. math::

    u(k) = X \\big[ y_{ref}(k+d) - f(k) \\big], \\qquad
    f(k) = C A^d x(k) + \\sum_{p=1}^{d-1} C A^p B \\, u(k-p).

On the augmented state ``z = [x(k); u(k-1); ...; u(k-d+1)]`` this is the
static feedback ``u = -K z + X y_ref`` with ``K = X [C A^d, C A B, ...,
C A^{d-1} B]``, and the closed loop is ``z(k+1) = (A_z - B_z K) z(k)``; for
``d = 1`` that is ``A - B M^+ C A`` (Theorem 3).
"""

from __future__ import annotations

import copy
import math

import numpy as np

from .._validation import restore_read_only
from ..errors import InvalidParameterError, NonFiniteError
from ._closed_loop import deadbeat_steps, loop_matrix, loop_tests
from ._step_inputs import StepInputBuffer
from .inverses import cb_rank, law_inverse
from .plant import Plant, as_plant
from .steady_state import REFERENCES, target_reference_gain

__all__ = ["PerfectControl", "control_zeros"]

_isfinite = math.isfinite


class PerfectControl:
    """The perfect control law ``u(k) = X [y_ref(k+d) - f(k)]`` for a delayed plant.

    Parameters
    ----------
    plant:
        The plant to control.
    inverse:
        ``"pinv"`` (default): the Moore–Penrose inverse ``M^+``, valid for
        every rank. ``"min-norm-right"``: ``M^T (M M^T)^{-1}``, only for
        ``rank M = ny`` (it then equals ``M^+``). An array ``X`` of shape
        (nu, ny): any least-squares inverse of ``M`` at its decided rank,
        ``M X M = M`` with ``M X`` symmetric
        (:func:`~perfect_control.core.inverses.least_squares_inverse`); for
        ``rank M = ny`` these are the right inverses, ``M X = I``
        (:func:`~perfect_control.core.inverses.h_inverse`,
        :func:`~perfect_control.core.inverses.sigma_inverse`). It is checked
        (:func:`~perfect_control.core.inverses.check_inverse`). Every such
        ``X`` gives the same least-squares output error
        ``(I - M M^+)(f - y_ref)``; the choice moves the closed-loop poles
        (:func:`control_zeros`).
    reference:
        ``"paper"`` (default): the paper's ``u = X [y_ref(k+d) - f(k)]``.
        ``"steady-state"``: the target-calculation variant ``u = u_s - X
        [f(k) - f_s]`` with ``u_s = G1^+ y_ref``, ``G1 = C (I - A)^{-1} B``
        the static gain (the minimum-norm input of the best constant
        output) and ``f_s`` the free response at its steady state ``x_s = (I -
        A)^{-1} B u_s`` with all past inputs ``u_s``; for a constant ``y_ref``
        and a stable loop it settles at ``y = G1 G1^+ y_ref``, the best any
        constant input reaches (:mod:`~perfect_control.core.steady_state`).
        It is the paper's law with the reference gain ``X`` replaced by
        ``(I - X M) G1^+ + X G1 G1^+``; needs ``I - A`` invertible.
    tol:
        Rank threshold of ``CB``; by default the package's rule
        ``max(ny, n, nu) eps ||C|| ||B||`` (:func:`~perfect_control.core.inverses.cb_rank`),
        so that a ``CB`` that is zero to rounding has rank 0 and the law gives
        ``u = 0`` for it rather than dividing by rounding errors.

    Attributes
    ----------
    rank_decision:
        The :class:`~perfect_control.core.inverses.RankDecision` of ``rank CB``
        (singular values, threshold, rank) the inverse was built with.

    Raises
    ------
    NonFiniteError
        A gain is not finite: ``C A^d`` or a ``C A^p B`` overflowed (``A`` too
        large for the delay), ``X`` overflowed (a singular value of ``CB``
        counted in its rank is too small to invert, e.g. ``B`` scaled by
        ``1e-320``), or a product of ``X`` with them overflowed; the message
        names the gain. ``C B`` itself overflowing is refused by the rank rule.
    InvalidParameterError
        ``reference`` is neither ``"paper"`` nor ``"steady-state"``.
    RankConditionError
        ``reference="steady-state"`` and ``I - A`` is singular (a plant pole
        at 1): no constant input has a unique steady state.

    Notes
    -----
    All gains are computed here, once. :meth:`control` costs one
    matrix-vector product with the precomputed ``[-K, X]``, and a sum of
    its entries that tells a finite result from an overflowed one.

    The law survives :mod:`pickle`, cloudpickle, :func:`copy.deepcopy` and
    :func:`copy.copy` (which is a deep copy): the copy gives the same inputs
    to the last bit, its step buffer its own
    (:class:`~perfect_control.core._step_inputs.StepInputBuffer` is rebuilt
    from the plant).
    """

    def __init__(self, plant: Plant, inverse="pinv", tol: float | None = None, reference: str = "paper") -> None:
        self.plant = plant = as_plant(plant)
        if reference not in REFERENCES:
            raise InvalidParameterError(
                f"reference must be one of {', '.join(map(repr, REFERENCES))}, got {reference!r}."
            )
        self.reference = reference
        M = plant.CB
        self.rank_decision = cb_rank(plant.C, plant.B, tol)
        with np.errstate(over="ignore", invalid="ignore"):  # overflow is refused below, by name
            self.inverse = self._choose_inverse(M, inverse, self.rank_decision.tolerance, self.rank_decision.rank)
            self.inverse.setflags(write=False)
            Phi, H = plant.free_response_matrices
            self.state_gain = -(self.inverse @ Phi)  # multiplies x(k)
            self.history_gain = -(self.inverse @ H)  # multiplies vec(u_past), newest first
        # multiplies y_ref(k+d)
        self.reference_gain = self.inverse if reference == "paper" else target_reference_gain(plant, self.inverse)
        self._check_gains(Phi, H)
        # One matrix for one product per step: u = G @ [x; vec(u_past); y_ref].
        self._gain = np.hstack([self.state_gain, self.history_gain, self.reference_gain])
        self._gain.setflags(write=False)
        self._nz = plant.n + (plant.delay - 1) * plant.nu
        self._inputs = StepInputBuffer(plant)

    def _check_gains(self, Phi: np.ndarray, H: np.ndarray) -> None:
        """Refuse a gain that is not finite, naming it and why it overflowed."""
        d, decision = self.plant.delay, self.rank_decision
        if not np.isfinite(self.inverse).all():
            raise NonFiniteError(
                f"the reference gain X = (CB)^+ is not finite: 1 / sigma_r overflows for the smallest singular "
                f"value of CB counted in its rank, sigma_r = {decision.sigma_above:.3g} (threshold "
                f"{decision.tolerance:.3g}). Rescale the plant's inputs or outputs, or pass a larger tol."
            )
        if not np.isfinite(Phi).all():
            raise NonFiniteError(
                f"the state gain -X C A^d is not finite: C A^{d} overflowed (|A| up to "
                f"{np.abs(self.plant.A).max():.3g}, delay d = {d}). Rescale the plant's states or time base."
            )
        if not np.isfinite(H).all():
            raise NonFiniteError(
                "the history gain -X [C A B, ..., C A^(d-1) B] is not finite: a product C A^p B overflowed "
                f"(delay d = {d}). Rescale the plant's states or inputs."
            )
        for name, gain in (("state gain -X C A^d", self.state_gain), ("history gain -X H", self.history_gain)):
            if not np.isfinite(gain).all():
                raise NonFiniteError(
                    f"the {name} is not finite: the product of X = (CB)^+ (up to {np.abs(self.inverse).max():.3g}) "
                    "with the free-response matrix overflowed. Rescale the plant."
                )

    @staticmethod
    def _choose_inverse(M: np.ndarray, inverse, tol: float, r: int) -> np.ndarray:
        return law_inverse(M, inverse, tol, r)

    # ----------------------------------------------------------- the law
    @property
    def gain(self) -> np.ndarray:
        """``[-K_x, -K_u, X]``: ``u(k) = gain @ [x(k); vec(u_past); y_ref(k+d)]``."""
        return self._gain

    @property
    def feedback_gain(self) -> np.ndarray:
        """``K`` of ``u = -K z + X y_ref`` on the augmented state ``z = [x; vec(u_past)]``."""
        return -self._gain[:, : self._nz]

    def control(self, x, u_past=None, y_ref=None) -> np.ndarray:
        """The input ``u(k) = X [y_ref(k+d) - f(k)]``.

        Parameters
        ----------
        x:
            The state ``x(k)``, length n.
        u_past:
            ``[u(k-1), ..., u(k-d+1)]``, shape (d-1, nu), newest first;
            ``None`` means zeros.
        y_ref:
            The reference ``y_ref(k+d)``, length ny; ``None`` means zero.
        """
        # One cheap validation and one precomputed product (see _step_inputs).
        u = self._gain.dot(self._inputs.fill(x, u_past, y_ref))
        # NaN/inf propagate through the sum of the entries (Python floats: no numpy call, no warning); a finite
        # sum beyond 1e308 only costs a second look
        if not _isfinite(sum(u.tolist())) and not np.isfinite(u).all():
            raise self._overflow(u)
        return u

    def _overflow(self, u: np.ndarray) -> NonFiniteError:
        p = self._inputs.array
        return NonFiniteError(
            f"the law's input u = X [y_ref(k+d) - f(k)] overflowed (entry {int(np.flatnonzero(~np.isfinite(u))[0])} "
            f"is {u[~np.isfinite(u)][0]}): the step's data reach |x|, |u_past|, |y_ref| up to {np.abs(p).max():.3g} "
            f"against gains up to {np.abs(self._gain).max():.3g}. Rescale the plant's units."
        )

    def predicted_output(self, x, u_past=None, y_ref=None) -> np.ndarray:
        """``y(k+d) = f(k) + M u(k)`` under the law; equals ``y_ref - (I - M X)(y_ref - f)``."""
        u = self.control(x, u_past, y_ref)
        return self.plant.free_response(x, u_past) + self.plant.CB @ u

    # ----------------------------------------------------- the closed loop
    def closed_loop_matrix(self) -> np.ndarray:
        """``A_z - B_z K`` on the augmented state ``z = [x(k); u(k-1); ...; u(k-d+1)]``.

        For ``d = 1`` this is ``A - B X C A`` (Theorem 3, eq. 28).
        """
        aug = self.plant.augmented()
        return aug.A - aug.B @ self.feedback_gain

    def closed_loop_poles(self) -> np.ndarray:
        """Eigenvalues of :meth:`closed_loop_matrix` (``n + (d-1) nu`` of them).

        A nilpotent closed loop has all poles at the origin, but an
        eigenvalue solver returns them perturbed by about ``eps^(1/m)`` for a
        Jordan block of size m; :meth:`deadbeat_steps` is the robust test.
        """
        return np.linalg.eigvals(self.closed_loop_matrix())

    def deadbeat_steps(self) -> int | None:
        """The smallest m with ``(A_z - B_z K)^m = 0``, or ``None`` if the loop is not nilpotent.

        From step m on, the augmented state -- state and remembered inputs --
        is zero for every initial condition when ``y_ref = 0``. Computed
        exactly from the law's loop on ``xi(k) = x(k+d-1)``: ``m = d - 1 + j``
        with ``j`` the smallest power with ``Phi^j T = 0``, ``Phi = (I - B X
        C) A`` and ``T = [A^(d-1), A^(d-2) B, ..., B]``
        (:func:`~perfect_control.core._closed_loop.deadbeat_steps`), each
        ``= 0`` decided as :func:`~perfect_control.core.diagnosis.diagnose`
        decides ``nilpotent`` (:mod:`~perfect_control.core._closed_loop`), so
        the two agree. It costs ``n`` products of ``n x n`` and ``n x (n +
        (d-1) nu)`` matrices, where powers of the augmented matrix cost
        ``(n + (d-1) nu)^4``.
        """
        p = self.plant
        return deadbeat_steps(loop_tests(p.A, p.B, p.C, self.inverse, p.delay), p.delay, p.n)

    def __setstate__(self, state: dict) -> None:
        restore_read_only(self, state)  # the inverse and the gains stay read-only in a copy

    def __copy__(self) -> PerfectControl:
        """An independent controller: ``copy.copy`` is ``copy.deepcopy``
        (no step buffer is shared)."""
        return copy.deepcopy(self)

    def __repr__(self) -> str:
        return f"PerfectControl({self.plant!r})"


def control_zeros(plant: Plant, inverse=None, tol: float | None = None) -> np.ndarray:
    """The control zeros ``eig((I - B X C) A)``: the poles of the law's loop on ``x(k+d-1)``.

    With ``y_ref = 0`` the law drives ``xi(k) = x(k+d-1)`` by
    ``xi(k+1) = (I - B X C) A xi(k)``
    (:mod:`~perfect_control.core._closed_loop`), so the poles of the
    augmented closed loop (:meth:`PerfectControl.closed_loop_poles`) are
    these ``n`` values and ``(d-1) nu`` zeros. The inverse ``X`` of
    ``M = C B`` moves them (:func:`~perfect_control.core.inverses.h_inverse`);
    the plant's invariant (transmission) zeros ``z != 0`` are control zeros
    for every right inverse (``M X = I``): a left zero direction ``(w, v)``,
    ``w^T (A - z I) + v^T C = 0`` and ``w^T B = 0``, gives the left
    eigenvector ``q = w - C^T v / z`` of ``(I - B X C) A`` (``q^T (I - B X C)
    = w^T`` because ``C B X = I``, and ``w^T A = z q^T``). A
    non-minimum-phase plant with ``rank C B = ny`` therefore makes
    the law unstable for every inverse.

    Parameters
    ----------
    plant:
        The plant.
    inverse:
        As for :class:`PerfectControl`: ``None`` or ``"pinv"`` (``M^+``),
        ``"min-norm-right"`` or a checked array.
    tol:
        Rank threshold of ``C B`` (:func:`~perfect_control.core.inverses.cb_rank`).

    Returns
    -------
    numpy.ndarray
        The ``n`` eigenvalues of ``(I - B X C) A``, complex.
    """
    plant = as_plant(plant)
    decision = cb_rank(plant.C, plant.B, tol)
    X = law_inverse(plant.CB, "pinv" if inverse is None else inverse, decision.tolerance, decision.rank)
    Phi = loop_matrix(plant.A, plant.B, plant.C, X)
    return np.linalg.eigvals(Phi).astype(complex) if plant.n else np.zeros(0, dtype=complex)
