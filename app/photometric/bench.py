"""Time the live compensation of one projector frame against one remap of it:
``python -m app.photometric.bench [--frames N] [--width W --height H]``.

A model of a textured surface (smooth room light and projector falloff, a grain of
reflectance) at half the projector's resolution, its :class:`Compensator`, and a
content image the size the live pipeline makes for a 344 x 215 mm area (5 px/mm).
Per loop, alternating so both see the same load: one ``cv2.remap`` of the whole frame
with fixed-point maps (the floor ``omnisurface bench`` divides by) and one
:meth:`Compensator.apply` over the part of the frame that can show content (the warp's
crop: 84 % of the frame's width at the default placement). Prints the medians (ms).
"""

from __future__ import annotations

import argparse
import json
import time

import cv2
import numpy as np

from app.photometric.model import PhotometricModel


def synthetic_model(size: tuple[int, int], seed: int = 0) -> PhotometricModel:
    pw, ph = size
    w, h = pw // 2, ph // 2
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:h, 0:w]
    fall = 1.0 - 0.25 * (((u - w / 2) / w) ** 2 + ((v - h / 2) / h) ** 2) * 4
    grain = 0.6 + 0.15 * np.sin(u / 3.0 + 2 * np.sin(v / 17.0)) + 0.05 * rng.standard_normal((h, w))
    alb = np.clip(grain, 0.2, 0.95)[..., None] * np.array([0.45, 0.7, 1.0])
    amb = 0.15 * (1.0 + 0.2 * u / w)[..., None]
    a = (alb * amb).astype(np.float32)
    k = (alb * 0.6 * fall[..., None]).astype(np.float32)
    L = np.arange(256) / 255.0
    resp = np.stack([L ** 2.2] * 3)
    return PhotometricModel((pw, ph), 2.2, resp, a, k, np.ones((h, w), bool))


def bench(frames: int = 200, size: tuple[int, int] = (1920, 1080)) -> dict:
    pw, ph = size
    comp = synthetic_model(size).compensator()
    cw, ch = int(round(344 * 5)), int(round(215 * 5))
    rng = np.random.default_rng(1)
    content = rng.integers(0, 256, (ch, cw, 3), dtype=np.uint8)
    mx, my = np.meshgrid(np.linspace(0, cw - 1, pw, dtype=np.float32), np.linspace(0, ch - 1, ph, dtype=np.float32))
    m1, m2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
    out = np.empty((ph, pw, 3), np.uint8)
    prepared = comp.prepare(content)
    x0, x1 = int(0.08 * pw), int(0.92 * pw)
    crop = (x0, x1, 0, ph)
    t_remap, t_comp = [], []
    for _ in range(frames):
        t0 = time.perf_counter()
        cv2.remap(prepared, m1, m2, cv2.INTER_LINEAR, dst=out)
        t1 = time.perf_counter()
        comp.apply(out, crop)
        t2 = time.perf_counter()
        t_remap.append(t1 - t0)
        t_comp.append(t2 - t1)
    r, c = 1000 * float(np.median(t_remap)), 1000 * float(np.median(t_comp))
    return {"frames": frames, "projector_px": [pw, ph], "crop_px": [x1 - x0, ph], "remap_ms": round(r, 3),
            "extra_ms": round(c, 3), "extra_over_remap": round(c / r, 3), "cv2_threads": cv2.getNumThreads()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m app.photometric.bench", description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=200)
    p.add_argument("--width", type=int, default=1920)
    p.add_argument("--height", type=int, default=1080)
    a = p.parse_args(argv)
    print(json.dumps(bench(max(1, a.frames), (a.width, a.height))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
