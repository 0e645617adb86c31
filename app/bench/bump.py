"""``omnisurface sim bump``: the virtual rig's projector is knocked during Live; how soon the
calibration health monitor (:mod:`app.health.monitor`) flags it, how well it estimates the
shift, and whether the quick re-registration (:mod:`app.health.reregister`) restores the
accuracy.

1. a virtual rig, a calibration (the rig's exact one unless a file is given, as
   ``evaluate --truth-calibration``), the projection area detected with it, and the live
   pipeline (:class:`~app.live.pipeline.LivePipeline`) showing the 50 mm grid with a
   monitor attached through its hook;
2. the still run: ``still_s`` simulated seconds; every check (``check_hz``) reads one frame
   set, the pipeline refines, warps and shows it, and the monitor checks the frame it was
   handed. Simulated time: between checks the rig's clock skips the frames nobody looks at
   (``VirtualRig.skip_frames``), so ten simulated minutes take 2400 frames at 4 Hz, not
   18000: the monitor sees exactly the frames it would sample live (the sensor noise, the
   projector lag and the auto-exposure of each rendered frame are the rig's), the live
   pipeline's refiner sees them at 4 Hz instead of 30 Hz (its temporal filter averages
   fewer frames per second: if anything, a noisier surface). Every flag raised here is a
   false alarm;
3. the knock: the rig's projector turns by ``rotate_deg`` about its own x axis (the image's
   rows: content moves up or down the surface) and moves by ``translate_mm`` along its x
   axis; ``true_shift_mm`` is the referee's mean displacement, in the plane frame (x, y),
   of where the content's projector pixels land on the true surface, before against after;
4. checks go on until the monitor flags it (``detected_after_s``: simulated seconds from
   the knock to the check that raised the flag), then ``estimated_shift_mm`` is the
   monitor's shift two checks later;
5. the quick re-registration on the knocked rig (``quick_s``: wall time here, rendering
   of the simulated frames included; ``quick_device_s``: the camera frames it read at the
   rig's frame rate plus its computing, what it takes with a real 30 fps camera);
6. the landing error (:func:`app.accuracy.evaluate.evaluate`, the rig's truth as referee,
   40 dots, the same area) before the knock, after it with the old calibration, and after
   it with the re-registered one.
"""

from __future__ import annotations

import time

import numpy as np


def knock(rotate_deg: float, translate_mm: float) -> np.ndarray:
    """The projector's move in its own frame: a turn about its x axis, a shift along x."""
    a = np.radians(float(rotate_deg))
    T = np.eye(4)
    T[:3, :3] = [[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]]
    T[0, 3] = float(translate_mm)
    return T


def content_landing_xy(rig, area, pipeline) -> tuple[np.ndarray, np.ndarray]:
    """The referee: plane-frame (x, y) where the projector pixels that show content (the
    pipeline's coarse warp grid) land on the rig's true surface; and those pixels."""
    w = pipeline.warper
    coarse = w.coarse
    U, V = np.meshgrid(w.us, w.vs)
    pw, ph = rig.projector.size
    sel = (coarse[..., 0] > -1.0e5) & (U >= 0) & (U <= pw - 1) & (V >= 0) & (V <= ph - 1)
    uv = np.stack([U[sel], V[sel]], axis=1)
    return landing_xy(rig, area, uv), uv


def landing_xy(rig, area, uv: np.ndarray) -> np.ndarray:
    from app.warp.geometry import invert_T, transform

    Pw = rig.truth.projector_points(uv[:, 0], uv[:, 1])
    T_world_plane = rig.config.T_world_color @ area.T_color_plane
    return transform(invert_T(T_world_plane), Pw)[:, :2]


