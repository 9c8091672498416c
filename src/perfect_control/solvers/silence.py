"""Silencing solver output: file descriptors 1 and 2 and Python's streams sent to ``os.devnull``.

Solver libraries print from C (``printf``) or through Python's ``sys.stdout``;
:class:`silenced` catches both, and the C stdio buffers are flushed around the
redirection so that text lands where it was meant to.
"""

from __future__ import annotations

import ctypes
import io
import os
import sys

__all__ = ["silenced"]


def _load_libc_fflush():
    try:
        libc = ctypes.CDLL(None)
        fflush = libc.fflush
        fflush.argtypes = [ctypes.c_void_p]
        fflush.restype = ctypes.c_int
        return fflush
    except (OSError, AttributeError):  # pragma: no cover - no C library to flush (e.g. some Windows builds)
        return None


_libc_fflush = _load_libc_fflush()


def _flush_c_streams() -> None:
    """Flush C stdio buffers: text a solver printed must reach the descriptor we point at devnull."""
    if _libc_fflush is not None:
        _libc_fflush(None)


def _flush_python_streams() -> None:
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (AttributeError, ValueError):  # pragma: no cover - closed or replaced streams
            pass


class _NullStream(io.TextIOBase):
    """A text stream that discards what is written to it."""

    def write(self, text: str) -> int:
        return len(text)


_NULL_STREAM = _NullStream()


class silenced:
    """Context manager sending file descriptors 1 and 2 to ``os.devnull`` (C output included).

    Solver libraries print from C, either with ``printf`` (qpOASES, HiGHS,
    CasADi plugins), which ``contextlib.redirect_stdout`` cannot catch, or
    through Python's ``sys.stdout`` (OSQP's Python build, whose polish prints
    "Polishing not needed ..." whatever its ``verbose`` setting; CasADi's
    messages). This redirects both the descriptors and the Python streams,
    and restores them on exit. Does nothing when ``active`` is false
    (``verbose=True``). One instance may be entered again and again (not
    nested), so a hot loop can keep it.

    Parameters
    ----------
    active:
        Whether to silence at all.
    fds:
        The descriptors to silence; ``()`` for a library that prints only
        through Python (OSQP), which makes the context almost free.
    python_streams:
        Also replace ``sys.stdout``/``sys.stderr`` by a sink.
    """

    __slots__ = ("active", "fds", "python_streams", "_saved", "_streams")
    _devnull: int | None = None

    def __init__(self, active: bool = True, fds: tuple[int, ...] = (1, 2), python_streams: bool = True) -> None:
        self.active = bool(active)
        self.fds = tuple(fds)
        self.python_streams = bool(python_streams)
        self._saved: list[int] = []
        self._streams: tuple = ()

    def __enter__(self) -> silenced:
        if self.active:
            if self.fds:
                _flush_c_streams()  # what others printed before goes where it was meant to
                _flush_python_streams()
                if silenced._devnull is None:
                    silenced._devnull = os.open(os.devnull, os.O_WRONLY)
                self._saved = [os.dup(fd) for fd in self.fds]
                for fd in self.fds:
                    os.dup2(silenced._devnull, fd)
            if self.python_streams:
                self._streams = (sys.stdout, sys.stderr)
                sys.stdout = sys.stderr = _NULL_STREAM
        return self

    def __exit__(self, *exc: object) -> None:
        if self.active:
            if self.python_streams:
                sys.stdout, sys.stderr = self._streams
                self._streams = ()
            if self.fds:
                _flush_c_streams()  # what the solver printed goes to devnull, not to the restored descriptor
                for fd, saved in zip(self.fds, self._saved):
                    os.dup2(saved, fd)
                    os.close(saved)
                self._saved = []
