"""MIMO transfer-function matrices with dead times, realised as the paper's plant without slycot.

``G[i][j](s) = num[i][j](s) / den[i][j](s) * e^{-theta_ij s}`` (or in ``z`` for a
discrete-time matrix, dead times in samples) is realised in three steps:

1. every non-zero element by its controllable canonical form (scipy's
   ``tf2ss``), stacked block-diagonally: element ``(i, j)`` has its own states,
   driven by input ``j`` through ``b_ij`` and read by output ``i``;
2. the element inputs with the same input and dead time are merged into one
   *delayed input* ``u_j(t - theta)``, and the system from the delayed inputs
   to the outputs is reduced to a minimal realisation (:func:`minimal_realisation`:
   the unreachable, then the unobservable, part removed by orthogonal
   Krylov bases, rank decisions at :data:`MINREAL_TOL`). As the delayed inputs
   are kept apart, this is exact for the delayed model, whatever the dead times;
3. the dead times become the common delay ``d`` and delay-line states
   (:mod:`perfect_control.core.delays`), after zero-order-hold sampling
   (:mod:`perfect_control.core.continuous`) for a continuous-time matrix. This
   is how MATLAB's ``absorbDelay`` treats dead times that do not factor into
   input and output delays; here every dead time is placed at the input of its
   element, and each input has one shared delay line.

A biproper element (equal degrees, a direct feedthrough ``D != 0``) is
refused: the paper's plant ``y = C x`` has none.
"""

from __future__ import annotations

import numbers

import numpy as np
from scipy.signal import tf2ss

from ..errors import DimensionError, InvalidParameterError, InvalidTypeError

__all__ = ["MINREAL_TOL", "minimal_realisation", "element_realisation", "as_tf_matrix"]

#: Rank threshold of the minimal-realisation step, relative to ``max(||A||, ||B||)``
#: (reachability) and ``max(||A||, ||C||)`` (observability). Exactly cancelling
#: parts (a pole shared by two elements of one row or column) leave residuals
#: near 1e-16; a part weaker than 1e-10 of the model's scale would change the
#: responses by about that much, so it is kept rather than dropped.
MINREAL_TOL = 1e-10


def _coefficients(value, field: str) -> np.ndarray:
    if isinstance(value, numbers.Real) and not isinstance(value, bool):
        value = [value]
    if isinstance(value, (str, bytes, bool)) or not isinstance(value, (list, tuple, np.ndarray)):
        raise InvalidTypeError(f"{field} must be a list of coefficients, highest power first, got {value!r}.")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InvalidTypeError(f"{field} must be a list of real coefficients, got {value!r}.") from None
    if arr.ndim != 1 or arr.size == 0:
        raise DimensionError(f"{field} must be a flat, non-empty list of coefficients, got {value!r}.")
    if not np.isfinite(arr).all():
        raise InvalidParameterError(f"{field} must be finite, got {value!r}.")
    return np.trim_zeros(arr, "f")


def as_tf_matrix(num, den) -> tuple[list[list[np.ndarray]], list[list[np.ndarray]]]:
    """Validate ``num[i][j]``, ``den[i][j]`` (ny x nu coefficient lists); numerators of zero give empty arrays."""
    for field, value in (("num", num), ("den", den)):
        if not isinstance(value, (list, tuple)) or not value or not all(isinstance(r, (list, tuple)) for r in value):
            raise InvalidTypeError(
                f"{field} must be a list of rows, {field}[i][j] the coefficient list of output i / input j "
                f"(a SISO model is [[[...]]]), got {value!r}."
            )
    ny, nu = len(num), len(num[0])
    for field, value in (("num", num), ("den", den)):
        if len(value) != ny or any(len(row) != nu for row in value):
            shape = [len(row) for row in value]
            raise DimensionError(f"{field} must have {ny} rows of {nu} elements like num[0], got rows of {shape}.")
    nums = [[_coefficients(num[i][j], f"num[{i}][{j}]") for j in range(nu)] for i in range(ny)]
    dens = [[_coefficients(den[i][j], f"den[{i}][{j}]") for j in range(nu)] for i in range(ny)]
    for i in range(ny):
        for j in range(nu):
            a, b = nums[i][j], dens[i][j]
            if b.size == 0:
                raise InvalidParameterError(f"den[{i}][{j}] is zero; a denominator needs a non-zero coefficient.")
            if a.size and a.size >= b.size:
                if a.size == b.size:
                    raise InvalidParameterError(
                        f"num[{i}][{j}] / den[{i}][{j}] is biproper (equal degrees): it has a direct feedthrough "
                        f"D = {a[0] / b[0]:g} != 0, and the paper's plant y = C x has none. Only strictly proper "
                        "elements (numerator degree < denominator degree) can be realised."
                    )
                raise InvalidParameterError(
                    f"num[{i}][{j}] / den[{i}][{j}] is improper (numerator degree {a.size - 1} > denominator degree "
                    f"{b.size - 1}); it cannot be realised in state space."
                )
    return nums, dens


