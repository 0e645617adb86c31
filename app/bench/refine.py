"""Depth refinement measured side by side (``omnisurface bench-refine``).

For each virtual-rig surface, a sequence of noisy depth frames of the static
scene (``rig.render_depth()``) goes through each method (the paper's mode, our
default at full and decimated resolution, librealsense's filter chain), and the
output is compared with the rig's ground truth (``rig.truth.depth_mm()``):
RMSE over the pixels that were valid in the input and over the holes that were
filled (invalid in the input, seen by the truth), for the first frame and the
last frame of the sequence (after the temporal filters settle), and the median
milliseconds per frame. The real D435 frames in ``../shared/data/
depth-d435-cleargrasp`` (raw frame in, the 8-frame averaged opaque frame as
reference) get the same figures for their first (only) frame.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np


def methods(size: tuple[int, int], K: np.ndarray | None, with_librealsense: bool = True) -> dict:
    """name -> factory of a fresh refiner (an object with refine() and reset())."""
    from app.surface.refine import DepthRefiner

    out = {
        "paper": lambda: DepthRefiner("paper"),
        "default": lambda: DepthRefiner("default"),
        "default_full": lambda: DepthRefiner("default", decimate=1),
        "default_no_edges": lambda: DepthRefiner("default", edge_mm=None),
    }
    if with_librealsense:
        from app.devices.realsense.filters import LibrealsenseChain

        out["librealsense"] = lambda: LibrealsenseChain(size, K)
    return out


def _rmse(d: np.ndarray, m: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(d[m].astype(np.float64) ** 2))) if m.any() else None


def score(out: np.ndarray, inp: np.ndarray, ref: np.ndarray, ref_valid: np.ndarray,
          region: np.ndarray | None = None) -> dict:
    """RMSE (mm) of ``out`` against ``ref`` over input-valid pixels and over filled holes."""
    inv = ~(np.isfinite(inp) & (inp > 0))
    m = ref_valid & np.isfinite(ref) & (ref > 0)
    if region is not None:
        m &= region
    d = out.astype(np.float64) - ref
    filled = np.isfinite(out) & (out > 0)
    # holes a method leaves empty (librealsense's hole filler cannot fill some at the
    # frame's left/top border) are counted, not scored as 0 mm depth
    return {"rmse_valid_mm": _rmse(d, m & ~inv & filled), "rmse_holes_mm": _rmse(d, m & inv & filled),
            "n_valid": int((m & ~inv).sum()), "n_holes": int((m & inv).sum()),
            "n_unfilled": int((m & ~filled).sum())}


def rig_frames(surface: str, n: int, scale: float = 1.0, seed: int = 0, holes: float = 0.02):
    """(frames (n, h, w) float32 mm, truth mm, truth-valid mask, K) from the virtual rig."""
    from app.sim import DepthNoise, make_rig

    rig = make_rig(surface, scale, seed, depth_noise=DepthNoise(holes=holes))
    cfg = rig.config
    unit = np.float32(cfg.depth_unit_mm)
    frames = np.stack([rig.render_depth().astype(np.float32) * unit for _ in range(n)])
    truth = rig.truth.depth_mm()
    return frames, truth, truth > 0, np.asarray(cfg.depth.K, float)


def run_sequence(make, frames: np.ndarray, ref: np.ndarray, ref_valid: np.ndarray,
                 region: np.ndarray | None = None) -> dict:
    r = make()
    times, outs = [], []
    try:
        for f in frames:
            t = time.perf_counter()
            o = r.refine(f)
            times.append(time.perf_counter() - t)
            outs.append(o)
    finally:
        if hasattr(r, "close"):
            r.close()
    first = score(outs[0], frames[0], ref, ref_valid, region)
    last = score(outs[-1], frames[-1], ref, ref_valid, region)
    res = {"ms": float(np.median(times) * 1e3), "first": first, "last": last}
    return res


def bench_rig(surfaces=None, n: int = 10, scale: float = 1.0, seed: int = 0, holes: float = 0.02,
              with_librealsense: bool = True, only: list[str] | None = None) -> dict:
    """Every method on the virtual rig's ``surfaces`` (default: every built-in one)."""
    from app.sim import BUILTIN_NAMES

    res = {}
    for s in BUILTIN_NAMES if surfaces is None else surfaces:
        frames, truth, tv, K = rig_frames(s, n, scale, seed, holes)
        h, w = truth.shape
        ms = methods((w, h), K, with_librealsense)
        res[s] = {name: run_sequence(mk, frames, truth, tv) for name, mk in ms.items()
                  if only is None or name in only}
        res[s]["input"] = score(np.where(frames[-1] > 0, frames[-1], 0), frames[-1], truth, tv)
    return res


def remap_floor_ms(reps: int = 30) -> float:
    """Median ms of one cv2.remap of a 1920x1080 BGR frame with fixed-point maps (the
    floor every pre-warp pays; the live budget for refine + warp is about this)."""
    import cv2

    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (1080, 1920, 3), dtype=np.uint8)
    yy, xx = np.mgrid[0:1080, 0:1920].astype(np.float32)
    m1, m2 = cv2.convertMaps(xx + 0.3 * np.sin(yy / 50), yy + 0.3 * np.cos(xx / 70), cv2.CV_16SC2)
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        cv2.remap(img, m1, m2, cv2.INTER_LINEAR)
        ts.append(time.perf_counter() - t)
    return float(np.median(ts) * 1e3)


