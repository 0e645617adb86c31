"""``omnisurface api-bench``: what the robot API costs, on the virtual rig, headless.

Prints medians of:

* ``render_ms``: rendering a scene to content pixels (off the live loop) for 1, 16
  and 256 symbols of mixed kinds, and the worst case the limits allow (as many
  area-covering texts of 200 characters at 500 mm cap height as the drawing budget
  admits, then small targets up to 256 symbols);
* ``put_to_shown_ms``: from a client's PUT of an arrow at a new position to the live
  pipeline's first frame showing it (the pipeline running on the rig at its own pace);
  ``frames_to_shown``: live frames between the PUT's answer and that frame;
* ``live_frame_ms``: the live loop's median total time per frame while nothing changes
  and while a client replaces a 256-symbol scene 20 times a second (the loop swaps in
  a finished image, so the two should match).
"""

from __future__ import annotations

import statistics
import threading
import time

import numpy as np


def _scene(n: int, rng, worst: bool = False) -> dict:
    from app.api.scene import DRAW_BUDGET_AREAS

    kinds = ["arrow", "stop", "target", "outline", "text", "polygon"]
    out = {}
    for i in range(n):
        # worst: as many area-covering texts as the drawing budget admits, then small targets
        k = ("text" if i < DRAW_BUDGET_AREAS - 1 else "target") if worst else kinds[i % len(kinds)]
        x, y = float(rng.uniform(0, 300)), float(rng.uniform(0, 200))
        if k == "polygon":
            s = {"kind": k, "points_mm": (np.array([x, y]) + rng.uniform(-30, 30, (5, 2))).tolist()}
        elif k == "text":
            s = {"kind": k, "position_mm": [150.0, 100.0] if worst else [x, y],
                 "text": "W" * 200 if worst else f"step {i}", "size_mm": 500.0 if worst else 12.0}
        else:
            s = {"kind": k, "position_mm": [x, y], "size_mm": 5.0 if worst else float(rng.uniform(20, 80)),
                 "rotation_deg": float(rng.uniform(-180, 180))}
        out[f"s{i}"] = s
    return out


def run_api_bench(surface: str = "wavy", scale: float = 1.0, updates: int = 40) -> dict:
    from app.api.client import OmnisurfaceClient
    from app.api.scene import RobotScene
    from app.api.service import ApiService, rig_target

    rng = np.random.default_rng(0)
    rig, area, target = rig_target(surface, scale)
    pipeline = target.pipeline
    grid = pipeline.grid

    render = {}
    for name, n, worst in (("1", 1, False), ("16", 16, False), ("256", 256, False), ("256_worst", 256, True)):
        times = []
        for _ in range(5):
            s = RobotScene(grid=grid)
            s.replace(_scene(n, rng, worst), "bench", 0.0)
            t0 = time.perf_counter()
            s.render(grid, 0.0)
            times.append(1000.0 * (time.perf_counter() - t0))
        render[name] = round(statistics.median(times), 2)

    svc = ApiService(target, rate_per_s=1e4, burst=1e4)
    pipeline.start()
    url = svc.start("127.0.0.1", 0)
    c = OmnisurfaceClient(url, client_id="bench")
    try:
        time.sleep(1.0)
        idle = _live_ms(pipeline, 2.0)
        lat, lag = [], []
        W, H = area.size_mm
        for i in range(updates):
            t0 = time.perf_counter()
            r = c.put_symbol("a", kind="arrow", position_mm=[W * (0.3 + 0.4 * (i % 2)), H / 2], size_mm=80)
            while not (svc.target.shown_version is not None and svc.target.shown_version >= r["version"]
                       and pipeline.frames >= svc.target.shown_since_frame):
                time.sleep(0.0005)
            lat.append(1000.0 * (time.perf_counter() - t0))
            lag.append(svc.target.shown_since_frame - r["frame"])
        stop = threading.Event()
        big = [_scene(256, rng) for _ in range(4)]

        def churn():
            k = 0
            while not stop.is_set():
                c.replace_scene(big[k % 4])
                k += 1
                stop.wait(0.05)
        th = threading.Thread(target=churn, daemon=True)
        th.start()
        busy = _live_ms(pipeline, 3.0)
        stop.set()
        th.join(5)
    finally:
        svc.stop()
        pipeline.stop()
    return {"surface": surface, "scale": scale, "content_px": list(grid.size_px),
            "render_ms": render, "put_to_shown_ms": round(statistics.median(lat), 1),
            "put_to_shown_ms_max": round(max(lat), 1), "frames_to_shown_median": statistics.median(lag),
            "frames_to_shown_max": max(lag), "live_frame_ms_idle": idle, "live_frame_ms_scene_churn": busy,
            "scene_renders": len(svc.render_ms), "scene_render_ms_median": round(statistics.median(svc.render_ms), 1)}


def _live_ms(pipeline, seconds: float) -> float | None:
    n0 = pipeline.frames
    time.sleep(seconds)
    s = pipeline.stats()
    return round(s["stages_ms"]["total_ms"], 2) if pipeline.frames > n0 and s["stages_ms"]["total_ms"] else None
