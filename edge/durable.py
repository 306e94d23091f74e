"""Durable file writes: a file is either absent or complete, across crashes and power loss.

``write_atomic`` writes a temporary name beside the target, fsyncs it, renames it over the target
and fsyncs the directory (a rename is durable only once its directory is synced). Every writer
that must not leave a torn file uses it: the outbox items, the ground store, the spool, the
daemon's status file, exported models, checkpoints and reports.
"""

from __future__ import annotations

import errno
import os
import sqlite3
from pathlib import Path

__all__ = ["write_atomic", "fsync_dir", "unlink_quiet", "is_disk_full", "free_bytes", "TMP_SUFFIX"]

TMP_SUFFIX = ".tmp"
_DISK_FULL_ERRNOS = {errno.ENOSPC, errno.EDQUOT}
_SQLITE_FULL = 13  # SQLITE_FULL
_SQLITE_IOERR = 10  # SQLITE_IOERR (its extended codes share the low byte)
# Below this much free space an I/O error is taken for a full disk: SQLite reports a -shm or -wal
# it could not extend as "disk I/O error", not as SQLITE_FULL.
_NEARLY_FULL_BYTES = 256 << 10


def fsync_dir(path: str | os.PathLike) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def unlink_quiet(path: str | os.PathLike) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


def write_atomic(path: str | os.PathLike, data: bytes | str, *, mode: int = 0o666, chmod: int | None = None) -> None:
    """Write ``data`` (str as UTF-8) so that ``path`` either keeps its old content or holds all of it.

    ``mode``: permissions of a new file, before the umask (as ``open`` does); ``chmod``: set exactly
    these bits whatever the umask (a status file every local user may read under a strict UMask).
    The temporary file is removed on any failure; :func:`is_disk_full` tells a full disk apart."""
    path = Path(path)
    if isinstance(data, str):
        data = data.encode("utf-8")
    tmp = path.with_name(f".{path.name}.{os.getpid()}{TMP_SUFFIX}")  # two processes never share one
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    try:
        if chmod is not None:
            os.fchmod(fd, chmod)
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        os.fsync(fd)
    except BaseException:
        os.close(fd)
        unlink_quiet(tmp)
        raise
    os.close(fd)
    try:
        os.replace(tmp, path)
    except BaseException:
        unlink_quiet(tmp)
        raise
    fsync_dir(path.parent)


def free_bytes(path: str | os.PathLike) -> int:
    """Bytes an unprivileged writer may still use on ``path``'s filesystem."""
    st = os.statvfs(path)
    return st.f_bavail * st.f_frsize


def is_disk_full(e: BaseException, where: str | os.PathLike | None = None) -> bool:
    """True for the errors a full disk (or quota) raises: OSError ENOSPC/EDQUOT, SQLITE_FULL; and,
    given ``where`` (a path on the filesystem written to), an I/O error while it is (nearly) full."""
    if isinstance(e, OSError) and e.errno in _DISK_FULL_ERRNOS:
        return True
    if isinstance(e, sqlite3.Error):
        code = getattr(e, "sqlite_errorcode", None)
        if code == _SQLITE_FULL or "full" in str(e).lower():
            return True
        io_error = code is not None and code & 0xFF == _SQLITE_IOERR or "i/o error" in str(e).lower()
    else:
        io_error = isinstance(e, OSError) and e.errno == errno.EIO
    if io_error and where is not None:
        try:
            return free_bytes(where) < _NEARLY_FULL_BYTES
        except OSError:
            return False
    return False