def time_refine(make, frames: np.ndarray, reps: int = 40) -> float:
    """Median ms per frame of one refiner over ``reps`` frames (cycling the sequence)."""
    r = make()
    ts = []
    try:
        for i in range(reps):
            f = frames[i % len(frames)]
            t = time.perf_counter()
            r.refine(f)
            ts.append(time.perf_counter() - t)
    finally:
        if hasattr(r, "close"):
            r.close()
    return float(np.median(ts) * 1e3)


CLEARGRASP = "depth-d435-cleargrasp"


def default_cleargrasp_dir() -> Path:
    """``../shared/data/depth-d435-cleargrasp`` beside the repository (it need not exist)."""
    return Path(__file__).resolve().parents[2].parent / "shared" / "data" / CLEARGRASP


def load_cleargrasp(data_dir: Path, frame: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(raw mm, opaque reference mm, transparent-object mask, K) of one ClearGrasp frame."""
    import cv2

    d = Path(data_dir)
    raw_p = d / "derived_png_mm" / f"{frame}-transparent-depth-img_mm.png"
    ref_p = d / "derived_png_mm" / f"{frame}-opaque-depth-img_mm.png"
    raw = cv2.imread(str(raw_p), cv2.IMREAD_UNCHANGED)
    ref = cv2.imread(str(ref_p), cv2.IMREAD_UNCHANGED)
    mask = cv2.imread(str(d / f"{frame}-mask.png"), cv2.IMREAD_GRAYSCALE)
    if raw is None or ref is None or mask is None:
        raise FileNotFoundError(f"ClearGrasp frame {frame} not found under {d}")
    K = np.array([[921.0, 0, 642.0], [0, 921.0, 359.0], [0, 0, 1]])   # camera_intrinsics.yaml
    return raw.astype(np.float32), ref.astype(np.float32), mask > 127, K


def bench_cleargrasp(data_dir: Path, frames=("000000080", "000000123"), reps: int = 5,
                     with_librealsense: bool = True, only: list[str] | None = None) -> dict:
    res = {}
    for fr in frames:
        raw, ref, mask, K = load_cleargrasp(data_dir, fr)
        h, w = raw.shape
        ms = methods((w, h), K, with_librealsense)
        rv = ref > 0
        out = {}
        for name, mk in ms.items():
            if only is not None and name not in only:
                continue
            # each rep is a fresh refiner on the one raw frame: first-frame figures
            times, o = [], None
            for _ in range(reps):
                r = mk()
                t = time.perf_counter()
                o = r.refine(raw)
                times.append(time.perf_counter() - t)
                if hasattr(r, "close"):
                    r.close()
            out[name] = {"ms": float(np.median(times) * 1e3),
                         "opaque": score(o, raw, ref, rv, ~mask),
                         "transparent": score(o, raw, ref, rv, mask)}
        out["input"] = {"opaque": score(raw, raw, ref, rv, ~mask)}
        res[fr] = out
    return res


def _fmt(v) -> str:
    return "   -  " if v is None else f"{v:6.2f}"


def print_table(rig: dict, cg: dict | None, file=sys.stdout) -> None:
    print("virtual rig (848x480 unless scaled): RMSE mm vs ground truth, first / last frame of the sequence",
          file=file)
    print(f"{'surface':8s} {'method':18s} {'valid 1st':>9s} {'holes 1st':>9s} {'valid last':>10s} "
          f"{'holes last':>10s} {'ms/frame':>8s}", file=file)
    for s, r in rig.items():
        for name, m in r.items():
            if name == "input":
                continue
            f, l = m["first"], m["last"]
            print(f"{s:8s} {name:18s} {_fmt(f['rmse_valid_mm']):>9s} {_fmt(f['rmse_holes_mm']):>9s} "
                  f"{_fmt(l['rmse_valid_mm']):>10s} {_fmt(l['rmse_holes_mm']):>10s} {m['ms']:8.2f}", file=file)
        print(f"{s:8s} {'(raw input)':18s} {_fmt(r['input']['rmse_valid_mm']):>9s}", file=file)
    if cg:
        print("\nreal D435 (ClearGrasp, 1280x720): RMSE mm vs the 8-frame-averaged opaque frame", file=file)
        print(f"{'frame':10s} {'method':18s} {'valid':>7s} {'holes':>7s} {'transp.':>7s} {'ms/frame':>8s}",
              file=file)
        for fr, r in cg.items():
            for name, m in r.items():
                if name == "input":
                    continue
                o, t = m["opaque"], m["transparent"]
                all_t = t["rmse_valid_mm"], t["rmse_holes_mm"]
                # transparent objects: every pixel of the mask (valid and holes together)
                n1, n2 = t["n_valid"], t["n_holes"]
                tr = None
                if n1 + n2:
                    tr = float(np.sqrt(((all_t[0] or 0) ** 2 * n1 + (all_t[1] or 0) ** 2 * n2) / (n1 + n2)))
                print(f"{fr:10s} {name:18s} {_fmt(o['rmse_valid_mm']):>7s} {_fmt(o['rmse_holes_mm']):>7s} "
                      f"{_fmt(tr):>7s} {m['ms']:8.2f}", file=file)
            print(f"{fr:10s} {'(raw input)':18s} {_fmt(r['input']['opaque']['rmse_valid_mm']):>7s}", file=file)
