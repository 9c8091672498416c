"""Every file the package writes is written whole or not at all.

:func:`atomic_write` writes into a temporary file beside the target (same
folder, so the same file system) and renames it over the target with
``os.replace`` only when everything was written and flushed to disk. A
Ctrl-C, a full disk or any error on the way leaves the old file as it was
and removes the temporary file, instead of a truncated file in its place.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import IO

from ..errors import InvalidParameterError

__all__ = ["atomic_write", "TEMPORARY_SUFFIX"]

#: The end of a temporary file's name, ``.<target name>.<random>.tmp`` beside the target.
TEMPORARY_SUFFIX = ".tmp"

_UMASK: int | None = None


def _new_file_mode() -> int:
    """The permissions ``open()`` would give a new file: ``0o666`` less the process's umask."""
    global _UMASK
    if _UMASK is None:
        _UMASK = os.umask(0o022)  # the only portable way to read the umask is to set it ...
        os.umask(_UMASK)  # ... and put it back at once
    return 0o666 & ~_UMASK


def _remove(tmp: str) -> None:
    with suppress(OSError):
        os.unlink(tmp)


@contextmanager
def atomic_write(
    path: str | Path, mode: str = "w", *, encoding: str | None = "utf-8", newline: str | None = None
) -> Iterator[IO]:
    """Open a temporary file for writing that replaces ``path`` when the ``with`` block ends without error.

    ``mode`` is ``"w"`` (text, with ``encoding`` and ``newline`` as for
    :func:`open`) or ``"wb"`` (bytes). The new file gets the old file's
    permissions, or those of a file made by ``open()``; when ``path`` is a
    symbolic link, the file it points to is replaced and the link kept.

    Raises
    ------
    OSError
        The file could not be written (no such folder, no permission, a full
        disk, ...); its ``filename`` is ``path``, and the old file is unchanged.
    """
    if mode not in ("w", "wb"):
        raise InvalidParameterError(f"atomic_write writes whole files: mode must be 'w' or 'wb', got {mode!r}.")
    path = Path(path)
    target = Path(os.path.realpath(path)) if path.is_symlink() else path  # a link's file is written, not the link
    try:
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{path.name}.", suffix=TEMPORARY_SUFFIX)
    except OSError as exc:  # no such folder, no permission: name the file asked for, not the temporary one
        raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from exc
    try:
        text = {} if "b" in mode else {"encoding": encoding, "newline": newline}
        fh = os.fdopen(fd, mode, **text)  # owns fd from here on
    except BaseException:
        os.close(fd)
        _remove(tmp)
        raise
    try:
        with fh:
            os.chmod(tmp, os.stat(target).st_mode & 0o7777 if target.exists() else _new_file_mode())
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except OSError as exc:
        _remove(tmp)
        if exc.filename is not None and exc.filename != tmp:
            raise  # about another file, opened in the caller's block
        raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from exc  # a full disk names no file
    except BaseException:  # Ctrl-C, or an error in the caller's block: the old file stays as it was
        _remove(tmp)
        raise
