"""Capture sequencing: show patterns on a projector, wait for them, grab frames.

Works with any FrameSource + ProjectorOutput (the virtual rig now; a RealSense
camera and the Qt projector window later). It is a generator: it yields
:class:`Progress` after each frame and returns the captured frames, so a GUI
worker can report progress and a caller can cancel between frames.
"""

from __future__ import annotations

import threading
import time
from typing import Generator

import numpy as np

from app.devices.base import FrameSource, ProjectorOutput
from app.system.progress import Cancelled, Progress


def capture_sequence(source: FrameSource, projector: ProjectorOutput, images: list[np.ndarray],
                     settle_frames: int = 2, settle_s: float = 0.0, lock_exposure: bool = True,
                     cancel: threading.Event | None = None, label: str = "pattern"
                     ) -> Generator[Progress, None, list[np.ndarray]]:
    """Show each image, let it settle (``settle_s`` seconds and/or ``settle_frames``
    frames discarded: real projectors lag), grab one colour frame.

    The camera's auto-exposure and auto white balance are locked for the sequence
    where the device allows it (``set_auto_exposure``, ``set_auto_white_balance``),
    so every pattern is seen at the same exposure (auto-exposure chasing the
    patterns is what ruins a Gray code decode); a device that reports its state
    (``auto_exposure``) gets it back afterwards. Raises :class:`Cancelled` when
    ``cancel`` is set.
    """
    can_lock = lock_exposure and hasattr(source, "set_auto_exposure")
    was_auto = getattr(source, "auto_exposure", None)
    if can_lock:
        source.set_auto_exposure(False)
        if hasattr(source, "set_auto_white_balance"):
            source.set_auto_white_balance(False)
    frames: list[np.ndarray] = []
    try:
        for i, img in enumerate(images):
            if cancel is not None and cancel.is_set():
                raise Cancelled(f"cancelled after {i} of {len(images)} {label}s")
            projector.show(img)
            if settle_s > 0:
                time.sleep(settle_s)
            for _ in range(settle_frames):
                source.read()
            frames.append(source.read().color)
            yield Progress.count(i + 1, len(images), f"{label} {i + 1}/{len(images)}")
    finally:
        if can_lock and was_auto:
            source.set_auto_exposure(True)
    return frames


def run(gen: Generator, on_progress=None):
    """Drive a progress generator to its end and return its result."""
    while True:
        try:
            p = next(gen)
        except StopIteration as stop:
            return stop.value
        if on_progress is not None:
            on_progress(p)


