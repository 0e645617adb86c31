"""Projector light in the depth: what the virtual rig shows for each strategy.

The rig models the projector's light washing out the D435's IR pattern (more
noise and dropouts where the projected content is bright; DepthNoise.projector_*).
This prints, over the projected workspace (depth pixels the projector lights), the
coverage and error against the rig's true depth for:

  dark       projector black: the depth without projector light (reference)
  raw        bright content shown, every frame's depth used as it is
  temporal   raw frames through a per-pixel temporal median over a window, a pixel
             kept where at least half the window had a value (confidence >= 0.5)
  hold       the surface captured over a dark moment (the window, projector black) and
             held while the content is steady; re-captured only on a real change.
             Shows how often the polluted live depth would falsely signal a change
  interleave the projector shows black every k-th frame (synchronised), depth taken
             from those frames only, through the same temporal median

Run: .venv/bin/python tools/projector_light_figures.py [--scale 0.5] [--frames 24] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.sim import make_rig  # noqa: E402


def content(size, variant: int) -> np.ndarray:
    """Bright projected content: a white page with dark blocks (like a UI or a document)."""
    w, h = size
    img = np.full((h, w), 235, np.uint8)
    rng = np.random.default_rng(100 + variant)
    for _ in range(12):
        x0, y0 = int(rng.integers(0, w - w // 6)), int(rng.integers(0, h - h // 6))
        img[y0:y0 + int(rng.integers(h // 20, h // 6)), x0:x0 + int(rng.integers(w // 20, w // 5))] = 20
    return img


def temporal_median(frames: list[np.ndarray], min_conf: float = 0.5) -> np.ndarray:
    st = np.stack(frames).astype(np.float32)
    st[st == 0] = np.nan
    conf = np.isfinite(st).mean(axis=0)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(st, axis=0)
    return np.where((conf >= min_conf) & np.isfinite(med), med, 0.0)


def stats(depth_mm: np.ndarray, truth: np.ndarray, roi: np.ndarray) -> dict:
    v = (depth_mm > 0) & roi
    err = depth_mm[v] - truth[v]
    return {"coverage": float(v.sum() / roi.sum()), "rms_mm": float(np.sqrt(np.mean(err ** 2))),
            "p95_mm": float(np.percentile(np.abs(err), 95))}


def run(scale: float = 0.5, frames: int = 24, seed: int = 3, window: int = 8, k: int = 4) -> dict:
    rig = make_rig("wavy", scale, seed)
    unit = rig.config.depth_unit_mm
    truth = rig.truth.depth_mm()
    roi = rig.truth.depth_valid() & rig.truth.projector_lit_depth()
    size = rig.projector.size
    black = np.zeros((size[1], size[0]), np.uint8)
    bright = content(size, 0)

    def frame(img):
        rig.projector.show(img)
        return rig.read_depth().astype(np.float32) * np.float32(unit)   # depth only: no colour frame

    dark = [frame(black) for _ in range(frames)]
    raw = [frame(bright) for _ in range(frames)]
    sigma = rig.config.depth_noise
    out = {"rig": {"scale": scale, "frames": frames, "seed": seed, "roi_pixels": int(roi.sum()),
                   "bright_fraction_of_content": float((bright > 128).mean()),
                   "projector_threshold": sigma.projector_threshold,
                   "projector_noise_gain": sigma.projector_noise_gain, "projector_dropout": sigma.projector_dropout}}
    per = lambda fs: {k_: float(np.mean([stats(f, truth, roi)[k_] for f in fs])) for k_ in ("coverage", "rms_mm", "p95_mm")}
    out["dark"] = per(dark) | {"update_hz": rig.config.fps, "projector_duty": 0.0}
    out["raw"] = per(raw) | {"update_hz": rig.config.fps, "projector_duty": 1.0}
    temporal = [temporal_median(raw[i - window:i]) for i in range(window, frames + 1)]
    out["temporal"] = per(temporal) | {"update_hz": rig.config.fps, "projector_duty": 1.0, "window": window}
    held = temporal_median(dark[:window])
    # change detection on the live (polluted) depth against the held surface: a pixel
    # "changed" when it differs by more than 3 sigma of the dark depth noise, a frame
    # signals a change when more than 5 % of the workspace did
    z = np.where(truth > 0, truth, 1.0)
    sig = z * z * sigma.subpixel / (rig.config.depth.K[0, 0] * rig.config.baseline_mm)
    def changed_fraction(f):
        v = (f > 0) & (held > 0) & roi
        return float((np.abs(f - held)[v] > 3 * sig[v]).mean())
    fr_dark = [changed_fraction(f) for f in dark[window:]]
    fr_raw = [changed_fraction(f) for f in raw]
    # the same test on the temporal median of the last `window` live frames
    fr_med = [changed_fraction(f) for f in temporal]
    out["hold"] = stats(held, truth, roi) | {
        "update_hz": 0.0, "projector_duty": 1.0,
        "changed_pixels_live_dark": float(np.mean(fr_dark)), "changed_pixels_live_bright": float(np.mean(fr_raw)),
        "false_change_frames_bright": float(np.mean([f > 0.05 for f in fr_raw])),
        "changed_pixels_median_bright": float(np.mean(fr_med)),
        "false_change_frames_median_bright": float(np.mean([f > 0.05 for f in fr_med]))}
    # a real change: a board put on the workspace; frames until the median test signals it
    from app.sim.geometry import make_T, rot_xyz_deg

    rig.place_board("chess:9x6:25", make_T(rot_xyz_deg(180 + 25, 10, 5), [-60.0, 30.0, 80.0]))
    live = raw[-window:]
    latency = None
    for i in range(2 * window):
        live = live[1:] + [frame(bright)]
        if changed_fraction(temporal_median(live)) > 0.05:
            latency = i + 1
            break
    out["hold"]["real_change_detected_after_frames"] = latency
    rig.set_board(None)
    inter_frames = []
    for i in range(frames * k // 2):
        d = frame(black if i % k == 0 else bright)
        if i % k == 0:
            inter_frames.append(d)
    inter = [temporal_median(inter_frames[i - window // 2:i]) for i in range(window // 2, len(inter_frames) + 1)]
    out["interleave"] = per(inter) | {"update_hz": rig.config.fps / k, "projector_duty": 1.0 - 1.0 / k,
                                      "every_kth_blank": k, "window": window // 2}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scale", type=float, default=0.5)
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    res = run(a.scale, a.frames, a.seed)
    if a.json:
        print(json.dumps(res, indent=1))
        return 0
    r = res["rig"]
    print(f"virtual rig, wavy surface, scale {r['scale']}, {r['frames']} frames, seed {r['seed']}; workspace "
          f"{r['roi_pixels']} depth px; content {100 * r['bright_fraction_of_content']:.0f} % bright")
    print(f"{'strategy':11s} {'coverage':>9s} {'rms mm':>7s} {'p95 mm':>7s} {'update Hz':>9s} {'content on':>10s}")
    for name in ("dark", "raw", "temporal", "hold", "interleave"):
        s = res[name]
        print(f"{name:11s} {100 * s['coverage']:8.1f}% {s['rms_mm']:7.2f} {s['p95_mm']:7.2f} {s['update_hz']:9.1f} "
              f"{100 * s['projector_duty']:9.0f}%")
    h = res["hold"]
    print(f"hold: live frames differing from the held surface by > 3 sigma: {100 * h['changed_pixels_live_dark']:.1f} % "
          f"of the workspace (dark), {100 * h['changed_pixels_live_bright']:.1f} % (bright content); frames that would "
          f"falsely signal a change (> 5 %): {100 * h['false_change_frames_bright']:.0f} %; on the {res['temporal']['window']}-frame "
          f"temporal median instead: {100 * h['changed_pixels_median_bright']:.1f} % of the workspace, false changes in "
          f"{100 * h['false_change_frames_median_bright']:.0f} % of frames; a board put on the workspace is signalled after "
          f"{h['real_change_detected_after_frames']} frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
