"""The calibration steps' device jobs: what a worker runs against the camera and the
projector output for one capture, one Gray-code pose, the projection area. Plain
functions and generators (progress as :class:`~app.system.progress.Progress`,
cancelled between frames); the GUI runs them on its workers, with the preview paused
(:func:`exclusive_job`)."""

from __future__ import annotations

import inspect

import numpy as np

from app.system.progress import Progress
from calibration.boards import BoardSpec
from calibration.calfile import Calibration
from calibration.errors import CalibrationError


def settle_frames(device) -> int:
    """Frames to discard after showing a pattern on ``device`` (an opened device, or None):
    the virtual rig shows it after exactly its ``projector_latency_frames``; a real
    projector and camera lag a few frames."""
    return int(device.rig.config.projector_latency_frames) if device is not None and device.rig is not None else 3


def capture_view_job(source, out, spec: BoardSpec, name: str, settle: int):
    """Blank the projector (room light only), read a fresh colour frame, detect the board."""
    w, h = out.size
    if w and h:
        out.show(np.zeros((h, w), np.uint8))
    fs = None
    for _ in range(settle + 1):
        fs = source.read()
    from calibration.detect import detect_board

    return fs.color, detect_board(fs.color, spec, name=name)


def place_virtual_board_job(source, out, rig, spec: BoardSpec, poses, k: int, n: int, seed: int,
                            in_projector: bool):
    """Put the virtual rig's board at generated pose ``k`` (the poses are generated on the
    first call: :func:`app.calibrate.simulated.board_poses`); returns the poses."""
    if poses is None:
        from app.calibrate.simulated import board_poses

        poses = board_poses(rig, spec, n, seed=seed, in_projector=in_projector)
    source.place_board(spec, poses[k % len(poses)])
    return poses


def gray_code_job(source, out, spec: BoardSpec, name: str, settle: int):
    """The Gray code sequence for one board pose, then detection, decoding and the
    corner correspondences (a generator: progress, cancel between frames). Returns
    ``name``, ``white`` (the white frame), ``det``, ``dec``, ``pose`` (a
    :class:`~calibration.procam.ProcamPose`) and ``dropped_px`` ((M, 2) camera px of
    the corners without projector coordinates)."""
    from app.calibrate.capture import capture_sequence
    from calibration.correspondences import pose_correspondences
    from calibration.detect import detect_board
    from calibration.graycode import GrayCodeLayout, decode, patterns

    size = out.size
    seq = patterns(size)
    gen = capture_sequence(source, out, seq, settle_frames=settle, label=f"{name} pattern")
    try:
        while True:
            p = next(gen)
            yield Progress(0.9 * p.done / p.total, p.message)
    except StopIteration as stop:
        frames = stop.value
    finally:
        gen.close()
        w, h = size
        out.show(np.zeros((h, w), np.uint8))
    yield Progress(0.92, f"{name}: detecting the board in the white frame")
    white = frames[-2]
    det = detect_board(white, spec, name=name)
    if det is None:
        raise CalibrationError(f"{name}: the board was not found in the white frame; keep the whole board inside "
                               "the projected area and the camera's view")
    yield Progress(0.95, f"{name}: decoding")
    dec = decode(frames, GrayCodeLayout(size))
    corr = pose_correspondences(name, det, dec)
    pose = corr.pose()
    if len(pose.object_mm) < 6:
        raise CalibrationError(f"{name}: only {len(pose.object_mm)} corners have projector coordinates; "
                               "move the board into the projected area")
    return {"name": name, "white": white, "det": det, "dec": dec, "pose": pose, "dropped_px": corr.dropped_px}


def area_job(source, out, cal: Calibration):
    from app.surface.area import detect_projection_area

    yield Progress(0.1, "projecting white and black, reading depth")
    area = detect_projection_area(source, out, cal)
    w, h = out.size
    out.show(np.full((h, w), 255, np.uint8))
    fs = None
    for _ in range(2):
        fs = source.read()
    out.show(np.zeros((h, w), np.uint8))
    return area, fs.color, cal


def area_without_board_job(source, out, cal):
    """The area step on the virtual rig: the virtual board is taken away first."""
    source.place_board(None, None)
    return (yield from area_job(source, out, cal))


def exclusive_job(pump, func, *args):
    """Stop the preview's frame pump (and wait for its read in flight), then run ``func``."""
    if pump is not None:
        pump.stop()
        pump.wait()
    out = func(*args)
    if inspect.isgenerator(out):
        return (yield from out)
    return out
