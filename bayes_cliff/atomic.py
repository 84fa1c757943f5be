"""Atomic output files: a file appears whole or not at all."""

from __future__ import annotations

import contextlib
import errno
import os
import stat
import tempfile
from pathlib import Path

from bayes_cliff.errors import InputError

#: OSError numbers that are the user's to fix (a read-only or full disk, no permission): one line, not a traceback
_USER_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.ENOTDIR, errno.EISDIR,
                errno.ENAMETOOLONG}


def _cannot_write(path: Path, err: OSError) -> InputError:
    return InputError(str(path), f"cannot write: {err.strerror or err}")


def current_umask(folder: str | os.PathLike | None = None) -> int:
    """The process's file-mode creation mask, read without changing it.

    Linux: the ``Umask:`` line of ``/proc/self/status``. Elsewhere (or without that line): the mode a probe file
    created with 0o777 in ``folder`` (default: the temporary folder) gets. ``os.umask`` is never called (setting
    the mask to read it would change process state and race with other threads creating files).
    """
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    fd, probe = tempfile.mkstemp(prefix=".umask.", dir=folder)
    os.close(fd)
    try:
        os.unlink(probe)
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o777)
        os.close(fd)
        return 0o777 & ~stat.S_IMODE(os.stat(probe).st_mode)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(probe)


def check_target(path: str | os.PathLike) -> None:
    """:class:`~bayes_cliff.errors.InputError` if ``path`` cannot become a file: it is a folder, or one of its
    parents is a file. Cheap (nothing is created): commands call it before any work, ``atomic_path`` again."""
    path = Path(path)
    if path.is_dir():
        raise InputError(str(path), "is a folder; give a file name to write")
    blocker = next((a for a in path.parents if a.exists() and not a.is_dir()), None)
    if blocker is not None:
        raise InputError(str(path), f"cannot write: {blocker} is a file, not a folder")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path in the target's folder; rename it onto ``path`` on success.

    On any exception the temporary file is removed and ``path`` is left untouched. A target that is a folder, or
    a folder that cannot be created or written (permissions, read-only or full disk), raises
    :class:`~bayes_cliff.errors.InputError` naming ``path``.
    """
    path = Path(path)
    check_target(path)
    try:  # everything that fails here is about the output location: the user's to fix
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    except OSError as err:
        raise _cannot_write(path, err) from None
    os.close(fd)
    tmp = Path(tmp)
    try:
        umask = current_umask(path.parent)
        yield tmp
        if tmp.exists():
            os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes owner-only files; give the usual mode
        os.replace(tmp, path)
    except OSError as err:
        if err.errno in _USER_ERRNOS:
            raise _cannot_write(path, err) from None
        raise
    finally:
        if tmp.exists():
            tmp.unlink()
