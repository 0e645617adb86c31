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
from app.devices.sync import (ProjectorLag, exposure_locked, frame_change, image_change, read_until_changed,
                              small_grey)
from app.system.progress import Cancelled, Progress


def capture_sequence(source: FrameSource, projector: ProjectorOutput, images: list[np.ndarray],
                     settle_frames: int = 2, settle_s: float = 0.0, lock_exposure: bool = True,
                     cancel: threading.Event | None = None, label: str = "pattern",
                     lag: ProjectorLag | None = None, report: dict | None = None
                     ) -> Generator[Progress, None, list[np.ndarray]]:
    """Show each image, let it settle (``settle_s`` seconds and/or ``settle_frames``
    frames discarded: real projectors lag), grab one colour frame.

    With a measured ``lag`` (:func:`app.devices.sync.measure_lag`) its settle frames are
    used and every capture is checked: where an image differs coarsely from the one
    before (:func:`~app.devices.sync.image_change`), its frame must differ from the
    previous capture by at least a third of what that change would give at the measured
    white-black contrast, else the frame is the previous image still (the projector was
    slower than measured) and the next one is read, up to ``MAX_READS``; the sequence
    then starts from a black frame, so that the first image is checked too. ``report``
    (a dict) receives ``late_captures`` (captures that needed more frames),
    ``extra_reads``, ``settle_frames`` and, with ``lag``, ``lead_in`` (the colour frame
    of the black lead-in: the scene before the sequence, for :func:`board_motion_px`).

    The camera's auto-exposure and auto white balance are locked for the sequence
    where the device allows it (:func:`~app.devices.sync.exposure_locked`), so every
    pattern is seen at the same exposure (auto-exposure chasing the patterns is what
    ruins a Gray code decode). Raises :class:`Cancelled` when ``cancel`` is set.
    """
    if lag is not None:
        settle_frames = lag.settle_frames
    frames: list[np.ndarray] = []
    late = extra_reads = 0
    prev_small = None
    with exposure_locked(source, lock_exposure):
        if lag is not None and images:
            # start from black, so that the first image is checked too
            h, w = images[0].shape[:2]
            lead_in = np.zeros((h, w), np.uint8)
            projector.show(lead_in)
            for _ in range(settle_frames):
                source.read()
            lead_in_frame = source.read().color
            prev_small = small_grey(lead_in_frame)
            if report is not None:
                report["lead_in"] = lead_in_frame
        for i, img in enumerate(images):
            if cancel is not None and cancel.is_set():
                raise Cancelled(f"cancelled after {i} of {len(images)} {label}s")
            projector.show(img)
            if settle_s > 0:
                time.sleep(settle_s)
            for _ in range(settle_frames):
                source.read()
            color = source.read().color
            if lag is not None:
                small = small_grey(color)
                f = image_change(images[i - 1] if i > 0 else lead_in, img)
                if prev_small is not None and f >= 0.15:
                    need = f * lag.contrast_dn / 3.0
                    if frame_change(small, prev_small) < need:
                        fs, n = read_until_changed(source, prev_small, need)
                        color, small = fs.color, small_grey(fs.color)
                        late += 1
                        extra_reads += n
                prev_small = small
            frames.append(color)
            yield Progress.count(i + 1, len(images), f"{label} {i + 1}/{len(images)}")
    if report is not None:
        report.update({"settle_frames": settle_frames, "late_captures": late, "extra_reads": extra_reads})
    return frames


def scaled(gen: Generator, upto: float):
    """Drive the progress generator ``gen`` as a stage of a longer one: its progress is
    yielded scaled into [0, ``upto``]; returns its value (``frames = yield from scaled(...)``)."""
    try:
        while True:
            p = next(gen)
            yield Progress(upto * p.fraction, p.message)
    except StopIteration as stop:
        return stop.value
    finally:
        gen.close()


def run(gen: Generator, on_progress=None):
    """Drive a progress generator to its end and return its result."""
    while True:
        try:
            p = next(gen)
        except StopIteration as stop:
            return stop.value
        if on_progress is not None:
            on_progress(p)


# a board that moved more than this between the start and the end of its Gray code capture
# is captured again: the patterns of a moving board decode to the wrong projector pixels
MAX_MOTION_PX = 1.0


def board_motion_px(before: np.ndarray, after: np.ndarray, spec) -> float | None:
    """How far the board moved between two colour frames of the same pose (the black
    lead-in before a Gray code sequence and its final black frame, both in room light):
    the median displacement of its detected corners (px); None when it is not found in
    both."""
    from calibration.detect import detect_board

    a, b = detect_board(before, spec), detect_board(after, spec)
    if a is None or b is None:
        return None
    common, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    if len(common) < 4:
        return None
    return float(np.median(np.linalg.norm(a.image_px[ia] - b.image_px[ib], axis=1)))
