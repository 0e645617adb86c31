"""The API's bearer token: generated once, stored in the user's config directory with
permissions 0600 (``$XDG_CONFIG_HOME/omnisurface/api-token``, default
``~/.config/omnisurface/api-token``), read back on later starts.

The file is created with ``O_CREAT | O_EXCL`` and mode 0600 in one step (never
world-readable, not even for an instant); an existing file that others can read is
refused with the command that fixes it.
"""

from __future__ import annotations

import os
import secrets
import stat
from pathlib import Path


def default_token_path() -> Path:
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "omnisurface" / "api-token"


def load_or_create_token(path: str | Path | None = None) -> tuple[str, Path, bool]:
    """``(token, path, created)``. Raises ``PermissionError`` when the file is readable
    by others, ``ValueError`` (one line, the path named) when it is empty, malformed,
    not a file (a folder), or cannot be read or created."""
    path = Path(path) if path is not None else default_token_path()
    try:
        path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    except OSError as exc:
        raise ValueError(f"token file {path} cannot be created: {path.parent} is not a folder "
                         f"({exc.strerror or exc})") from None
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        if not path.is_file():
            raise ValueError(f"token file {path} is not a file (a folder?): give a file with --token-file") from None
        mode = stat.S_IMODE(path.stat().st_mode)
        if mode & 0o077:
            raise PermissionError(f"{path} is readable by other users (mode {mode:o}); run: chmod 600 {path}")
        try:
            token = path.read_text(encoding="utf-8").strip()
        except (OSError, UnicodeDecodeError) as exc:
            raise ValueError(f"token file {path} cannot be read: {getattr(exc, 'strerror', None) or exc}") from None
        if not token:
            raise ValueError(f"token file {path} is empty (delete it to generate a new one)")
        if len(token) < 16 or not all(c.isalnum() or c in "-_" for c in token):
            raise ValueError(f"{path} does not hold a valid token (delete it to generate a new one)")
        return token, path, False
    except OSError as exc:
        raise ValueError(f"token file {path} cannot be created: {exc.strerror or exc}") from None
    token = secrets.token_urlsafe(32)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    return token, path, True