def element_realisation(nums, dens):
    """Block-diagonal realisation ``(A, C, elements)``, ``elements[(i, j)] = b`` (length n) per non-zero element."""
    ny, nu = len(nums), len(nums[0])
    blocks = []
    for i in range(ny):
        for j in range(nu):
            if nums[i][j].size == 0 or not np.any(nums[i][j]):
                continue
            Ae, Be, Ce, _ = tf2ss(nums[i][j], dens[i][j])
            blocks.append((i, j, np.atleast_2d(Ae), np.asarray(Be, dtype=float), np.atleast_2d(Ce)))
    n = sum(blk[2].shape[0] for blk in blocks)
    A = np.zeros((n, n))
    C = np.zeros((ny, n))
    elements: dict[tuple[int, int], np.ndarray] = {}
    offset = 0
    for i, j, Ae, Be, Ce in blocks:
        k = Ae.shape[0]
        A[offset : offset + k, offset : offset + k] = Ae
        b = np.zeros(n)
        b[offset : offset + k] = Be[:, 0]
        elements[(i, j)] = b
        C[i, offset : offset + k] = Ce[0]
        offset += k
    return A, C, elements


def _krylov_basis(A: np.ndarray, B: np.ndarray, tol: float) -> np.ndarray:
    """An orthonormal basis of ``span[B, A B, A^2 B, ...]`` (rank decisions at ``tol`` absolute)."""
    n = A.shape[0]
    basis = np.zeros((n, 0))
    block = B
    while basis.shape[1] < n:
        block = block - basis @ (basis.T @ block)
        block = block - basis @ (basis.T @ block)  # twice is enough (Kahan)
        if block.size == 0:
            break
        U, s, _ = np.linalg.svd(block, full_matrices=False)
        rank = int(np.sum(s > tol))
        if rank == 0:
            break
        new = U[:, :rank]
        basis = np.hstack([basis, new])
        block = A @ new
    return basis


def minimal_realisation(A: np.ndarray, B: np.ndarray, C: np.ndarray, tol: float = MINREAL_TOL):
    """``(A, B, C)`` reduced to its reachable and observable part, the same input-output map.

    A part that is already minimal keeps its coordinates (no rotation), so the
    structural zeros of a block-diagonal realisation stay exact zeros.
    """
    if A.shape[0] == 0:
        return A, B, C
    scale = max(np.linalg.norm(A, 2), np.linalg.norm(B, 2), np.finfo(float).tiny)
    V = _krylov_basis(A, B, tol * scale)
    if V.shape[1] < A.shape[0]:
        A, B, C = V.T @ A @ V, V.T @ B, C @ V
    if A.shape[0] == 0:
        return A, B, C
    scale = max(np.linalg.norm(A, 2), np.linalg.norm(C, 2), np.finfo(float).tiny)
    W = _krylov_basis(A.T, C.T, tol * scale)
    if W.shape[1] < A.shape[0]:
        A, B, C = W.T @ A @ W, W.T @ B, C @ W
    return A, B, C


