"""Seeded random plant families covering every shape and rank case.

Used by the tests, the comparison programs and the benchmarks, so that every
claim is checked beyond the paper's three examples.

A matrix of prescribed rank r is drawn as the product of two Gaussian
factors of inner dimension r (generically of rank exactly r). The state
matrix is scaled to a chosen spectral radius.
"""

from __future__ import annotations

import numpy as np

from .._validation import as_positive_int
from ..errors import InvalidParameterError
from .plant import Plant

__all__ = ["random_matrix_of_rank", "random_plant", "theorem_plant", "rank_deficient_plant"]


def random_matrix_of_rank(rng: np.random.Generator, rows: int, cols: int, rank: int, scale: float = 1.0):
    """A (rows, cols) Gaussian matrix of rank ``rank`` (generically exact), entries ~ scale."""
    if not 0 <= rank <= min(rows, cols):
        raise InvalidParameterError(f"rank must lie in 0..min(rows, cols) = 0..{min(rows, cols)}, got {rank}.")
    if rank == 0:
        return np.zeros((rows, cols))
    return scale * (rng.standard_normal((rows, rank)) @ rng.standard_normal((rank, cols))) / np.sqrt(rank)


def random_plant(
    rng: np.random.Generator,
    n: int,
    nu: int,
    ny: int,
    delay: int = 1,
    rank_B: int | None = None,
    rank_C: int | None = None,
    spectral_radius: float = 0.9,
) -> Plant:
    """A random plant with ``rank B = rank_B`` and ``rank C = rank_C`` (full by default).

    ``A`` is Gaussian scaled to the given spectral radius.
    """
    n, nu, ny = (as_positive_int(v, name) for v, name in ((n, "n"), (nu, "nu"), (ny, "ny")))
    A = rng.standard_normal((n, n))
    rho = max(np.abs(np.linalg.eigvals(A)).max(), 1e-12)
    A *= spectral_radius / rho
    rB = min(n, nu) if rank_B is None else rank_B
    rC = min(n, ny) if rank_C is None else rank_C
    B = random_matrix_of_rank(rng, n, nu, rB)
    C = random_matrix_of_rank(rng, ny, n, rC)
    return Plant(A, B, C, delay, name=f"random n={n} nu={nu} ny={ny} d={delay} rkB={rB} rkC={rC}")


def theorem_plant(rng: np.random.Generator, n: int, nu: int, ny: int, delay: int = 1) -> Plant:
    """A plant meeting Theorem 2: ``rank B = rank C = n`` (needs ``nu >= n`` and ``ny >= n``).

    ``rank CB = n``, which is non-full rank when ``n < min(nu, ny)``.
    """
    if nu < n or ny < n:
        raise InvalidParameterError(f"Theorem 2 needs nu >= n and ny >= n; got n={n}, nu={nu}, ny={ny}.")
    return random_plant(rng, n, nu, ny, delay)


def rank_deficient_plant(rng: np.random.Generator, n: int, nu: int, ny: int, delay: int = 1, rank: int | None = None):
    """A plant with ``rank CB = rank < min(nu, ny)`` and ``rank B < n`` (outside Theorem 2).

    The deficiency is put into ``B`` (``rank B = rank``), so ``rank CB <= rank``;
    generically equal when ``C`` has full rank.
    """
    top = min(n, nu, ny)
    r = max(top - 1, 0) if rank is None else rank
    if r >= min(nu, ny) or r >= n:
        raise InvalidParameterError(
            f"a rank-deficient plant needs rank < min(n, nu, ny) = {top}; got rank {r} (n={n}, nu={nu}, ny={ny})."
        )
    return random_plant(rng, n, nu, ny, delay, rank_B=r)
