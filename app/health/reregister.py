"""Quick re-registration: after a bump, re-estimate the projector's pose relative to the
camera (``T_proj_color``) in a few seconds, without the board, keeping every intrinsic.

1. measure the projector's lag (:func:`app.devices.sync.projector_lag`), then project the
   Gray code (:mod:`calibration.graycode`, columns and rows, white, black) onto whatever
   surface is there and decode each colour pixel's projector pixel;
2. average a few depth frames with the projector dark (its light degrades the IR depth),
   lift every valid depth pixel to 3-D in the colour frame with the calibration's depth
   model, ``T_color_depth`` and depth scale (exactly what the live warp uses), and project
   it into the colour camera: where the decode is valid there and agrees with its
   neighbours, that point has a projector pixel (bilinear between the decoded stripe
   centres, so the stripes' quantisation averages out);
3. ``cv2.solvePnPRansac`` from the old pose (``useExtrinsicGuess``), then Levenberg-Marquardt
   on the inliers (``cv2.solvePnPRefineLM``), with the calibration's projector model.

The result is a new :class:`~calibration.calfile.Calibration` (the old one's fields, a new
``T_proj_color`` and ``reports.quick_reregistration``); :func:`save_reregistration` writes it
atomically over the file it came from (the previous file kept as a dated backup, fields this
app does not know kept) or to a new file. :func:`quick_reregister` is a generator (progress,
cancel between frames, like the calibration's device jobs); :func:`run_quick_reregister`
drives it to its end.
"""

from __future__ import annotations

import dataclasses
import threading
import time

import cv2
import numpy as np

from app.system.progress import Progress

#: depth frames averaged with the projector dark
DEPTH_FRAMES = 8
#: a correspondence whose decoded 2x2 neighbourhood spreads more than this (projector px) is dropped
MAX_SPREAD_PX = 3.0
#: correspondences given to the solver at most (a random subset, seeded)
MAX_POINTS = 20000


class ReregistrationError(RuntimeError):
    """The quick re-registration could not find the projector (too few correspondences, no
    solution): the message says what to do."""


def quick_reregister(source, projector, cal, cancel: threading.Event | None = None, depth_frames: int = DEPTH_FRAMES,
                     seed: int = 0):
    """The procedure of the module docstring, as a generator of
    :class:`~app.system.progress.Progress`; returns ``(new_cal, report)``. The caller owns
    the devices meanwhile (stop Live first: the projector shows the patterns)."""
    from app.calibrate.capture import capture_sequence, scaled
    from app.calibrate.depth_estimate import capture_dark_depth
    from app.devices.sync import projector_lag
    from calibration.graycode import GrayCodeLayout, decode, patterns

    if cal.projector is None or cal.T_proj_color is None:
        raise ValueError("the calibration has no projector: run the projector calibration first")
    if cal.depth is None:
        raise ValueError("the calibration has no depth camera model: the quick re-registration needs depth")
    t0 = time.perf_counter()
    reads = _CountingSource(source)
    size = tuple(projector.size)
    yield Progress(0.0, "measuring the projector's lag")
    lag = projector_lag(reads, projector)
    seq = patterns(size)
    gen = capture_sequence(reads, projector, seq, label="re-registration pattern", lag=lag, cancel=cancel)
    frames = yield from scaled(gen, 0.8)
    yield Progress(0.82, "depth with the projector dark")
    depth_raw = capture_dark_depth(reads, projector, frames=depth_frames, settle_frames=lag.settle_frames + 1)
    capture_s = time.perf_counter() - t0
    yield Progress(0.9, "decoding")
    dec = decode(frames, GrayCodeLayout(size))
    P, uv = correspondences(cal, dec, depth_raw * np.float32(cal.depth_scale))
    if len(P) < 50:
        raise ReregistrationError(f"only {len(P)} surface points have a decoded projector pixel (of "
                                  f"{int(dec.valid.sum())} decoded camera pixels): keep the projected area in the "
                                  "camera's and the depth camera's view, dim the room light, and try again")
    yield Progress(0.95, f"solving the projector's pose from {len(P)} points")
    T_new, rep = solve_pose(cal, P, uv, seed=seed)
    rep.update({"decoded_fraction": round(float(dec.valid.mean()), 4), "points": int(len(P)),
                "camera_frames": reads.count, "capture_s": round(capture_s, 2),
                "elapsed_s": round(time.perf_counter() - t0, 2), "lag_settle_frames": int(lag.settle_frames)})
    rep["moved_mm"], rep["turned_deg"] = _pose_change(cal.T_proj_color, T_new)
    new = dataclasses.replace(cal, T_proj_color=T_new,
                              reports={**cal.reports, "quick_reregistration": rep})
    yield Progress(1.0, f"re-registered: the projector moved {rep['moved_mm']:.2f} mm, turned "
                        f"{rep['turned_deg']:.3f} deg; reprojection {rep['rms_px']:.2f} px")
    return new, rep


def run_quick_reregister(source, projector, cal, on_progress=None, cancel: threading.Event | None = None, **kwargs):
    """Drive :func:`quick_reregister` to its end: ``(new_cal, report)``; ``on_progress`` gets
    each :class:`~app.system.progress.Progress` (a GUI worker or the API's job)."""
    from app.calibrate.capture import run

    return run(quick_reregister(source, projector, cal, cancel=cancel, **kwargs), on_progress)


