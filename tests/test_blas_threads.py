"""``core._blas.single_threaded_blas``: one BLAS thread inside, the previous counts restored after.

The oracle is threadpoolctl's own report of the loaded libraries (``threadpool_info``).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg  # noqa: F401  (scipy's BLAS is loaded, as in the package's callers)

from perfect_control.core._blas import SMALL_DENSE, single_threaded_blas

threadpoolctl = pytest.importorskip("threadpoolctl")


def _counts() -> list[int]:
    return [lib["num_threads"] for lib in threadpoolctl.threadpool_info() if lib["user_api"] == "blas"]


def test_one_thread_inside_and_the_counts_restored_after():
    with threadpoolctl.threadpool_limits(limits=2, user_api="blas"):
        before = _counts()
        assert before  # numpy's and scipy's BLAS are loaded
        with single_threaded_blas(SMALL_DENSE):
            assert set(_counts()) == {1}
            np.linalg.qr(np.ones((SMALL_DENSE, 3)))  # work inside runs
        assert _counts() == before
        with single_threaded_blas():  # no size: always one thread
            assert set(_counts()) == {1}
        assert _counts() == before


def test_small_work_leaves_the_thread_count_alone():
    with threadpoolctl.threadpool_limits(limits=2, user_api="blas"):
        before = _counts()
        with single_threaded_blas(SMALL_DENSE - 1):
            assert _counts() == before
