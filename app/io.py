"""Safe file writing: atomic (temporary file, fsync, rename), never silently overwriting."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from calibration.fileio import atomic_write_bytes

__all__ = ["atomic_write_bytes", "atomic_write_json", "atomic_write_png", "check_writable"]


def atomic_write_json(path: Path, obj) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2) + "\n").encode())


def atomic_write_png(path: Path, image: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise OSError(f"could not encode {path} as PNG")
    atomic_write_bytes(path, buf.tobytes())


def check_writable(paths: list[Path], overwrite: bool) -> None:
    """Refuse (``FileExistsError``) to replace existing files unless ``overwrite``."""
    existing = [str(p) for p in paths if Path(p).exists()]
    if existing and not overwrite:
        raise FileExistsError("would overwrite " + ", ".join(existing) + " (pass --overwrite to replace them)")
