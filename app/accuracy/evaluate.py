"""Accuracy evaluation on the virtual rig (the paper's section 4.5, automated).

Pipeline (:func:`evaluate`):

1. a virtual rig on the TRUE surface; the area step (:mod:`app.surface.area`) runs
   with the calibration UNDER TEST (e.g. one estimated by ``omnisurface sim
   calibrate``), so the plane frame and the correction area are what the app would
   find with it;
2. ``n`` target points drawn uniformly (seeded) in the correction area, at least
   ``4 x`` the dot radius from each other and ``2 x`` from its edge (so every dot
   is a separate blob);
3. each target is a dot (anti-aliased disc) in the content; the content is
   pre-warped with the calibration under test from refined depth frames and shown
   on the rig's projector;
4. each dot's landing point: the intensity centroid of its blob in the pre-warped
   projector image, cast by the rig's own ray caster onto the TRUE surface
   (``rig.truth.projector_points``), expressed in the plane frame.

Which plane frame: the estimated one, ``T_color_plane``, is defined from camera
measurements, so it is placed in the rig's world through the TRUE colour-camera
pose, ``T_world_plane = T_world_color @ T_color_plane``. Errors are measured in
that plane, orthographically (x, y; the normal component is dropped), as the
paper does in its Fig. 7. With a perspective viewing model (``view``) the landing
point is instead taken where the eye sees it on the plane (the line from the eye
through it meets z = 0), which is what that model promises.

Error percentage: the paper gives 0.40 % for a 3.13 mm mean / 3.34 mm RMSE error but
does not say relative to what (its figures imply a reference of about 800 mm). We
define ``error_pct = 100 * rmse_mm / diagonal_mm``, the RMSE relative to the
correction area's diagonal (472 mm for the paper's 400 x 250 mm area), and also
report ``error_pct_of_distance`` relative to the mean distance from the projector to
the landing points.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import cv2
import numpy as np

from app.warp import ContentGrid, make_warper, pick_step
from app.warp.geometry import invert_T, transform

DOT_RADIUS_MM = 3.0


@dataclass
class EvalResult:
    summary: dict
    targets_mm: np.ndarray     # (n, 2) plane frame
    landed_mm: np.ndarray      # (n, 2) plane frame, NaN where a dot was not found
    size_mm: tuple[float, float]
    warped: np.ndarray | None = None
    color_view: np.ndarray | None = None


def draw_targets(n: int, size_mm: tuple[float, float], seed: int = 0, radius_mm: float = DOT_RADIUS_MM,
                 max_tries: int = 100000) -> np.ndarray:
    """``n`` points uniform in ``[2r, W - 2r] x [2r, H - 2r]`` at least ``4r`` apart (seeded
    rejection sampling). Raises if they do not fit."""
    rng = np.random.default_rng(seed)
    W, H = size_mm
    m = 2 * radius_mm
    pts: list[np.ndarray] = []
    tries = 0
    while len(pts) < n:
        tries += 1
        if tries > max_tries:
            raise ValueError(f"cannot place {n} separate dots of radius {radius_mm} mm in {W:.0f} x {H:.0f} mm")
        p = np.array([rng.uniform(m, W - m), rng.uniform(m, H - m)])
        if all(np.hypot(*(p - q)) >= 4 * radius_mm for q in pts):
            pts.append(p)
    return np.array(pts).reshape(-1, 2)


def dots_content(grid: ContentGrid, targets_mm: np.ndarray, radius_mm: float = DOT_RADIUS_MM) -> np.ndarray:
    """(h, w) uint8 content: white anti-aliased discs (exact area coverage, 4x4 supersampled edge)."""
    w, h = grid.size_px
    ss = 4
    img = np.zeros((h * ss, w * ss), np.uint8)
    sx, sy = grid.scale
    for p in grid.plane_to_px(np.asarray(targets_mm)):
        # centre in supersampled px (pixel centres: (x + 0.5) * ss - 0.5)
        c = ((p[0] + 0.5) * ss - 0.5, (p[1] + 0.5) * ss - 0.5)
        shift = 4
        cv2.ellipse(img, (int(round(c[0] * 16)), int(round(c[1] * 16))),
                    (int(round(radius_mm * sx * ss * 16)), int(round(radius_mm * sy * ss * 16))), 0, 0, 360, 255,
                    thickness=-1, lineType=cv2.LINE_8, shift=shift)
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


def blob_centroids(warped: np.ndarray, full_map: np.ndarray, grid: ContentGrid, targets_mm: np.ndarray,
                   radius_mm: float = DOT_RADIUS_MM) -> np.ndarray:
    """Intensity centroid (u, v) in the projector image of each target's blob (NaN if none).

    Blobs are matched to targets by the content coordinate at their centroid."""
    img = warped if warped.ndim == 2 else cv2.cvtColor(warped, cv2.COLOR_BGR2GRAY)
    n_lab, labels, stats, _ = cv2.connectedComponentsWithStats((img > 0).astype(np.uint8), connectivity=8)
    out = np.full((len(targets_mm), 2), np.nan)
    tpx = grid.plane_to_px(np.asarray(targets_mm))
    sx, _ = grid.scale
    best = np.full(len(targets_mm), np.inf)
    f = img.astype(np.float64)
    for k in range(1, n_lab):
        x, y, w, h, area = stats[k]
        sl = (slice(y, y + h), slice(x, x + w))
        m = labels[sl] == k
        wgt = f[sl] * m
        s = wgt.sum()
        if s <= 0:
            continue
        vv, uu = np.mgrid[y:y + h, x:x + w]
        cu, cv = (wgt * uu).sum() / s, (wgt * vv).sum() / s
        # content coordinate at the blob centre (bilinear in the full map)
        c = full_map[int(round(cv)), int(round(cu))].astype(np.float64)
        d = np.hypot(*(tpx - c).T)
        j = int(np.argmin(d))
        if d[j] < 2 * radius_mm * sx and d[j] < best[j]:
            best[j] = d[j]
            out[j] = (cu, cv)
    return out


def error_summary(targets_mm: np.ndarray, landed_mm: np.ndarray, size_mm: tuple[float, float],
                  distance_mm: np.ndarray | None = None) -> dict:
    """RMSE / mean / max / median of the distances between targets and landed points
    (NaN = not found, left out), ``n`` found of ``n_requested``, ``error_pct`` (of the
    area's diagonal) and, given the projector-to-landing distances, ``error_pct_of_distance``."""
    err = np.linalg.norm(np.asarray(landed_mm) - np.asarray(targets_mm), axis=1)
    ok = np.isfinite(err)
    n_ok = int(ok.sum())
    diag = math.hypot(*size_mm)
    if n_ok:
        e = err[ok]
        rmse = float(np.sqrt(np.mean(e * e)))
        dist = None if distance_mm is None else float(np.nanmean(distance_mm))
        out = {"rmse_mm": rmse, "mean_mm": float(e.mean()), "max_mm": float(e.max()),
               "median_mm": float(np.median(e)), "error_pct": 100.0 * rmse / diag,
               "error_pct_of_distance": None if dist is None else 100.0 * rmse / dist}
    else:
        out = {"rmse_mm": None, "mean_mm": None, "max_mm": None, "median_mm": None, "error_pct": None,
               "error_pct_of_distance": None}
    out.update(n=n_ok, n_requested=int(len(err)), n_missed=int(len(err) - n_ok))
    return out


def evaluate(cal, surface, method: str = "geometric", points: int = 40, seed: int = 0, config=None,
             refine_frames: int = 8, aspect: float | None = None, view=None, px_per_mm: float = 5.0,
             refine_mode: str = "default", capture_view: bool = False, progress=None, area=None,
             predict: bool = True) -> EvalResult:
    """Run the evaluation (see the module docstring).

    Args:
        cal: the calibration under test (:class:`calibration.calfile.Calibration`).
        surface: a :class:`app.sim.Surface` or a built-in name.
        config: the rig's :class:`app.sim.RigConfig` (default: full resolution, ``seed``).
        area: a projection area already detected on this rig with ``cal`` (default: the
            area step runs here).
        predict: add the predicted landing error (:mod:`app.accuracy.uncertainty`):
            ``predicted_rmse_mm``, ``within_95_fraction`` and per target ``targets``
            (``target_mm``, ``landed_mm``, ``error_mm``, ``predicted_sigma_mm``).
    """
    from app.sim import make_rig
    from app.surface.area import DEFAULT_ASPECT, detect_projection_area
    from app.surface.refine import DepthRefiner

    if cal.projector is None:
        raise ValueError("a camera-only calibration (no projector) cannot be evaluated: the pre-warp needs the "
                         "projector's calibration")
    t0 = time.perf_counter()
    say = progress or (lambda msg: None)
    rig = make_rig(surface, seed=seed, config=config)
    cfg = rig.config
    if tuple(cal.projector.size) != tuple(rig.projector.size):
        raise ValueError(f"the calibration's projector is {cal.projector.size[0]}x{cal.projector.size[1]} px but the "
                         f"virtual rig's is {rig.projector.size[0]}x{rig.projector.size[1]}")
    if cal.depth is None or tuple(cal.depth.size) != tuple(rig.camera.depth_model.size):
        raise ValueError("the calibration's depth model does not match the virtual rig's depth stream")
    refiner = DepthRefiner(mode=refine_mode)
    if area is None:
        say("detecting the projection area")
        area = detect_projection_area(rig.camera, rig.projector, cal, refiner=refiner,
                                      aspect=aspect or DEFAULT_ASPECT)
    grid = ContentGrid.for_area(area.size_mm, px_per_mm)
    targets = draw_targets(points, area.size_mm, seed=seed)
    content = dots_content(grid, targets)
    warper = make_warper(cal, area, grid, method=method, view=view, step=pick_step(cal.projector.size, 24))
    say("refining depth and pre-warping")
    refiner.reset()
    surface_mm = None
    for _ in range(refine_frames):
        surface_mm = refiner.refine(cal.depth_mm(rig.camera.read()))
    warper.update(surface_mm)
    warped = warper.apply(content)
    rig.projector.show(warped)
    color_view = rig.camera.read().color if capture_view else None
    uv = blob_centroids(warped, warper.full_map(), grid, targets)
    found = np.all(np.isfinite(uv), axis=1)
    landed = np.full_like(targets, np.nan)
    T_world_plane = rig.config.T_world_color @ area.T_color_plane
    dist = np.full(len(targets), np.nan)
    if found.any():
        Pw = rig.truth.projector_points(uv[found, 0], uv[found, 1])
        Pp = transform(invert_T(T_world_plane), Pw)
        # where the viewer sees the landing point on the plane: straight down the normal
        # (orthographic, the paper's measure) or along the line from the eye
        landed[found] = Pp[:, :2] if view is None else view.to_plane(Pp)
        dist[found] = np.linalg.norm(Pw - rig.config.T_world_proj[:3, 3], axis=1)
    W, H = area.size_mm
    pred = _predict(cal, area, targets, surface_mm) if predict else None
    summary = {
        **error_summary(targets, landed, area.size_mm, dist),
        **(_prediction_summary(targets, landed, pred) if predict else {}),
        "method": method,
        "view": "orthographic" if view is None else {"perspective_eye_mm": list(view.eye_mm)},
        "surface": rig.surface.name,
        "seed": int(seed),
        "correction_area_mm": [W, H],
        "error_pct_definition": "100 * rmse_mm / diagonal of the correction area",
        "cross_check_max_mm": area.report.get("cross_check_max_mm"),
        "plane_fit_rms_mm": area.report["plane_fit"]["rms_mm"],
        "resolution_scale": float(cfg.projector.size[0] / 1920.0),
        "calibration_device": dict(cal.device),
        "elapsed_s": round(time.perf_counter() - t0, 2),
    }
    return EvalResult(summary=summary, targets_mm=targets, landed_mm=landed, size_mm=area.size_mm,
                      warped=warped, color_view=color_view)


def _predict(cal, area, targets: np.ndarray, surface_mm: np.ndarray):
    """The predicted landing errors at the targets, over the surface the warp used (None when
    the calibration cannot give one)."""
    from app.accuracy.uncertainty import UncertaintyPredictor

    try:
        pred = UncertaintyPredictor(cal, area)
    except ValueError:
        return None
    return pred, pred.predict(targets, surface_mm)


def _prediction_summary(targets: np.ndarray, landed: np.ndarray, pred) -> dict:
    """``predicted_rmse_mm``, the share of the found dots within the predicted 95 % bound
    (``K95_2D`` sigma), the prediction's notes and ``targets``: per target ``target_mm``,
    ``landed_mm`` (None when not found), ``error_mm`` and ``predicted_sigma_mm`` (one sigma per
    axis of the 2-D error; see :class:`app.accuracy.uncertainty.Prediction`)."""
    from app.accuracy.uncertainty import K95_2D

    err = np.linalg.norm(np.asarray(landed) - np.asarray(targets), axis=1)
    if pred is None:
        sig = np.full(len(targets), np.nan)
        out = {"predicted_rmse_mm": None, "within_95_fraction": None, "prediction_notes": ["no prediction"]}
    else:
        predictor, p = pred
        sig = p.sigma_mm
        ok = np.isfinite(err) & np.isfinite(sig)
        rmse = p.predicted_rmse_mm()
        out = {"predicted_rmse_mm": None if rmse is None else round(rmse, 4),
               "within_95_fraction": round(float(np.mean(err[ok] <= K95_2D * sig[ok])), 4) if ok.any() else None,
               "prediction_notes": list(predictor.notes)}

    def r(v):
        return None if not np.isfinite(v) else round(float(v), 4)

    out["targets"] = [{"target_mm": [r(t[0]), r(t[1])],
                       "landed_mm": None if not np.all(np.isfinite(l)) else [r(l[0]), r(l[1])],
                       "error_mm": r(e), "predicted_sigma_mm": r(s)}
                      for t, l, e, s in zip(targets, landed, err, sig)]
    return out


# --- the paper's Fig. 7 ------------------------------------------------------------------------

def _dashed(img, p, q, color, dash=6, gap=4, thickness=1):
    p = np.asarray(p, float)
    q = np.asarray(q, float)
    L = float(np.hypot(*(q - p)))
    if L < 1e-6:
        return
    d = (q - p) / L
    s = 0.0
    while s < L:
        a = p + d * s
        b = p + d * min(L, s + dash)
        cv2.line(img, (int(round(a[0] * 16)), int(round(a[1] * 16))), (int(round(b[0] * 16)), int(round(b[1] * 16))),
                 color, thickness, cv2.LINE_AA, shift=4)
        s += dash + gap


#: the exaggerations :func:`exaggeration_for` picks from (1, 2, 5 times powers of ten)
EXAGGERATIONS = tuple(k * 10 ** e for e in range(0, 5) for k in (1, 2, 5))


def exaggeration_for(targets_mm: np.ndarray, landed_mm: np.ndarray, size_mm, fraction: float = 0.05) -> float:
    """The error-vector exaggeration of :func:`fig7_plot`: the largest of
    :data:`EXAGGERATIONS` that draws the largest error at most ``fraction`` of the
    area's diagonal long (1 when errors are that large already, or none was found)."""
    e = np.linalg.norm(np.asarray(landed_mm, float) - np.asarray(targets_mm, float), axis=1)
    e = e[np.isfinite(e)]
    if not e.size or e.max() <= 0:
        return 1.0
    room = fraction * math.hypot(*size_mm) / float(e.max())
    return float(max([k for k in EXAGGERATIONS if k <= room], default=1))


def fig7_plot(targets_mm: np.ndarray, landed_mm: np.ndarray, size_mm: tuple[float, float], title: str = "",
              px_per_mm: float = 2.0, exaggerate: float | None = 1.0) -> np.ndarray:
    """The paper's Fig. 7 as a BGR image: targets (green), landed points (red), grey
    dashed lines between, over the correction area in mm (x right, y up).

    ``exaggerate`` scales the error vectors for visibility (1 = true scale; None: chosen
    by :func:`exaggeration_for`, so that sub-mm errors show); the legend states the scale
    and a scale bar shows how long a 1 mm error (or 10, or 0.1: the bar's label) is drawn."""
    if exaggerate is None:
        exaggerate = exaggeration_for(targets_mm, landed_mm, size_mm)
    if not exaggerate > 0:
        raise ValueError(f"exaggerate must be positive, got {exaggerate!r}")
    W, H = size_mm
    ml, mr, mt, mb = 70, 30, 70, 60
    cw, ch = int(round(W * px_per_mm)), int(round(H * px_per_mm))
    img = np.full((ch + mt + mb, cw + ml + mr, 3), 255, np.uint8)

    def to_px(p):
        return np.array([ml + p[0] * px_per_mm, mt + (H - p[1]) * px_per_mm])

    font = cv2.FONT_HERSHEY_SIMPLEX
    grey = (150, 150, 150)
    step = 50 if max(W, H) > 150 else 10
    for x in np.arange(0, W + 1e-6, step):
        a = to_px((x, 0))
        cv2.line(img, (int(a[0]), mt), (int(a[0]), mt + ch), (235, 235, 235), 1)
        cv2.putText(img, f"{x:.0f}", (int(a[0]) - 12, mt + ch + 20), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for y in np.arange(0, H + 1e-6, step):
        a = to_px((0, y))
        cv2.line(img, (ml, int(a[1])), (ml + cw, int(a[1])), (235, 235, 235), 1)
        cv2.putText(img, f"{y:.0f}", (ml - 40, int(a[1]) + 5), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.rectangle(img, (ml, mt), (ml + cw, mt + ch), (0, 0, 0), 1)
    cv2.putText(img, "X (mm)", (ml + cw // 2 - 25, mt + ch + 45), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "Y (mm)", (5, mt - 8), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    if title:
        cv2.putText(img, title, (10, 22), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    T = np.asarray(targets_mm)
    L = np.asarray(landed_mm)
    for t, l in zip(T, L):
        if np.all(np.isfinite(l)):
            _dashed(img, to_px(t), to_px(t + exaggerate * (l - t)), grey)
    for t in T:
        pt = to_px(t)
        cv2.circle(img, (int(round(pt[0] * 16)), int(round(pt[1] * 16))), 5 * 16, (0, 160, 0), -1, cv2.LINE_AA,
                   shift=4)
    for t, l in zip(T, L):
        if np.all(np.isfinite(l)):
            pl = to_px(t + exaggerate * (l - t))
            cv2.circle(img, (int(round(pl[0] * 16)), int(round(pl[1] * 16))), 3 * 16, (0, 0, 220), -1,
                       cv2.LINE_AA, shift=4)
    legend = "green: target, red: landed" + (f", error vectors x{exaggerate:g} (not to the area's scale)"
                                              if exaggerate != 1 else ", true scale")
    cv2.putText(img, legend, (ml, 47), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    # the error scale bar, top right: a round error length drawn 20-100 px long
    ref = next((r for r in (0.01, 0.1, 1.0, 10.0, 100.0) if r * exaggerate * px_per_mm >= 20), 100.0)
    bar = int(round(ref * exaggerate * px_per_mm))
    x1 = img.shape[1] - mr
    x0 = x1 - bar
    cv2.line(img, (x0, mt - 12), (x1, mt - 12), (0, 0, 220), 2, cv2.LINE_AA)
    for x in (x0, x1):
        cv2.line(img, (x, mt - 17), (x, mt - 7), (0, 0, 220), 1, cv2.LINE_AA)
    label = f"error {ref:g} mm"
    (tw, _), _ = cv2.getTextSize(label, font, 0.45, 1)
    cv2.putText(img, label, (x0 - tw - 8, mt - 7), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def summary_lines(s: dict) -> list[str]:
    """:func:`evaluate`'s summary as lines for a person: figures rounded, each with its unit
    (mm to 3 decimals, ``error_pct`` in % of the correction area's diagonal)."""
    def mm(v):
        return "-" if v is None else f"{v:.3f} mm"

    W, H = s["correction_area_mm"]
    diag = math.hypot(W, H)
    lines = [("surface", s["surface"]), ("method", s["method"]),
             ("view", s["view"] if isinstance(s["view"], str) else
              "perspective, eye at ({:.0f}, {:.0f}, {:.0f}) mm".format(*s["view"]["perspective_eye_mm"])),
             ("n", f"{s['n']} of {s['n_requested']} dots found"),
             ("rmse_mm", mm(s["rmse_mm"])), ("mean_mm", mm(s["mean_mm"])), ("median_mm", mm(s.get("median_mm"))),
             ("max_mm", mm(s["max_mm"])),
             ("error_pct", "-" if s["error_pct"] is None else
              f"{s['error_pct']:.3f} % (RMSE of the area's {diag:.0f} mm diagonal)")]
    if s.get("error_pct_of_distance") is not None:
        lines.append(("error_pct_of_distance", f"{s['error_pct_of_distance']:.3f} % (RMSE of the mean projector "
                                               "distance)"))
    if "predicted_rmse_mm" in s:
        lines.append(("predicted_rmse_mm", mm(s["predicted_rmse_mm"]) + " (calibration covariance, depth noise, "
                                                                       "refinement: docs/uncertainty.md)"))
        if s.get("within_95_fraction") is not None:
            lines.append(("within_95_fraction", f"{100 * s['within_95_fraction']:.0f} % of the dots within their "
                                                "predicted 95 % bound (2.45 sigma)"))
        lines.extend(("prediction_note", n) for n in s.get("prediction_notes") or ())
    lines.append(("correction_area_mm", f"{W:.1f} x {H:.1f} mm"))
    if s.get("plot"):
        lines.append(("plot", s["plot"]))
    return [f"{k:22s}{v}" for k, v in lines]
