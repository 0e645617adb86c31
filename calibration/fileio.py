"""Atomic file writes: the file is either the old one or the new one, never half written.

A replaced file keeps its mode (and its owner and group where the process may set
them); a new file gets the mode the umask gives (``0o666 & ~umask``), as ``open()``
would. With ``backup``, the file being replaced is kept as
``NAME.YYYYMMDD-HHMMSS.bak`` (UTC; ``NAME.YYYYMMDD-HHMMSS-2.bak`` and on within the
same second), never over an earlier backup; the oldest beyond :data:`KEEP_BACKUPS`
are removed.
"""

from __future__ import annotations

import errno
import os
import re
import secrets
import shutil
import stat
from datetime import datetime, timezone
from pathlib import Path

#: dated backups kept per file (the oldest beyond this are removed after a write)
KEEP_BACKUPS = 10


def _backup_re(name: str) -> re.Pattern:
    return re.compile(rf"^{re.escape(name)}\.(\d{{8}}-\d{{6}})(?:-(\d+))?\.bak$")


def backups(path: str | Path) -> list[Path]:
    """The dated backups of ``path`` (``NAME.YYYYMMDD-HHMMSS[-N].bak``), oldest first."""
    path = Path(path)
    pat = _backup_re(path.name)
    found = []
    try:
        entries = list(os.scandir(path.parent))
    except OSError:
        return []
    for e in entries:
        m = pat.match(e.name)
        if m:
            found.append(((m.group(1), int(m.group(2) or 1)), path.with_name(e.name)))
    return [p for _, p in sorted(found)]


def _make_backup(path: Path, now: datetime | None = None) -> Path:
    """Keep the current ``path`` under a new dated name (a hard link where the file
    system allows, else a copy with its mode and times); never replaces a file."""
    stamp = (now or datetime.now(timezone.utc)).strftime("%Y%m%d-%H%M%S")
    pat = _backup_re(path.name)
    taken = [int(m.group(2) or 1) for m in (pat.match(b.name) for b in backups(path)) if m.group(1) == stamp]
    first = max(taken) + 1 if taken else 1      # after the newest of this second, even if older ones went
    for n in range(first, first + 10000):
        dest = path.with_name(f"{path.name}.{stamp}.bak" if n == 1 else f"{path.name}.{stamp}-{n}.bak")
        try:
            os.link(path, dest)
            return dest
        except FileExistsError:
            continue
        except OSError as exc:
            if exc.errno not in (errno.EPERM, errno.EXDEV, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EMLINK):
                raise
        try:                                   # no hard links here: an exclusive copy
            fd = os.open(dest, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o600)
        except FileExistsError:
            continue
        try:
            with os.fdopen(fd, "wb") as out, open(path, "rb") as src:
                shutil.copyfileobj(src, out)
                out.flush()
                os.fsync(out.fileno())
            shutil.copystat(path, dest)
        except BaseException:
            dest.unlink(missing_ok=True)
            raise
        return dest
    raise FileExistsError(f"{path}: too many backups within one second")


def _prune_backups(path: Path, keep: int) -> None:
    old = backups(path)
    for p in old[:max(0, len(old) - keep)]:
        try:
            p.unlink()
        except OSError:
            pass


def atomic_write_bytes(path: str | Path, data: bytes, backup: bool = False,
                       keep_backups: int = KEEP_BACKUPS) -> Path:
    """Write ``data`` to a temporary file beside ``path``, fsync it, and rename it over
    ``path`` (then fsync the folder). An existing file's mode (and owner, where
    allowed) carries over; a new file gets ``0o666 & ~umask``. With ``backup``, an
    existing file is first kept as a dated backup (see the module docstring), so
    ``path`` itself is never missing and no earlier backup is lost; then the backups
    beyond the ``keep_backups`` newest are removed. A ``path`` that is a symbolic link
    has the file it points to replaced. Returns ``path``."""
    path = Path(path)
    target = Path(os.path.realpath(path)) if path.is_symlink() else path
    target.parent.mkdir(parents=True, exist_ok=True)
    try:
        old = os.stat(target)
    except FileNotFoundError:
        old = None
    if old is not None and stat.S_ISDIR(old.st_mode):
        raise IsADirectoryError(errno.EISDIR, "is a folder", str(path))
    tmp = target.with_name(f".{target.name}.{secrets.token_hex(6)}.tmp")
    # the mode argument goes through the umask, as for any new file
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            if old is not None and stat.S_ISREG(old.st_mode):
                if (old.st_uid, old.st_gid) != (os.geteuid(), os.getegid()):
                    try:
                        os.fchown(f.fileno(), old.st_uid, old.st_gid)
                    except OSError:
                        try:                   # the group alone, where we belong to it
                            os.fchown(f.fileno(), -1, old.st_gid)
                        except OSError:
                            pass
                os.fchmod(f.fileno(), stat.S_IMODE(old.st_mode))
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if backup and old is not None and stat.S_ISREG(old.st_mode):
            _make_backup(target)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    if backup:
        _prune_backups(target, keep_backups)
    try:
        dfd = os.open(target.parent, os.O_RDONLY)
    except OSError:
        return path
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)
    return path
