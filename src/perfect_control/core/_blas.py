"""Dense linear algebra whose cost must not depend on the number of BLAS threads.

A multithreaded BLAS (OpenBLAS, MKL) splits even a medium dense factorisation
(a QR or an eigendecomposition of a few hundred rows) over its threads; on a
machine whose cores are busy with other work its threads wait for each other,
and the same call was measured 10 to 100 times slower than on one thread
(8 s against 0.05 s for the QR of a 1200 x 200 basis on two loaded cores).
The package's dense work on the construction and first-call paths is of that
size, so it runs on one thread: :func:`single_threaded_blas` limits BLAS to one
thread for the duration of a ``with`` block (through ``threadpoolctl``) and
restores the previous setting after it. Without ``threadpoolctl`` it does
nothing.
"""

from __future__ import annotations

import contextlib

__all__ = ["SMALL_DENSE", "single_threaded_blas"]

#: Below this many rows a dense factorisation is left alone: BLAS does not split it usefully over threads,
#: and switching the thread count (two ctypes calls per library, ~6 us) would cost more than the call
#: (the per-step KKT solves of a one-step QP have a few rows).
SMALL_DENSE = 100

_libraries = None  # the BLAS libraries' threadpoolctl controllers, looked up once; () without threadpoolctl
_NULL = contextlib.nullcontext()


class _OneThread:
    """Set every BLAS library to one thread on entry, restore each library's count on exit."""

    __slots__ = ("_libs", "_saved")

    def __init__(self, libs) -> None:
        self._libs = libs
        self._saved = ()

    def __enter__(self) -> None:
        self._saved = tuple(lib.get_num_threads() for lib in self._libs)
        for lib in self._libs:
            lib.set_num_threads(1)

    def __exit__(self, *exc) -> None:
        for lib, count in zip(self._libs, self._saved):
            lib.set_num_threads(count)


def single_threaded_blas(size: int | None = None):
    """A context manager in which BLAS and LAPACK calls run on one thread.

    ``size`` is the number of rows of the dense work inside; below
    :data:`SMALL_DENSE` the context does nothing. The BLAS libraries are
    looked up once, at the first call (numpy's and scipy's are both loaded
    by then: the callers import ``scipy.linalg``); entering the context then
    costs two ctypes calls per library (about 6 microseconds in all).
    """
    global _libraries
    if size is not None and size < SMALL_DENSE:
        return _NULL
    if _libraries is None:
        try:
            from threadpoolctl import ThreadpoolController
        except ImportError:  # pragma: no cover - threadpoolctl is a dependency
            _libraries = ()
        else:
            _libraries = tuple(ThreadpoolController().select(user_api="blas").lib_controllers)
    return _OneThread(_libraries) if _libraries else _NULL
