"""``omnisurface evaluate --photometric``: how uniform a grey and how true a colour chart
look in the virtual rig's camera, without and with the photometric compensation.

Pipeline (:func:`evaluate_photometric`):

1. a virtual rig on the surface (and ``--albedo`` texture); the area step runs with
   the calibration under test; the live pipeline refines depth and pre-warps;
2. the photometric model is learned through the rig's camera and projector (full-frame
   grey levels, :func:`app.photometric.model.learn`) and the compensation made from it;
3. a uniform mid-grey (sRGB 128) and a ColorChecker-like chart (24 patches, the sRGB
   values of the X-Rite chart) are shown through the live pipeline, compensation off
   and on, and the camera's frame captured (exposure locked, four frames averaged);
4. the referee: which content point each camera pixel sees comes from the rig's truth
   (projector pixel -> true surface point -> true camera pixel); over the correction
   area (3 mm in from its edge; the chart's patches 20 % in from theirs):

   - ``cov``: the coefficient of variation (std / mean) of the grey in the camera's
     LINEAR light (its frames' gamma undone with the rig's true camera gamma), of the
     mean of the three channels per pixel;
   - ``delta_e``: the mean CIEDE2000 between each chart pixel as the camera sees it and
     the chart's colour, after one gain and offset per channel fitted over the chart by
     least squares (the camera's white balance and exposure, a viewer's adaptation to the
     light and to the surface's mean tint; the same fit for both runs);
   - ``clipped_pct``: the share of the correction area that cannot reach the
     compensation's black or white target (the clipping rule, :mod:`app.photometric.model`);
   - ``extra_ms``: the median time of the compensation of one projector frame, against the
     plain remap (``remap_ms``) timed in the same loop.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from app.photometric.colour import bgr8_to_lab, delta_e2000

# X-Rite ColorChecker Classic, sRGB (R, G, B), rows top to bottom
CHART_RGB = (
    (115, 82, 68), (194, 150, 130), (98, 122, 157), (87, 108, 67), (133, 128, 177), (103, 189, 170),
    (214, 126, 44), (80, 91, 166), (193, 90, 99), (94, 60, 108), (157, 188, 64), (224, 163, 46),
    (56, 61, 150), (70, 148, 73), (175, 54, 60), (231, 199, 31), (187, 86, 149), (8, 133, 161),
    (243, 243, 242), (200, 200, 200), (160, 160, 160), (122, 122, 121), (85, 85, 85), (52, 52, 52),
)
GREY = 128
EDGE_MM = 3.0
AVERAGE_FRAMES = 4
PATCH_INSET = 0.2


class _Image:
    """Content: a fixed image made for the grid (``fn(grid) -> (h, w, 3) uint8``)."""

    def __init__(self, fn) -> None:
        self._fn = fn

    def render(self, grid) -> np.ndarray:
        return self._fn(grid)


def grey_content(grid, level: int = GREY) -> np.ndarray:
    return np.full((grid.size_px[1], grid.size_px[0], 3), level, np.uint8)


def chart_layout(grid) -> tuple[np.ndarray, np.ndarray]:
    """The chart image (6 x 4 patches filling the grid, 4 % gaps of mid grey) and the
    patch index of every content pixel inside a patch's inner part (-1 elsewhere)."""
    w, h = grid.size_px
    img = np.full((h, w, 3), GREY, np.uint8)
    index = np.full((h, w), -1, np.int16)
    pw, ph = w / 6.0, h / 4.0
    for i, rgb in enumerate(CHART_RGB):
        r, c = divmod(i, 6)
        x0, x1 = int(round(c * pw + 0.02 * pw)), int(round((c + 1) * pw - 0.02 * pw))
        y0, y1 = int(round(r * ph + 0.02 * ph)), int(round((r + 1) * ph - 0.02 * ph))
        img[y0:y1, x0:x1] = rgb[::-1]
        ix0, ix1 = int(round(c * pw + PATCH_INSET * pw)), int(round((c + 1) * pw - PATCH_INSET * pw))
        iy0, iy1 = int(round(r * ph + PATCH_INSET * ph)), int(round((r + 1) * ph - PATCH_INSET * ph))
        index[iy0:iy1, ix0:ix1] = i
    return img, index