def reregister_live(pipeline, calib_path=None, on_progress=None, cancel: threading.Event | None = None):
    """The quick re-registration for a running :class:`~app.live.pipeline.LivePipeline`: stop
    it (the projector must show the patterns), run on its source and projector, save the
    result (:func:`save_reregistration`, where ``calib_path`` is given). Returns
    ``(new_cal, report)`` with ``report["saved"]`` (the path or None). The caller starts Live
    again with ``new_cal`` (a pipeline's warp is made for one calibration) and calls the
    monitor's ``reset_reference``; a failure leaves the old calibration in use (restart Live
    with it)."""
    pipeline.stop()
    new, rep = run_quick_reregister(pipeline.source, pipeline.projector, pipeline.cal, on_progress=on_progress,
                                    cancel=cancel)
    rep["saved"] = save_reregistration(new, calib_path) if calib_path is not None else None
    return new, rep


def correspondences(cal, dec, depth_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) colour-frame points of valid depth pixels and (N, 2) their decoded projector
    pixels (see the module docstring, step 2)."""
    from app.surface.area import depth_points_color

    P, cuv = depth_points_color(depth_mm, cal)
    P = P.reshape(-1, 3)
    cuv = cuv.reshape(-1, 2)
    h, w = dec.valid.shape
    ok = np.all(np.isfinite(P), axis=1) & np.all(np.isfinite(cuv), axis=1)
    x, y = cuv[:, 0], cuv[:, 1]
    ok &= (x >= 0) & (x < w - 1) & (y >= 0) & (y < h - 1)
    idx = np.nonzero(ok)[0]
    x0 = np.floor(x[idx]).astype(np.intp)
    y0 = np.floor(y[idx]).astype(np.intp)
    tx, ty = x[idx] - x0, y[idx] - y0
    out = []
    good = np.ones(idx.size, bool)
    for m in (dec.proj_x, dec.proj_y):
        q = np.stack([m[y0, x0], m[y0, x0 + 1], m[y0 + 1, x0], m[y0 + 1, x0 + 1]], axis=1)
        fin = np.all(np.isfinite(q), axis=1)
        q = np.where(fin[:, None], q, 0.0)
        spread = q.max(axis=1) - q.min(axis=1)
        good &= fin & (spread <= MAX_SPREAD_PX)
        out.append((q[:, 0] * (1 - tx) + q[:, 1] * tx) * (1 - ty) + (q[:, 2] * (1 - tx) + q[:, 3] * tx) * ty)
    uv = np.stack(out, axis=1)[good]
    return P[idx[good]], uv


def solve_pose(cal, P: np.ndarray, uv: np.ndarray, seed: int = 0) -> tuple[np.ndarray, dict]:
    """``T_proj_color`` from colour-frame points and their projector pixels: RANSAC from the
    calibration's pose, then LM on the inliers. Returns (4x4, report)."""
    rng = np.random.default_rng(seed)
    if len(P) > MAX_POINTS:
        sel = rng.choice(len(P), MAX_POINTS, replace=False)
        P, uv = P[sel], uv[sel]
    K, dist = cal.projector.K, cal.projector.dist
    T0 = np.asarray(cal.T_proj_color, np.float64)
    rvec0, _ = cv2.Rodrigues(T0[:3, :3])
    tvec0 = T0[:3, 3].reshape(3, 1).copy()
    obj = np.ascontiguousarray(P, np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(uv, np.float64).reshape(-1, 1, 2)
    thr = max(2.0, 3.0 * cal.projector.size[0] / 1920.0)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K, dist, rvec0.copy(), tvec0.copy(), useExtrinsicGuess=True,
                                             iterationsCount=200, reprojectionError=thr, confidence=0.999,
                                             flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok or inl is None or len(inl) < 20:
        raise ReregistrationError("no projector pose fits the decoded points: is the projected area in the "
                                  "camera's view, and the calibration's projector model this projector's?")
    inl = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, dist, rvec, tvec,
                                      (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-10))
    proj, _ = cv2.projectPoints(obj[inl], rvec, tvec, K, dist)
    res = np.linalg.norm(proj.reshape(-1, 2) - img[inl].reshape(-1, 2), axis=1)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    return T, {"rms_px": float(np.sqrt(np.mean(res * res))), "inliers": int(len(inl)),
               "inlier_fraction": round(float(len(inl)) / len(P), 4), "method": "graycode+depth, PnP RANSAC + LM"}


def save_reregistration(cal, path) -> str:
    """Write the re-registered calibration to ``path`` atomically: onto the file it was
    loaded from, only ``T_proj_color`` and ``reports`` are replaced (what else the file holds
    now, fields this app does not know included, stays; the previous file is kept as a dated
    backup); to another path, in full. Refused (``CalibrationSaveError``) where the file
    changed on disk in a way that cannot be merged."""
    from calibration.calfile import save_calibration
    import os

    ours = cal.file is not None and cal.file.path == os.path.realpath(path)
    out = save_calibration(cal, path, only=("T_proj_color", "reports") if ours else None)
    return str(out)


def _pose_change(T_old: np.ndarray, T_new: np.ndarray) -> tuple[float, float]:
    """How far the projector's centre moved (mm) and how much it turned (deg), old -> new."""
    from app.warp.geometry import invert_T

    c_old = invert_T(T_old)[:3, 3]
    c_new = invert_T(T_new)[:3, 3]
    R = T_new[:3, :3] @ T_old[:3, :3].T
    ang = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
    return round(float(np.linalg.norm(c_new - c_old)), 3), round(ang, 4)


class _CountingSource:
    """A frame source that counts its reads (the procedure's camera frames)."""

    def __init__(self, source) -> None:
        self._s = source
        self.count = 0

    def read(self, timeout_s: float = 1.0):
        self.count += 1
        return self._s.read(timeout_s)

    def __getattr__(self, name):
        return getattr(self._s, name)
