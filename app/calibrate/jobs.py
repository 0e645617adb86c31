"""The calibration steps' device jobs: what a worker runs against the camera and the
projector output for one capture, one Gray-code pose, the projection area. Plain
functions and generators (progress as :class:`~app.system.progress.Progress`,
cancelled between frames); the GUI runs them on its workers, with the preview paused
(:func:`exclusive_job`)."""

from __future__ import annotations

import inspect

import numpy as np

from app.devices.sync import projector_lag
from app.system.progress import Progress
from calibration.boards import BoardSpec
from calibration.calfile import Calibration
from calibration.errors import CalibrationError


def settle_frames(source, out) -> int:
    """Frames to discard after blanking the projector for a camera view: the measured
    lag's where it is known (a Gray-code capture measured it), else 3 (a blank after a
    blank shows nothing new; the room light is what a camera view needs)."""
    lag = projector_lag(source, out, measure=False)
    return lag.settle_frames if lag is not None else 3


def capture_view_job(source, out, spec: BoardSpec, name: str):
    """Blank the projector (room light only), read a fresh colour frame, detect the board."""
    w, h = out.size
    if w and h:
        out.show(np.zeros((h, w), np.uint8))
    fs = None
    for _ in range(settle_frames(source, out) + 1):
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


def gray_code_job(source, out, spec: BoardSpec, name: str):
    """The Gray code sequence for one board pose, then detection, decoding and the
    corner correspondences (a generator: progress, cancel between frames). Returns
    ``name``, ``white`` (the white frame), ``det``, ``dec``, ``pose`` (a
    :class:`~calibration.procam.ProcamPose`), ``dropped_px`` ((M, 2) camera px of
    the corners without projector coordinates) and ``depth_mm`` (the averaged depth
    with the projector dark, for :func:`procam_job`'s depth estimate)."""
    from app.calibrate.capture import capture_sequence, scaled
    from app.calibrate.depth_estimate import capture_dark_depth
    from calibration.correspondences import pose_correspondences
    from calibration.detect import detect_board
    from calibration.graycode import GrayCodeLayout, decode, patterns

    size = out.size
    seq = patterns(size)
    yield Progress(0.0, "measuring the projector's lag")
    lag = projector_lag(source, out)
    capture_report: dict = {}
    gen = capture_sequence(source, out, seq, label=f"{name} pattern", lag=lag, report=capture_report)
    try:
        frames = yield from scaled(gen, 0.9)
    finally:
        w, h = size
        out.show(np.zeros((h, w), np.uint8))
    from app.calibrate.capture import MAX_MOTION_PX, board_motion_px

    moved = board_motion_px(capture_report["lead_in"], frames[-1], spec)
    if moved is not None and moved > MAX_MOTION_PX:
        raise CalibrationError(f"{name}: the board moved by {moved:.1f} px during the capture (more than "
                               f"{MAX_MOTION_PX:g} px); hold it still, or rest it, and capture again")
    yield Progress(0.91, f"{name}: depth with the projector dark")
    dark_depth = capture_dark_depth(source, out, settle_frames=lag.settle_frames + 2)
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
    pose.info["capture"] = {"settle_frames": capture_report["settle_frames"],
                            "late_captures": capture_report["late_captures"],
                            "board_motion_px": None if moved is None else round(moved, 3)}
    if len(pose.object_mm) < 6:
        raise CalibrationError(f"{name}: only {len(pose.object_mm)} corners have projector coordinates; "
                               "move the board into the projected area")
    return {"name": name, "white": white, "det": det, "dec": dec, "pose": pose, "dropped_px": corr.dropped_px,
            "depth_mm": dark_depth}


def procam_job(captures: list[dict], camera, projector_size, fields: dict):
    """The projector step's solve: the projector from the captured poses
    (:func:`calibration.procam.calibrate_procam` with the colour camera ``camera``), then
    the depth camera's ``T_color_depth`` and depth scale from the poses' dark depth
    (:func:`app.calibrate.depth_estimate.depth_fields`; ``fields`` are the device's
    :func:`app.calibrate.records.source_fields`). Returns ``(procam, fields, depth_report)``."""
    from app.calibrate.depth_estimate import depth_fields, depth_view
    from calibration.procam import calibrate_procam

    pc = calibrate_procam([c["pose"] for c in captures], tuple(camera.size), tuple(projector_size), camera=camera)
    views = [depth_view(c["name"], c["det"], c["depth_mm"], c["pose"]) for c in captures
             if c.get("depth_mm") is not None]
    fields, report = depth_fields(fields, views, pc.camera, pc)
    return pc, fields, report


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
