"""Shared fixtures: the paper's examples and the tolerance table of the core tests."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import settings

from perfect_control import paper_example

# Property tests are reproducible: the same examples on every machine and every run
# (a failure in CI is then a failure locally too); bounded by max_examples per test.
settings.register_profile("perfect-control", derandomize=True, deadline=None, print_blob=True)
settings.load_profile("perfect-control")


#: Tolerances of the core tests, with the reason for each.
TOL = {
    # Deadbeat outputs are exact zeros up to rounding: a handful of products of O(1)..O(10) numbers.
    "deadbeat": 1e-12,
    # Deadbeat of random Theorem-2 plants, relative to eps * cond(B) * cond(C) * signal size: 10 eps.
    "deadbeat_rel": 10 * np.finfo(float).eps,
    # The law against numpy lstsq: both are backward-stable SVD solves of the same small system.
    "lstsq": 1e-10,
    # pinv against numpy.linalg.pinv, relative to ||pinv||: same LAPACK SVD, same cut-off rule.
    "pinv_rel": 1e-9,
    # Simulated closed loop against the one-step error formula (I - M M^+)(f - y_ref).
    "error_formula": 1e-9,
}


@pytest.fixture(params=["A", "B", "C"])
def example(request):
    """(name, plant, x0) for each of the paper's examples."""
    plant, x0 = paper_example(request.param)
    return request.param, plant, x0


def rng_for(*key: int) -> np.random.Generator:
    """A generator seeded from a tuple, so each parametrised case has its own stream."""
    return np.random.default_rng(list(key))


def near_singular_plant():
    """n = nu = ny = 3, d = 1, CB = U diag(1, 0.5, 1e-4) V' (rank 3, cond 1e4): normal equations lose accuracy."""
    from perfect_control import Plant

    rng = np.random.default_rng(99)
    U, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    V, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    C = rng.standard_normal((3, 3)) + 2 * np.eye(3)
    B = np.linalg.solve(C, U @ np.diag([1.0, 0.5, 1e-4]) @ V.T)
    A = rng.standard_normal((3, 3))
    A *= 0.8 / np.abs(np.linalg.eigvals(A)).max()
    return Plant(A, B, C, 1, name="near-singular")