def run_bump_bench(rotate_deg: float = 0.2, translate_mm: float = 0.0, still_s: float = 60.0,
                   surface: str = "wavy", scale: float = 0.5, seed: int = 0, realism: str | None = None,
                   device_seed: int = 0, calib=None, check_hz: float = 4.0, max_wait_s: float = 10.0,
                   points: int = 40, evaluate_accuracy: bool = True, rig_overrides: dict | None = None,
                   progress=None) -> dict:
    """Run the bench of the module docstring; returns its JSON-ready result."""
    from app.accuracy.evaluate import evaluate
    from app.content.render import GridContent
    from app.health.monitor import HealthMonitor
    from app.health.reregister import run_quick_reregister
    from app.live.pipeline import LivePipeline
    from app.sim import make_rig
    from app.surface.area import ProjectionArea, detect_projection_area

    say = progress or (lambda msg: None)
    t_start = time.perf_counter()
    rig = make_rig(surface, scale=scale, seed=seed, realism=realism, device_seed=device_seed, **(rig_overrides or {}))
    cal = calib if calib is not None else rig.truth.calibration()
    if tuple(cal.projector.size) != tuple(rig.projector.size):
        raise ValueError(f"the calibration's projector is {cal.projector.size[0]}x{cal.projector.size[1]} px but the "
                         f"virtual rig's at scale {scale:g} is {rig.projector.size[0]}x{rig.projector.size[1]}: pass "
                         "the --scale the calibration was made at")
    if cal.projection_area is not None:
        area = ProjectionArea.from_calibration(cal)
    else:
        say("detecting the projection area")
        area = detect_projection_area(rig.camera, rig.projector, cal)
        cal.set_projection_area(area)
    config_before = rig.config
    pipe = LivePipeline(rig.camera, rig.projector, cal, GridContent(), area=area)
    events: list[dict] = []
    mon = HealthMonitor.for_pipeline(pipe, rate_hz=check_hz, on_event=events.append)
    pipe.attach_health(mon)
    fps = float(rig.config.fps)
    skip = max(0, int(round(fps / check_hz)) - 1)
    check_ms: list[float] = []

    def tick():
        rig.skip_frames(skip)
        pipe.step()
        c = mon.check_pending()
        if c is not None:
            check_ms.append(c.elapsed_ms)
        return c

    n_still = int(round(still_s * check_hz))
    say(f"still run: {still_s:g} simulated s ({n_still} checks at {check_hz:g} Hz)")
    t_still = time.perf_counter()
    shifts_still = []
    for k in range(n_still):
        tick()
        if mon.last_shift_mm is not None:
            shifts_still.append(mon.last_shift_mm)
        if k and k % max(1, int(60 * check_hz)) == 0:
            say(f"  {k / check_hz:.0f} s simulated, {mon.alarms} alarm(s)")
    still_wall_s = time.perf_counter() - t_still
    false_alarms = mon.alarms
    status_still = mon.status()
    # the knock
    landed_before, uv = content_landing_xy(rig, area, pipe)
    rig.bump_projector(knock(rotate_deg, translate_mm))
    landed_after = landing_xy(rig, area, uv)
    d = np.linalg.norm(landed_after - landed_before, axis=1)
    true_shift = float(np.nanmean(d))
    # the knock shows from the next frame rendered on
    t_bump_s = float(pipe.last_frameset.color_timestamp_ms) / 1000.0 + 1.0 / fps
    say(f"knocked: {rotate_deg:g} deg, {translate_mm:g} mm (true shift {true_shift:.2f} mm)")
    detected_after = None
    alarms_before = mon.alarms
    n_wait = int(round(max_wait_s * check_hz))
    for _ in range(n_wait):
        tick()
        if mon.alarms > alarms_before:
            detected_after = float(mon.flagged_at_s) - t_bump_s
            break
    for _ in range(2):
        tick()
    estimated = mon.shift_mm
    say("quick re-registration")
    t_q = time.perf_counter()
    new_cal, rep = run_quick_reregister(rig.camera, rig.projector, cal)
    quick_s = time.perf_counter() - t_q
    quick_device_s = rep["camera_frames"] / fps + (rep["elapsed_s"] - rep["capture_s"])
    out = {
        "surface": rig.surface.name, "scale": float(scale), "seed": int(seed), "realism": rig.config.realism,
        "rotate_deg": float(rotate_deg), "translate_mm": float(translate_mm), "still_s": float(still_s),
        "check_hz": float(check_hz),
        "detected_after_s": None if detected_after is None else round(detected_after, 3),
        "estimated_shift_mm": None if estimated is None else round(estimated, 3),
        "true_shift_mm": round(true_shift, 3),
        "estimate_error_pct": None if estimated is None or true_shift <= 0 else
        round(100.0 * (estimated - true_shift) / true_shift, 1),
        "false_alarms": int(false_alarms),
        "still_shift_p99_mm": round(float(np.percentile(shifts_still, 99)), 3) if shifts_still else None,
        "still_shift_max_mm": round(float(np.max(shifts_still)), 3) if shifts_still else None,
        "threshold_mm": mon.threshold_mm,
        "check_ms_median": round(float(np.median(check_ms)), 2) if check_ms else None,
        "still_wall_s": round(still_wall_s, 1),
        "quick_s": round(quick_s, 2), "quick_device_s": round(quick_device_s, 2),
        "quick_camera_frames": rep["camera_frames"], "quick_points": rep["points"],
        "quick_rms_px": round(rep["rms_px"], 3), "quick_moved_mm": rep["moved_mm"],
        "quick_turned_deg": rep["turned_deg"],
        "skipped_checks": status_still["skipped"],
    }
    if evaluate_accuracy:
        say("landing error: before, after the knock, after the quick re-registration")
        ev = dict(points=points, seed=seed, area=area)
        out["rmse_before_mm"] = _r(evaluate(cal, rig.surface, config=config_before, **ev).summary["rmse_mm"])
        out["rmse_after_bump_mm"] = _r(evaluate(cal, rig.surface, config=rig.config, **ev).summary["rmse_mm"])
        out["rmse_after_quick_mm"] = _r(evaluate(new_cal, rig.surface, config=rig.config, **ev).summary["rmse_mm"])
    out["elapsed_s"] = round(time.perf_counter() - t_start, 1)
    out["events"] = events
    return out


def _r(v):
    return None if v is None else round(float(v), 3)