def _io_delays(value, ny: int, nu: int, integer: bool) -> np.ndarray:
    from .._validation import as_real_array

    if value is None:
        return np.zeros((ny, nu))
    arr = as_real_array(value, "io_delay")
    if arr.ndim == 0:
        arr = np.full((ny, nu), float(arr))
    if arr.shape != (ny, nu):
        raise DimensionError(f"io_delay must have shape (ny, nu) = ({ny}, {nu}), io_delay[i][j] of output i / input "
                             f"j, got {arr.shape}.")
    if not np.isfinite(arr).all() or np.any(arr < 0):
        i, j = np.argwhere(~(np.isfinite(arr) & (arr >= 0)))[0]
        raise InvalidParameterError(f"io_delay[{i}][{j}] must be a finite dead time >= 0, got {arr[i, j]}.")
    if integer and np.any(arr != np.round(arr)):
        i, j = np.argwhere(arr != np.round(arr))[0]
        raise InvalidParameterError(
            f"io_delay[{i}][{j}] must be a whole number of samples for a discrete-time model, got {arr[i, j]:g}."
        )
    return arr


def transfer_realisation(num, den, dt, continuous: bool, input_delay=None, io_delay=None):
    """``(A_z, B_z, C_z, d, structure)`` of a transfer-function matrix with dead times (module docstring).

    Dead times are in the time unit of ``dt`` for a continuous-time matrix and
    in samples for a discrete-time one (as MATLAB's ``InputDelay`` and
    ``IODelay``); ``input_delay`` (per input) and ``io_delay`` (per element)
    add up.
    """
    from .._validation import as_dead_times, as_nonnegative_float
    from .continuous import zoh_taps
    from .delays import DelayStructure, realise_taps

    if not isinstance(continuous, (bool, np.bool_)):
        raise InvalidTypeError(f"continuous must be True or False, got {continuous!r}.")
    if continuous or dt is not None:
        dt = as_nonnegative_float(dt, "dt", positive=True) if dt is not None else None
        if dt is None:
            raise InvalidParameterError(
                "dt must be given for a continuous-time transfer-function matrix: it is the zero-order-hold "
                "sample time of the discretisation."
            )
    nums, dens = as_tf_matrix(num, den)
    ny, nu = len(nums), len(nums[0])
    integer = not continuous
    inputs = as_dead_times(0.0 if input_delay is None else input_delay, "input_delay", nu, integer=integer)
    theta = inputs[None, :] + _io_delays(io_delay, ny, nu, integer)
    A, C, elements = element_realisation(nums, dens)
    if not elements:
        raise InvalidParameterError("num is zero everywhere: the transfer-function matrix has no dynamics to control.")
    groups: dict[tuple[int, float], np.ndarray] = {}
    for (i, j), b in elements.items():
        key = (j, float(theta[i, j]))
        groups[key] = groups.get(key, 0.0) + b
    keys = sorted(groups)
    Ar, Br, Cr = minimal_realisation(A, np.column_stack([groups[key] for key in keys]), C)
    unit = dt if continuous else 1.0
    columns = [(j, tau / unit, Br[:, c]) for c, (j, tau) in enumerate(keys)]
    if continuous:
        Phi, taps = zoh_taps(Ar, columns, nu, dt)
    else:
        Phi, taps = Ar, {}
        for j, samples, b in columns:
            taps.setdefault(int(round(samples)), np.zeros((Ar.shape[0], nu)))[:, j] += b
    Az, Bz, Cz, d, lengths = realise_taps(Phi, taps, Cr)
    kind = f"continuous-time, sampled by zero-order hold at dt = {dt:g}" if continuous else "discrete-time"
    structure = DelayStructure(
        n_model=Ar.shape[0],
        delay_states=Az.shape[0] - Ar.shape[0],
        delay=d,
        input_delays=tuple(float(s) for s in inputs / unit) if io_delay is None else None,
        io_delays=None if io_delay is None else tuple(tuple(float(v) for v in row) for row in theta / unit),
        line_lengths=lengths,
        dt=dt,
        source=f"{ny}x{nu} transfer-function matrix, {kind}, minimal realisation of {A.shape[0]} element states",
    )
    return Az, Bz, Cz, d, structure
