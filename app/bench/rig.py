"""Timing of the virtual rig on this machine (``omnisurface sim bench``)."""

from __future__ import annotations

import platform
import time

import numpy as np

from app.sim.geometry import make_T, rot_xyz_deg
from app.sim.rig import make_rig


def _median_ms(fn, n: int) -> float:
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return round(1000 * float(np.median(ts)), 2)


def run_bench(surface: str = "wavy", frames: int = 15, scale: float = 1.0) -> dict:
    t0 = time.perf_counter()
    rig = make_rig(surface, scale)
    rig.surface_color()
    t_surface = time.perf_counter() - t0
    t0 = time.perf_counter()
    rig.build_color_geometry()
    t_color_geom = time.perf_counter() - t0
    t0 = time.perf_counter()
    rig.build_depth_geometry()
    t_depth_geom = time.perf_counter() - t0
    w, h = rig.projector.size
    x = np.arange(w)
    # Gray-code-like stripes of every period, different each frame, grey and colour
    patterns = [np.repeat(((x >> b) & 1).astype(np.uint8)[None, :] * 255, h, axis=0) for b in range(10)]
    it = iter(range(10 ** 9))

    def grey_frame():
        rig.projector.show(patterns[next(it) % len(patterns)])
        rig.render_color()

    colour_img = np.dstack([patterns[3], patterns[5], patterns[7]])

    def colour_frame():
        rig.projector.show(colour_img)
        rig.render_color()

    grey_ms = _median_ms(grey_frame, frames)
    colour_ms = _median_ms(colour_frame, frames)
    depth_ms = _median_ms(rig.render_depth, frames)
    # a new board pose: the cost of each pose in a simulated calibration
    t0 = time.perf_counter()
    rig.place_board("chess:9x6:25", make_T(rot_xyz_deg(200, 10, 5), [-100.0, 60.0, 80.0]))
    rig.build_color_geometry()
    rig.build_depth_geometry()
    t_pose = time.perf_counter() - t0
    cw, ch = rig.config.color.size
    dw, dh = rig.config.depth.size
    return {
        "machine": f"{platform.machine()}, {__import__('os').cpu_count()} cores",
        "surface": surface,
        "color_size": f"{cw}x{ch}", "depth_size": f"{dw}x{dh}", "supersample": rig.config.supersample,
        "color_frame_ms_grey_pattern": grey_ms,
        "color_frame_ms_colour_image": colour_ms,
        "depth_frame_ms": depth_ms,
        "scene_setup_s_surface": round(t_surface, 2),
        "scene_setup_s_color": round(t_color_geom, 2),
        "scene_setup_s_depth": round(t_depth_geom, 2),
        "new_board_pose_s": round(t_pose, 2),
        "frames_timed": frames,
    }
