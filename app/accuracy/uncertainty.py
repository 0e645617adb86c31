"""How far content may land from where it is drawn: a predicted 1-sigma landing error in
mm for every point of the correction area (issue #21, item 1; docs/uncertainty.md).

For a point of the correction area (plane frame x, y) the surface point P under it is
looked up on the refined depth (the surface the pre-warp uses), and its landing error,
a 2-D vector in the plane measured as :mod:`app.accuracy.evaluate` measures it
(orthographically, in the estimated plane frame), gets a 2 x 2 covariance from:

(a) the calibration's parameter covariance (:mod:`calibration.covariance`: projector
    intrinsics and ``T_proj_color``, which carry the camera's intrinsics' share): the
    pre-warp draws P at the projector pixel u the calibrated model sends it to; a model
    off by d theta picks u + du (du = J d theta, J = d u / d theta from OpenCV's
    projection of P), and the true ray of that pixel meets the surface's tangent plane at
    P elsewhere: dL = A du, with A = d (landing x, y) / d u worked out by casting the
    projector's rays through u +- 1/2 px onto the tangent plane (this is where the
    incidence angle (c) enters: a ray grazing the surface moves its landing point by
    1 / cos of the angle more). Sigma_cal = A J C J^T A^T.
    With the depth-to-colour transform and the depth scale estimated from the boards
    (``reports.depth_extrinsics.accepted``), their one-sigma uncertainties move the
    surface too (as in (b)); factory values are taken as exact.
(b) the depth noise after refinement: Intel's RMS formula for a stereo camera,
    sigma_Z = Z^2 * subpixel / (fx * baseline), with the D435's constants
    (:data:`app.live.safety.D435_SUBPIXEL`, :data:`~app.live.safety.D435_BASELINE_MM`,
    ``fx`` from the calibration's depth model), times the refinement's gain
    (:func:`refine_noise_gain`: the refiner's own output noise measured on a synthetic
    flat frame with unit white noise over the frames it averages). A depth error moves P
    along the depth camera's ray, the projector's ray then meets the surface dh / (n . d)
    further along itself, and its in-plane part is the landing error.

Errors the model does not cover: systematic ones (a bowed board print, lens terms beyond
the model, the depth camera's fixed pattern), the refinement rounding sharp creases and
steps, and the pre-warp's own interpolation (the coarse map every 24 projector px).

:func:`uncertainty_map` is the Qt-free map the GUI shows: an (H, W) array of sigma in mm
over the correction area.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from app.live.safety import D435_BASELINE_MM, D435_SUBPIXEL
from app.warp.geometry import invert_T, pixel_rays, project, transform
from app.warp.intersect import DepthMapSurface
from calibration.covariance import (ProcamCovariance, calibration_covariance, projection_jacobian,
                                    projector_param_names)

#: the 2-D 95 % bound in sigmas of an isotropic Gaussian: P(|e| < k sigma) = 1 - exp(-k^2 / 2)
K95_2D = math.sqrt(-2.0 * math.log(0.05))      # 2.448
#: the refinement's frames (the live temporal filter and :func:`app.accuracy.evaluate.evaluate`)
REFINE_FRAMES = 8


@functools.lru_cache(maxsize=16)
def refine_noise_gain(size: tuple[int, int] = (424, 240), frames: int = REFINE_FRAMES, mode: str = "default",
                      z_mm: float = 500.0) -> float:
    """The refiner's output noise per unit of white input noise (a flat frame at ``z_mm``
    with 1 mm Gaussian noise per pixel, ``frames`` frames, the refiner's own averaging:
    decimation, temporal mean, spatial smoothing), measured away from the borders. The
    refiner is the app's own; no rig is involved."""
    from app.surface.refine import DepthRefiner

    w, h = size
    rng = np.random.default_rng(12345)
    ref = DepthRefiner(mode)
    out = None
    for _ in range(max(1, int(frames))):
        out = ref.refine(np.float32(z_mm) + rng.standard_normal((h, w)).astype(np.float32))
    b = max(8, min(h, w) // 8)
    return float(np.std(out[b:h - b, b:w - b] - z_mm))


@functools.lru_cache(maxsize=16)
def refine_curvature_gain_px2(size: tuple[int, int] = (424, 240), frames: int = REFINE_FRAMES,
                              mode: str = "default", z_mm: float = 500.0, c_mm_per_px2: float = 2e-3) -> float:
    """How much the refinement rounds a curved surface: its bias per unit of the depth's
    Laplacian (px^2; the smoothing's variance over 2 for a Gaussian), measured with the app's
    refiner on a synthetic bowl ``z + c r^2`` (Laplacian 4c) at the image centre."""
    from app.surface.refine import DepthRefiner

    w, h = size
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    D = (np.float32(z_mm) + np.float32(c_mm_per_px2) * ((xx - w / 2) ** 2 + (yy - h / 2) ** 2)).astype(np.float32)
    ref = DepthRefiner(mode)
    out = None
    for _ in range(max(1, int(frames))):
        out = ref.refine(D)
    b = 20
    bias = float(np.mean((out - D)[h // 2 - b:h // 2 + b, w // 2 - b:w // 2 + b]))
    return bias / (4.0 * c_mm_per_px2)


def projector_model_of(cal) -> str:
    model = ((cal.reports or {}).get("procam") or {}).get("projector_model")
    if model in ("radial2", "radial3", "standard"):
        return model
    d = cal.projector.dist
    if d.size >= 4 and np.any(d[2:4] != 0):
        return "standard"
    if d.size >= 5 and d[4] != 0:
        return "radial3"
    return "radial2"


def _depth_extrinsics_sigma(cal) -> np.ndarray | None:
    """(7,) one-sigma of (rotation vector rad x3, translation mm x3, depth scale) when the
    depth-to-colour transform was estimated from the boards; None for factory values."""
    rep = (cal.reports or {}).get("depth_extrinsics") or {}
    if not rep.get("accepted") or not isinstance(rep.get("sigma"), dict):
        return None
    s = rep["sigma"]
    try:
        rot = np.radians(np.asarray(s["rotation_deg"], float).reshape(3))
        tr = np.asarray(s["translation_mm"], float).reshape(3)
    except (KeyError, TypeError, ValueError):
        return None
    used = rep.get("used") or {}
    ppm = s.get("depth_scale_ppm") if used.get("depth_scale") == "estimated" else None
    return np.r_[rot, tr, 0.0 if ppm is None else 1e-6 * float(ppm)]


@dataclass
class Prediction:
    """Predicted landing errors at points of the correction area."""

    xy_mm: np.ndarray                 # (N, 2) plane frame
    cov_mm2: np.ndarray               # (N, 2, 2) the landing error's covariance (mm^2)
    cov_calibration_mm2: np.ndarray   # its part from the calibration (a)
    cov_depth_mm2: np.ndarray         # its part from the depth noise (b)
    incidence_deg: np.ndarray         # (N,) angle between the projector's ray and the surface normal
    #: d (landing error) / d (calibration parameter), (N, 2, k), for ``param_names`` (the
    #: covariance's order); None without a covariance
    jacobian: np.ndarray | None = None
    param_names: list | None = None
    #: the refinement's rounding of a curved surface (a bias, counted as its square in ``cov_mm2``)
    cov_refine_mm2: np.ndarray | None = None
    refine_bias_mm: np.ndarray | None = None     # (N, 2) that bias itself

    @property
    def sigma_mm(self) -> np.ndarray:
        """(N,) one sigma per axis of the 2-D error, sqrt(trace / 2): an isotropic error of this
        sigma has an RMS length of sqrt(2) sigma and lies within :data:`K95_2D` sigma 95 % of the time."""
        return np.sqrt(0.5 * np.trace(self.cov_mm2, axis1=1, axis2=2))

    @property
    def rms_mm(self) -> np.ndarray:
        """(N,) predicted RMS length of the landing error, sqrt(trace)."""
        return np.sqrt(np.trace(self.cov_mm2, axis1=1, axis2=2))

    def predicted_rmse_mm(self) -> float | None:
        """The RMSE the evaluation should measure over these points: sqrt(mean trace)."""
        tr = np.trace(self.cov_mm2, axis1=1, axis2=2)
        tr = tr[np.isfinite(tr)]
        return float(np.sqrt(tr.mean())) if tr.size else None


@dataclass
class UncertaintyPredictor:
    """The prediction for one calibration and projection area (see the module docstring).

    Args:
        cal: the calibration (:class:`calibration.calfile.Calibration`), with a projector.
        area: the :class:`app.surface.area.ProjectionArea`.
        cov: its parameter covariance (default: :func:`calibration.covariance.calibration_covariance`).
        refine_frames: frames the refinement averaged.
        bright_factor: the depth noise's factor for the projector's own light in the IR
            (1: dark content; the safety masking takes 2.5 for full white).
    """

    cal: object
    area: object
    cov: ProcamCovariance | None = None
    refine_frames: int = REFINE_FRAMES
    subpixel: float = D435_SUBPIXEL
    baseline_mm: float = D435_BASELINE_MM
    bright_factor: float = 1.0
    notes: list = field(default_factory=list)

    def __post_init__(self) -> None:
        cal = self.cal
        if getattr(cal, "projector", None) is None or getattr(cal, "T_proj_color", None) is None:
            raise ValueError("a camera-only calibration has no projector to predict landing errors for")
        if getattr(cal, "depth", None) is None:
            raise ValueError("the calibration has no depth camera model")
        if getattr(self.area, "T_color_plane", None) is None:
            raise ValueError("no projection area (run the area step first)")
        if self.cov is None:
            try:
                self.cov = calibration_covariance(cal)
            except (np.linalg.LinAlgError, cv2.error):
                self.cov = None
        if self.cov is None:
            self.notes.append("no calibration covariance (an exact calibration, or one without observations): "
                              "the calibration's share is left out")
        self.model = projector_model_of(cal)
        self.T_plane_color = invert_T(self.area.T_color_plane)
        self.T_plane_depth = self.T_plane_color @ cal.T_color_depth
        self.T_depth_plane = invert_T(self.T_plane_depth)
        self.T_plane_proj = self.T_plane_color @ invert_T(cal.T_proj_color)
        self.gain = refine_noise_gain(tuple(cal.depth.size), int(self.refine_frames))
        self.depth_sigma = _depth_extrinsics_sigma(cal)
        if self.cov is not None and self.cov.camera_fixed:
            self.notes.append("the camera's intrinsics were not calibrated here (factory or another file): taken "
                              "as exact")
        if self.depth_sigma is None:
            self.notes.append("depth-to-colour transform and depth scale: factory values, taken as exact")

    # --- the surface under a point --------------------------------------------------------
    def surface_height(self, xy: np.ndarray, surface_mm: np.ndarray | None) -> np.ndarray:
        """(N,) height (plane frame z, mm) of the refined surface under plane points ``xy``
        (0, the plane itself, without a surface; NaN where the depth has none).

        ``surface_mm``: the refined depth frame (h, w) mm, or the live warp's surface samples
        in the plane frame (``GeometricWarper.coarse_plane``, (..., 3)), interpolated linearly
        (the nearest sample outside them)."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        h = np.zeros(len(xy))
        if surface_mm is None:
            return h
        if surface_mm.ndim == 3 and surface_mm.shape[-1] == 3:
            return _sample_heights(surface_mm, xy)
        cal = self.cal
        surf = DepthMapSurface(surface_mm, cal.depth.K, cal.depth.dist)
        for _ in range(5):      # a fixed point: the depth ray through (x, y, h) meets the surface at height h'
            Q = transform(self.T_depth_plane, np.c_[xy, h])
            u, v = project(cal.depth, Q)
            Z = surf.sample_px(np.nan_to_num(u, nan=-10.0), np.nan_to_num(v, nan=-10.0))
            P = pixel_rays(cal.depth, u, v) * Z[:, None]
            h = transform(self.T_plane_depth, P)[:, 2]
        return h

    # --- the prediction -------------------------------------------------------------------
    def predict(self, xy_mm, surface_mm: np.ndarray | None = None, slope_step_mm: float = 2.0) -> Prediction:
        """The landing error's covariance at plane points ``xy_mm`` (N, 2) over the refined
        surface ``surface_mm`` (the depth frame, mm; None: the fitted plane)."""
        cal = self.cal
        xy = np.asarray(xy_mm, np.float64).reshape(-1, 2)
        n_pts = len(xy)
        e = slope_step_mm
        stack = np.concatenate([xy, xy + [e, 0], xy - [e, 0], xy + [0, e], xy - [0, e]])
        hh = self.surface_height(stack, surface_mm).reshape(5, n_pts)
        h = hh[0]
        hx = (hh[1] - hh[2]) / (2 * e)
        hy = (hh[3] - hh[4]) / (2 * e)
        nrm = np.stack([-hx, -hy, np.ones(n_pts)], axis=1)             # surface normal (plane frame, not unit)
        P = np.c_[xy, h]
        O = self.T_plane_proj[:3, 3]
        d = P - O                                                     # the projector's ray to P
        nd = np.einsum("ij,ij->i", nrm, d)
        cos_inc = np.abs(nd) / (np.linalg.norm(nrm, axis=1) * np.linalg.norm(d, axis=1))
        incidence = np.degrees(np.arccos(np.clip(cos_inc, 0, 1)))

        # (a) the calibration: du = J dtheta, dL = A du
        P_color = transform(self.area.T_color_plane, P)
        ok = np.all(np.isfinite(P_color), axis=1)
        cov_cal = np.full((n_pts, 2, 2), np.nan)
        cov_dep = np.full((n_pts, 2, 2), np.nan)
        L = names = None
        if ok.any():
            uv, J = projection_jacobian(np.where(ok[:, None], P_color, 0.0), cal.projector, cal.T_proj_color,
                                        self.model)
            A = self._landing_jacobian(uv, P, nrm)
            Pd = transform(self.T_depth_plane, P)
            if self.cov is not None:
                # the projector's parameters: the warp picks u + J dtheta, its true ray lands A J dtheta off;
                # the depth-to-colour estimate: the surface believed dP off, the landing -shift(dP)
                pn = projector_param_names(self.model)
                dn = [n for n in self.cov.names if n.startswith("T_color_depth.")]
                L = np.einsum("nij,njk->nik", A, J)
                if dn:
                    L = np.concatenate([L, -self._depth_extrinsics_jac(P, Pd, nrm, d, nd, dn)], axis=2)
                names = pn + dn
                C = self.cov.block(names)
                cov_cal = np.einsum("nik,kl,njl->nij", L, C, L)
            else:
                cov_cal = np.zeros((n_pts, 2, 2))
            # (b) depth noise along the depth camera's ray
            if self.depth_sigma is not None and not (self.cov is not None and dn):
                cov_cal = cov_cal + self._depth_extrinsics_cov(P, Pd, nrm, d, nd)
            Z = Pd[:, 2]
            sigma_z = Z * Z * (self.subpixel / (cal.depth.K[0, 0] * self.baseline_mm)) * self.bright_factor * self.gain
            R_pd = self.T_plane_depth[:3, :3]
            along = (Pd / Z[:, None]) @ R_pd.T                        # dP (plane frame) per mm of depth error
            a = self._shift_to_landing(along, nrm, d, nd)
            cov_dep = sigma_z[:, None, None] ** 2 * np.einsum("ni,nj->nij", a, a)
            # (b') the refinement rounds curved surfaces: its depth is off by k * Laplacian (px^2)
            cov_ref = np.zeros((n_pts, 2, 2))
            b = np.zeros((n_pts, 2))
            if surface_mm is not None and surface_mm.ndim == 2:
                dz = self._refine_bias(surface_mm, Pd)
                b = -a * dz[:, None]
                cov_ref = np.einsum("ni,nj->nij", b, b)
            bad = ~ok
            cov_cal[bad] = np.nan
            cov_dep[bad] = np.nan
            cov_ref[bad] = np.nan
        else:
            cov_ref = np.full((n_pts, 2, 2), np.nan)
            b = np.full((n_pts, 2), np.nan)
        return Prediction(xy, cov_cal + cov_dep + cov_ref, cov_cal, cov_dep, incidence, L, names, cov_ref, b)

    def _refine_bias(self, surface_mm: np.ndarray, Pd: np.ndarray) -> np.ndarray:
        """(N,) the refined depth's bias (mm) at depth-frame points ``Pd``: the refiner's
        curvature gain times the Laplacian of the refined depth (smoothed over 4 px first, so
        that the bilinear upsampling of its coarse grid does not show)."""
        key = id(surface_mm)
        if getattr(self, "_lap_key", None) != key:
            D = np.ascontiguousarray(surface_mm, np.float32)
            lap = cv2.Laplacian(cv2.GaussianBlur(D, (0, 0), 4.0), cv2.CV_32F, ksize=1)
            lap[D <= 0] = 0
            self._lap, self._lap_key = lap, key
            self.curvature_gain = refine_curvature_gain_px2(tuple(self.cal.depth.size), int(self.refine_frames))
        u, v = project(self.cal.depth, Pd)
        surf = DepthMapSurface(self._lap, self.cal.depth.K, None)
        lap = surf.sample_px(np.nan_to_num(u, nan=-10.0), np.nan_to_num(v, nan=-10.0))
        return self.curvature_gain * np.nan_to_num(lap, nan=0.0)

    @staticmethod
    def _shift_to_landing(dP: np.ndarray, nrm: np.ndarray, d: np.ndarray, nd: np.ndarray) -> np.ndarray:
        """(N, 2): the in-plane landing shift when the surface moves by ``dP`` (plane frame):
        the ray meets the moved tangent plane (n . dP) / (n . d) further along itself."""
        s = np.einsum("ij,ij->i", nrm, dP) / nd
        return d[:, :2] * s[:, None]

    def _depth_extrinsics_jac(self, P, Pd, nrm, d, nd, names) -> np.ndarray:
        """(N, 2, k): the landing shift per unit of each ``T_color_depth.*`` parameter of the
        covariance (the surface believed moved, :func:`calibration.covariance.procam_covariance`)."""
        R_pc = self.T_plane_color[:3, :3]
        t_cd = self.cal.T_color_depth[:3, 3]
        rel = transform(self.area.T_color_plane, P) - t_cd
        basis = np.eye(3)
        cols = []
        for n in names:
            k = n.split(".")[-1]
            if k in ("wx", "wy", "wz"):
                dP = np.cross(basis["xyz".index(k[1])], rel)
            elif k in ("tx", "ty", "tz"):
                dP = np.broadcast_to(basis["xyz".index(k[1])], rel.shape)
            else:                      # the depth scale: along the depth rays
                dP = rel
            cols.append(self._shift_to_landing(dP @ R_pc.T, nrm, d, nd))
        return np.stack(cols, axis=2)

    def _depth_extrinsics_cov(self, P, Pd, nrm, d, nd) -> np.ndarray:
        sig = self.depth_sigma
        R_pc = self.T_plane_color[:3, :3]
        R_cd = self.cal.T_color_depth[:3, :3]
        P_c = transform(self.area.T_color_plane, P)
        t_cd = self.cal.T_color_depth[:3, 3]
        out = np.zeros((len(P), 2, 2))
        basis = np.eye(3)
        for k in range(3):              # a small rotation about the colour axis k (about the depth origin)
            dP = np.cross(basis[k], P_c - t_cd) @ R_pc.T
            a = self._shift_to_landing(dP, nrm, d, nd)
            out += sig[k] ** 2 * np.einsum("ni,nj->nij", a, a)
        for k in range(3):
            a = self._shift_to_landing(np.broadcast_to(R_pc @ basis[k], P.shape), nrm, d, nd)
            out += sig[3 + k] ** 2 * np.einsum("ni,nj->nij", a, a)
        if sig[6] > 0:                  # the scale stretches depth along the depth rays
            dP = (Pd @ R_cd.T) @ R_pc.T
            a = self._shift_to_landing(dP, nrm, d, nd)
            out += sig[6] ** 2 * np.einsum("ni,nj->nij", a, a)
        return out

    def _landing_jacobian(self, uv: np.ndarray, P: np.ndarray, nrm: np.ndarray) -> np.ndarray:
        """(N, 2, 2): d (landing x, y) / d (u, v), the projector's rays through u +- 1/2 px cast
        onto the tangent plane at P (plane frame)."""
        O = self.T_plane_proj[:3, 3]
        R = self.T_plane_proj[:3, :3]
        offs = np.array([[0.5, 0], [-0.5, 0], [0, 0.5], [0, -0.5]])
        Ls = []
        for o in offs:
            q = uv + o
            dr = pixel_rays(self.cal.projector, q[:, 0], q[:, 1]) @ R.T
            s = np.einsum("ij,ij->i", nrm, P - O) / np.einsum("ij,ij->i", nrm, dr)
            Ls.append(O + dr * s[:, None])
        A = np.empty((len(P), 2, 2))
        A[:, :, 0] = (Ls[0] - Ls[1])[:, :2]
        A[:, :, 1] = (Ls[2] - Ls[3])[:, :2]
        return A


def _sample_heights(samples: np.ndarray, xy: np.ndarray) -> np.ndarray:
    from scipy.interpolate import griddata

    P = np.asarray(samples, np.float64).reshape(-1, 3)
    P = P[np.all(np.isfinite(P), axis=1)]
    if len(P) < 3:
        return np.zeros(len(xy))
    h = griddata(P[:, :2], P[:, 2], xy, method="linear")
    miss = ~np.isfinite(h)
    if miss.any():
        h[miss] = griddata(P[:, :2], P[:, 2], xy[miss], method="nearest")
    return h


@dataclass
class UncertaintyMap:
    """The predicted 1-sigma landing error over the correction area.

    ``sigma_mm[i, j]`` is at plane point (``x_mm[j]``, ``y_mm[i]``); rows go from the top of the
    area down (``y_mm`` decreasing), as the content is drawn; NaN where the depth has no surface."""

    x_mm: np.ndarray
    y_mm: np.ndarray
    sigma_mm: np.ndarray
    sigma_calibration_mm: np.ndarray
    sigma_depth_mm: np.ndarray
    incidence_deg: np.ndarray
    predicted_rmse_mm: float | None
    notes: list

    def to_json(self, digits: int = 3) -> dict:
        def rows(a):
            return [[None if not np.isfinite(v) else round(float(v), digits) for v in r] for r in a]

        s = self.sigma_mm[np.isfinite(self.sigma_mm)]
        return {"x_mm": [round(float(v), 2) for v in self.x_mm], "y_mm": [round(float(v), 2) for v in self.y_mm],
                "sigma_mm": rows(self.sigma_mm), "sigma_calibration_mm": rows(self.sigma_calibration_mm),
                "sigma_depth_mm": rows(self.sigma_depth_mm),
                "predicted_rmse_mm": None if self.predicted_rmse_mm is None else round(self.predicted_rmse_mm, 4),
                "max_sigma_mm": round(float(s.max()), 4) if s.size else None,
                "bound_95_factor": round(K95_2D, 3), "notes": list(self.notes)}


def uncertainty_map(cal, area, surface_mm: np.ndarray | None = None, spacing_mm: float = 10.0,
                    predictor: UncertaintyPredictor | None = None, **kw) -> UncertaintyMap:
    """The map of the predicted 1-sigma landing error over the correction area, on a grid
    of ``spacing_mm`` (cell centres; at least 2 x 2), over the refined depth ``surface_mm``
    (None: the fitted plane). Qt-free: the Live page shows ``sigma_mm`` as an image."""
    if not (spacing_mm > 0 and math.isfinite(spacing_mm)):
        raise ValueError(f"spacing_mm must be a positive number, got {spacing_mm!r}")
    pred = predictor or UncertaintyPredictor(cal, area, **kw)
    W, H = area.size_mm
    nx, ny = max(2, int(round(W / spacing_mm))), max(2, int(round(H / spacing_mm)))
    xs = (np.arange(nx) + 0.5) * (W / nx)
    ys = ((np.arange(ny) + 0.5) * (H / ny))[::-1]
    gx, gy = np.meshgrid(xs, ys)
    p = pred.predict(np.c_[gx.ravel(), gy.ravel()], surface_mm)

    def s(c):
        return np.sqrt(0.5 * np.trace(c, axis1=1, axis2=2)).reshape(ny, nx)

    return UncertaintyMap(xs, ys, s(p.cov_mm2), s(p.cov_calibration_mm2), s(p.cov_depth_mm2),
                          p.incidence_deg.reshape(ny, nx), p.predicted_rmse_mm(), list(pred.notes))


def map_image(umap: UncertaintyMap, px_per_cell: int = 8, max_mm: float | None = None) -> np.ndarray:
    """A BGR picture of the map (colour scale 0 to ``max_mm``, default the map's max), for
    reports and the GUI (Qt-free)."""
    s = umap.sigma_mm
    top = max_mm or (float(np.nanmax(s)) if np.isfinite(s).any() else 1.0)
    v = np.clip(np.nan_to_num(s / top, nan=0.0), 0, 1)
    img = cv2.applyColorMap((255 * v).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    img[~np.isfinite(s)] = 0
    return cv2.resize(img, (s.shape[1] * px_per_cell, s.shape[0] * px_per_cell), interpolation=cv2.INTER_NEAREST)


class LiveUncertainty:
    """``GET /uncertainty``'s map for the robot API (:attr:`app.api.service.ProjectionTarget.uncertainty_map`):
    called with the live pipeline's calibration, area, the warp's surface samples (plane
    frame) and the grid spacing, it returns the map's JSON with ``spacing_mm`` and
    ``size_mm``. The prediction for a calibration and area is made once (its covariance
    takes a fraction of a second) and kept."""

    def __init__(self) -> None:
        self._key = None
        self._predictor: UncertaintyPredictor | None = None

    def __call__(self, cal, area, surface_samples, spacing_mm: float) -> dict:
        key = (id(cal), id(area))
        if self._predictor is None or self._key != key or self._predictor.cal is not cal:
            self._predictor = UncertaintyPredictor(cal, area)
            self._key = key
        m = uncertainty_map(cal, area, surface_samples, spacing_mm=spacing_mm, predictor=self._predictor)
        return {"spacing_mm": float(spacing_mm), "size_mm": [float(v) for v in area.size_mm], **m.to_json()}


def uncertainty_report(cal, area, surface_mm: np.ndarray | None = None, spacing_mm: float = 10.0) -> dict:
    """The prediction's figures for the calibration report (``reports.uncertainty`` of the
    file): ``predicted_rmse_mm`` over the correction area, the largest and median
    ``sigma_mm`` and where the largest is, each source's share and the notes. Over
    ``surface_mm`` (the refined depth) when given, else over the fitted plane."""
    m = uncertainty_map(cal, area, surface_mm, spacing_mm=spacing_mm)
    s = m.sigma_mm
    ok = np.isfinite(s)
    if not ok.any():
        return {"version": 1, "predicted_rmse_mm": None, "notes": m.notes}
    i, j = np.unravel_index(np.nanargmax(s), s.shape)

    def rms(a):
        return round(float(np.sqrt(np.nanmean(2 * a ** 2))), 4)

    return {"version": 1, "predicted_rmse_mm": round(float(m.predicted_rmse_mm), 4),
            "median_sigma_mm": round(float(np.nanmedian(s)), 4), "max_sigma_mm": round(float(s[i, j]), 4),
            "max_at_mm": [round(float(m.x_mm[j]), 1), round(float(m.y_mm[i]), 1)],
            "rmse_by_source_mm": {"calibration": rms(m.sigma_calibration_mm), "depth_noise": rms(m.sigma_depth_mm)},
            "over": "the refined surface" if surface_mm is not None else "the fitted plane",
            "spacing_mm": float(spacing_mm), "bound_95_factor": round(K95_2D, 3), "notes": list(m.notes)}
