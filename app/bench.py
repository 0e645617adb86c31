"""``omnisurface bench``: the live path's per-frame cost on this machine.

For an 848x480 depth frame and a 1920x1080 projector frame (the virtual rig at full
resolution, ``wavy``, the area found by the area step with the rig's exact
calibration), the median per-frame time of refine + warp map + remap, and in the
same loop the median time of one ``cv2.remap`` of the same frame with precomputed
fixed-point maps (the floor every pre-warp pays). The depth frame is cropped (timed
as part of refine) to the part the projector's rays can cross between 250 mm and 2 m,
its corners on the refiner's 4 x 4 block grid (``--full-depth`` refines all of it). Resident memory is read at the
start (after warm-up) and at the end of the run. Depth frames cycle through a bank
of noisy frames rendered once.

Stages (medians; per frame they add up to ``frame_ms``): ``refine_ms`` (crop +
refinement), ``intersect_ms`` (the warp's ``update``: rays -> surface -> content
coordinates on the coarse grid), ``upsample_ms`` and ``remap_ms`` (the warp's
``apply``: the fixed-point maps are made strip by strip and each strip is remapped at
once, the strips shared by two threads; ``upsample_ms`` is the calling thread's time
making maps, ``remap_ms`` the rest of ``apply``).
"""

from __future__ import annotations

import os
import time

import cv2
import numpy as np


def _rss_mb() -> float:
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2 ** 20
    except (OSError, ValueError):
        import resource
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_bench(frames: int = 10000, surface: str = "wavy", method: str = "geometric", bank: int = 8,
              threads: int | None = None, crop_depth: bool = True, progress=None) -> dict:
    from app.content import Symbol, SymbolScene
    from app.sim import RigConfig, VirtualRig
    from app.surface.area import detect_projection_area
    from app.surface.refine import DepthRefiner
    from app.warp import ContentGrid, make_warper, pick_step

    say = progress or (lambda m: None)
    if frames < 1:
        raise ValueError("--frames must be at least 1")
    if threads is not None:
        cv2.setNumThreads(int(threads))
    say("setting up the virtual rig (full resolution) and the projection area ...")
    rig = VirtualRig(surface, RigConfig(seed=0))
    cal = rig.truth.calibration()
    refiner = DepthRefiner(mode="default")
    area = detect_projection_area(rig.camera, rig.projector, cal, refiner=refiner)
    grid = ContentGrid.for_area(area.size_mm, 5.0)
    W, H = area.size_mm
    scene = SymbolScene([Symbol("arrow", (0.3 * W, 0.5 * H), 0.3 * W, 20, (0, 255, 0)),
                         Symbol("stop", (0.7 * W, 0.5 * H), 0.3 * H, 0, (0, 0, 255))])
    content = np.ascontiguousarray(scene.render(grid))
    warper = make_warper(cal, area, grid, method=method, step=pick_step(cal.projector.size, 24))
    x0, y0, x1, y1 = warper.depth_roi(align=refiner.params["decimate"]) if crop_depth else (0, 0, *cal.depth.size)
    depth_bank = [np.ascontiguousarray((rig.render_depth().astype(np.float32) * np.float32(cal.depth_unit_mm)))
                  for _ in range(bank)]
    out = None
    floor_out = None
    refiner.reset()
    # warm-up (allocations, caches)
    def crop(d):
        return d[y0:y1, x0:x1] if crop_depth else d      # a view: the refiner's first pass copies it

    for i in range(10):
        warper.update(refiner.refine(crop(depth_bank[i % bank])), offset=(x0, y0))
        out = warper.apply(content, dst=out)
    # the floor: one remap of the whole projector frame with precomputed fixed-point maps
    m1, m2 = cv2.convertMaps(warper.full_map(), None, cv2.CV_16SC2)
    rss0 = _rss_mb()
    frame_ms = np.empty(frames)
    floor_ms = np.empty(frames)
    stage = {k: np.empty(frames) for k in ("refine_ms", "intersect_ms", "upsample_ms", "remap_ms")}
    say(f"timing {frames} frames ...")
    pc = time.perf_counter
    for i in range(frames):
        d = depth_bank[i % bank]
        t0 = pc()
        s = refiner.refine(crop(d))
        t1 = pc()
        warper.update(s, offset=(x0, y0))
        t2 = pc()
        out = warper.apply(content, dst=out)
        t3 = pc()
        floor_out = cv2.remap(content, m1, m2, cv2.INTER_LINEAR, dst=floor_out, borderMode=cv2.BORDER_CONSTANT,
                              borderValue=0)
        t4 = pc()
        frame_ms[i] = 1000 * (t3 - t0)
        floor_ms[i] = 1000 * (t4 - t3)
        # the stages add up to the frame: the upsampling is timed inside apply (made strip
        # by strip, each strip remapped at once), the rest of apply is the remap
        up = warper.timings.get("upsample_ms", 0.0)
        stage["refine_ms"][i] = 1000 * (t1 - t0)
        stage["intersect_ms"][i] = 1000 * (t2 - t1)
        stage["upsample_ms"][i] = up
        stage["remap_ms"][i] = 1000 * (t3 - t2) - up
        if progress and frames >= 1000 and (i + 1) % 1000 == 0:
            say(f"  {i + 1} frames, median {np.median(frame_ms[:i + 1]):.2f} ms, RSS {_rss_mb():.1f} MB")
    rss1 = _rss_mb()
    f = float(np.median(frame_ms))
    fl = float(np.median(floor_ms))
    return {
        "frame_ms": f,
        "remap_floor_ms": fl,
        "ratio": f / fl,
        "fps": 1000.0 / f,
        "stages_ms": {k: float(np.median(v)) for k, v in stage.items()},
        "frame_ms_p90": float(np.percentile(frame_ms, 90)),
        "frames": int(frames),
        "rss_start_mb": round(rss0, 1),
        "rss_end_mb": round(rss1, 1),
        "method": method,
        "surface": surface,
        "depth_size": list(cal.depth.size),
        "depth_roi": [x0, y0, x1, y1] if crop_depth else None,
        "projector_size": list(cal.projector.size),
        "content_size": list(grid.size_px),
        "warp_grid_step_px": warper.step,
        "cv2_threads": cv2.getNumThreads(),
        "cpu_count": os.cpu_count(),
    }
