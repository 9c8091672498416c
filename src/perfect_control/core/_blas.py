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

__all__ = ["single_threaded_blas"]

_controller = None


def single_threaded_blas():
    """A context manager in which BLAS and LAPACK calls run on one thread.

    The BLAS libraries are looked up once, at the first call (numpy's and
    scipy's are both loaded by then: the callers import ``scipy.linalg``);
    entering the context costs a few microseconds.
    """
    global _controller
    if _controller is None:
        try:
            from threadpoolctl import ThreadpoolController
        except ImportError:  # pragma: no cover - threadpoolctl is a dependency
            _controller = False
        else:
            _controller = ThreadpoolController()
    if _controller is False:  # pragma: no cover
        return contextlib.nullcontext()
    return _controller.limit(limits=1, user_api="blas")