def camera_content_px(rig, full_map: np.ndarray, step: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """The referee's mapping: for projector pixels on a ``step`` grid, the content pixel the
    warp puts there and the TRUE colour-camera pixel where its light lands (the rig's ray
    caster and optics). Returns (content_px (N, 2), camera_px (N, 2) int, rounded)."""
    h, w = full_map.shape[:2]
    vv, uu = np.mgrid[step // 2:h:step, step // 2:w:step]
    c = full_map[vv, uu].reshape(-1, 2)
    inside = np.all(np.abs(c) < 1e5, axis=1)
    u, v, c = uu.ravel()[inside], vv.ravel()[inside], c[inside]
    P = rig.truth.projector_points(u.astype(np.float64), v.astype(np.float64))
    hit = np.all(np.isfinite(P), axis=1)
    cam = rig.truth.color_pixels(P[hit])
    return c[hit], np.round(cam).astype(np.int64)


def _sample_camera(cam_px, color_shape):
    H, W = color_shape[:2]
    ok = (cam_px[:, 0] >= 0) & (cam_px[:, 0] < W) & (cam_px[:, 1] >= 0) & (cam_px[:, 1] < H)
    return ok


def coefficient_of_variation(frame: np.ndarray, cam_px: np.ndarray, gamma: float) -> float:
    """std / mean of the per-pixel mean of the channels, in linear light, over the camera
    pixels ``cam_px`` (each counted once)."""
    flat = np.unique(cam_px[:, 1] * frame.shape[1] + cam_px[:, 0])
    vals = frame.reshape(-1, 3)[flat].astype(np.float64)
    lin = (np.clip(vals, 0, 255) / 255.0) ** gamma
    m = lin.mean(axis=1)
    return float(m.std() / m.mean())


def chart_delta_e(frame: np.ndarray, cam_px: np.ndarray, want_bgr: np.ndarray) -> float:
    """Mean CIEDE2000 between the camera's colour at ``cam_px`` and the chart's ``want_bgr``
    there, after a per-channel gain and offset fitted by least squares (module docstring)."""
    flat = cam_px[:, 1] * frame.shape[1] + cam_px[:, 0]
    flat, first = np.unique(flat, return_index=True)
    got = frame.reshape(-1, 3)[flat].astype(np.float64)
    want = want_bgr[first].astype(np.float64)
    fitted = np.empty_like(got)
    for c in range(3):
        A = np.stack([want[:, c], np.ones(len(want))], axis=1)
        (g, o), *_ = np.linalg.lstsq(A, got[:, c], rcond=None)
        fitted[:, c] = (got[:, c] - o) / g
    return float(delta_e2000(bgr8_to_lab(fitted), bgr8_to_lab(want)).mean())


def time_compensation(pipe, comp, content: np.ndarray, frames: int = 30) -> tuple[float, float]:
    """Median ms of the pipeline's remap of ``content`` and of the compensation of the
    frame, alternating in one loop (same load for both)."""
    warper = pipe.warper
    crop = warper.current_warp().crop
    prepared = comp.prepare(content)     # once per content (its table), as the live pipeline does
    out = warper.apply(prepared)
    t_remap, t_comp = [], []
    for _ in range(frames):
        t0 = time.perf_counter()
        warper.apply(prepared, dst=out)
        t1 = time.perf_counter()
        comp.apply(out, crop)
        t2 = time.perf_counter()
        t_remap.append(t1 - t0)
        t_comp.append(t2 - t1)
    return 1000.0 * float(np.median(t_remap)), 1000.0 * float(np.median(t_comp))


def evaluate_photometric(cal, surface, config=None, seed: int = 0, px_per_mm: float = 5.0,
                         clip_pct: float | None = None, uniform_from: int | None = None, refine_frames: int = 6,
                         timing_frames: int = 30, strength: float | None = None,
                         progress=None, keep_images: bool = False) -> dict:
    """Run the measurement (module docstring). Returns the JSON-ready summary; with
    ``keep_images`` also ``images``: the camera frames (grey/chart, before/after)."""
    from app.devices.sync import exposure_locked, projector_lag
    from app.live.pipeline import LivePipeline
    from app.live.safety import SafetyConfig
    from app.photometric.model import DEFAULT_CLIP_PCT, UNIFORM_FROM, learn
    from app.sim import make_rig
    from app.surface.area import detect_projection_area
    from app.surface.refine import DepthRefiner

    t_start = time.perf_counter()
    say = progress or (lambda msg: None)
    rig = make_rig(surface, seed=seed, config=config)
    if tuple(cal.projector.size) != tuple(rig.projector.size):
        raise ValueError(f"the calibration's projector is {cal.projector.size[0]}x{cal.projector.size[1]} px but the "
                         f"virtual rig's is {rig.projector.size[0]}x{rig.projector.size[1]}")
    say("detecting the projection area")
    area = detect_projection_area(rig.camera, rig.projector, cal, refiner=DepthRefiner(mode="default"))
    pipe = LivePipeline(rig.camera, rig.projector, cal, _Image(grey_content), area=area, px_per_mm=px_per_mm,
                        pipelined=False, stall_s=None, show_stall_s=None,
                        safety=SafetyConfig(policy="off", blank_after_s=None))
    lag = projector_lag(rig.camera, rig.projector)
    settle = lag.settle_frames
    gamma_true = float(rig.config.lighting.camera_gamma)     # the referee's truth
    out: dict = {}
    with exposure_locked(rig.camera):
        say("refining depth")
        for _ in range(refine_frames):
            pipe.step()
        warper = pipe.warper
        say("learning the photometric model")
        model = learn(rig.camera, rig.projector, cal, area, warper.coarse_plane, warper.us, warper.vs)
        full = warper.full_map()
        # the correction area on the model grid (content inside the area), for the targets
        mh, mw = model.shape
        small = cv2.resize(full, (mw, mh), interpolation=cv2.INTER_NEAREST)
        gw, gh = pipe.grid.size_px
        area_mask = (small[..., 0] >= 0) & (small[..., 0] <= gw - 1) & (small[..., 1] >= 0) & (small[..., 1] <= gh - 1)
        comp = model.compensator(area_mask, DEFAULT_CLIP_PCT if clip_pct is None else clip_pct,
                                 UNIFORM_FROM if uniform_from is None else uniform_from, strength)
        pipe.compensator = comp

        def capture(content_fn, on: bool) -> np.ndarray:
            pipe.photometric = on
            pipe.set_content(_Image(content_fn))
            pipe.step()
            for _ in range(settle):
                rig.camera.read()
            acc = rig.camera.read().color.astype(np.float32)
            for _ in range(AVERAGE_FRAMES - 1):     # a viewer sees the frames' mean, not their noise
                acc += rig.camera.read().color
            return np.clip(acc / AVERAGE_FRAMES + 0.5, 0, 255).astype(np.uint8)

        say("showing the grey and the chart, without and with compensation")
        frames = {(name, on): capture(fn, on) for name, fn in (("grey", grey_content),
                                                               ("chart", lambda g: chart_layout(g)[0]))
                  for on in (False, True)}
        # the referee's mapping, from the warp of the frames shown (the surface held still)
        full = warper.full_map()
        cpx, cam = camera_content_px(rig, full)
        H, W = frames[("grey", False)].shape[:2]
        ok = _sample_camera(cam, (H, W))
        cpx, cam = cpx[ok], cam[ok]
        sx, sy = pipe.grid.scale
        e = EDGE_MM * sx
        ix, iy = np.round(cpx[:, 0]).astype(np.int64), np.round(cpx[:, 1]).astype(np.int64)
        in_area = (cpx[:, 0] >= e) & (cpx[:, 0] <= gw - 1 - e) & (cpx[:, 1] >= e) & (cpx[:, 1] <= gh - 1 - e)
        chart_img, chart_idx = chart_layout(pipe.grid)
        ixc, iyc = np.clip(ix, 0, gw - 1), np.clip(iy, 0, gh - 1)
        in_patch = in_area & (chart_idx[iyc, ixc] >= 0)
        want = chart_img[iyc, ixc][in_patch]
        for tag, on in (("before", False), ("after", True)):
            out[f"cov_{tag}"] = round(coefficient_of_variation(frames[("grey", on)], cam[in_area], gamma_true), 4)
        for tag, on in (("before", False), ("after", True)):
            out[f"delta_e_{tag}"] = round(chart_delta_e(frames[("chart", on)], cam[in_patch], want), 3)
        say("timing the compensation")
        remap_ms, extra_ms = time_compensation(pipe, comp, chart_img, timing_frames)
    out.update({
        "clipped_pct": round(comp.clipped_pct, 2),
        "extra_ms": round(extra_ms, 3),
        "remap_ms": round(remap_ms, 3),
        "surface": rig.surface.name,
        "seed": int(seed),
        "resolution_scale": float(rig.config.projector.size[0] / 1920.0),
        "projector_px": list(rig.config.projector.size),
        "correction_area_mm": [float(v) for v in area.size_mm],
        "camera_pixels": {"grey": int(len(np.unique(cam[in_area][:, 1] * W + cam[in_area][:, 0]))),
                          "chart": int(len(np.unique(cam[in_patch][:, 1] * W + cam[in_patch][:, 0])))},
        "model": {**model.report, **comp.report()},
        "cov_definition": "std / mean of the camera's linear light (mean of its channels) over the correction area",
        "delta_e_definition": "mean CIEDE2000 over the chart's patches after a per-channel gain and offset fit",
        "elapsed_s": round(time.perf_counter() - t_start, 2),
    })
    if keep_images:
        # the camera's view of the correction area's bounding box, for figures
        x0, y0 = cam[in_area].min(axis=0)
        x1, y1 = cam[in_area].max(axis=0) + 1
        out["images"] = {f"{n}_{'after' if on else 'before'}": f[y0:y1, x0:x1] for (n, on), f in frames.items()}
    return out


def summary_lines(s: dict) -> list[str]:
    """The readable summary of :func:`evaluate_photometric`."""
    m = s["model"]
    return [
        f"surface            {s['surface']} (resolution x{s['resolution_scale']:g})",
        f"grey uniformity    cov {s['cov_before']:.3f} -> {s['cov_after']:.3f}  (std/mean, linear light)",
        f"chart colour error mean dE2000 {s['delta_e_before']:.2f} -> {s['delta_e_after']:.2f}",
        f"clipped            {s['clipped_pct']:.2f} % of the correction area ({m['clip_rule']}, "
        f"{m['clip_pct_allowed']:g} % allowed)",
        f"extra time         {s['extra_ms']:.2f} ms per frame (the remap: {s['remap_ms']:.2f} ms)",
        f"model              camera gamma {m['camera_gamma']:.2f} (taken), {m['valid_pct']:.1f} % of pixels usable, "
        f"learned in {m.get('learn_s', 0):.1f} s",
    ]
