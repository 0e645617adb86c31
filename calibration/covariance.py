"""The covariance of a camera + projector calibration's parameters (first order).

The app's solve is sequential (:mod:`calibration.camera`, :mod:`calibration.procam`):

A. the camera's intrinsics from every board view the camera saw (the camera-only views
   and the white frames of the Gray-code poses), each view's board pose free;
B. the projector's intrinsics from the board corners decoded in projector pixels alone
   (``cv2.calibrateCamera`` on them: a board pose per view in the projector's frame);
C. ``T_proj_color`` by ``cv2.stereoCalibrate`` with both intrinsics fixed: the camera and
   projector corners of every Gray-code pose, a board pose per pose in the colour frame.

Each stage is a least-squares fit, so to first order its estimate moves linearly with the
observations: ``dp = (J^T J)^-1 J^T dz`` (J the Jacobian of the reprojections by the
stage's parameters), and stage C also follows the intrinsics A and B fixed it with,
``dx = (J_x^T J_x)^-1 J_x^T (dz_C - J_theta dtheta)``. Composing the three gives one
linear map G from all corner observations to (camera intrinsics, projector intrinsics,
``T_proj_color``), and the covariance ``G Sigma_z G^T`` with ``Sigma_z`` the corner noise:
``sigma_camera_px^2`` for the camera's corners and ``sigma_projector_px^2`` for the
projector's, each estimated from the stage's own residuals (sum of squares over the
degrees of freedom left). This is the covariance of the estimator the app really runs,
not of a joint solve (a joint solve would be more precise than the app is), in the
manner of OpenCV's ``calibrateCameraExtended`` and mrcal's projection uncertainty.

What it leaves out (docs/uncertainty.md): the board's shape estimate (taken as exact),
the projector-model choice, the correlation between a pose's camera and projector
corners (the projector corners come from a homography fitted around the camera ones),
and systematic errors (a bowed print, lens terms beyond the model): it is the spread of
the calibration due to corner noise.

Pure numpy + cv2; the observations come from the calibration file's ``observations``
(:func:`calibration.calfile.observations_record`), so older files get it too.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from calibration.models import CameraModel

#: the free distortion coefficients (indices in OpenCV's vector) of each projector lens model
PROJECTOR_FREE_DIST = {"radial2": (0, 1), "radial3": (0, 1, 4), "standard": (0, 1, 2, 3, 4)}
DIST_NAMES = ["k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"]
T_NAMES = ["rx", "ry", "rz", "tx", "ty", "tz"]
FORMAT_VERSION = 1


@dataclass
class ProcamCovariance:
    """Parameter covariance of a calibration.

    ``names``: e.g. ``camera.fx``, ``projector.cx``, ``projector.k1``,
    ``T_proj_color.rx`` (Rodrigues vector, rad) ... ``T_proj_color.tz`` (mm);
    ``cov``: (n, n) in those units (px, unitless, rad, mm). ``camera_fixed``: the camera's
    intrinsics had no views here (a factory or another file's camera): taken as exact."""

    names: list[str]
    cov: np.ndarray
    sigma_camera_px: float
    sigma_projector_px: float
    n_camera_views: int
    n_poses: int
    camera_fixed: bool = False

    def std(self) -> dict[str, float]:
        return {n: float(np.sqrt(max(v, 0.0))) for n, v in zip(self.names, np.diag(self.cov))}

    def block(self, names: list[str]) -> np.ndarray:
        """The covariance of ``names`` (those missing here are exact: zero rows)."""
        idx = [self.names.index(n) if n in self.names else -1 for n in names]
        out = np.zeros((len(names), len(names)))
        for a, i in enumerate(idx):
            for b, j in enumerate(idx):
                if i >= 0 and j >= 0:
                    out[a, b] = self.cov[i, j]
        return out


    #: the models it belongs to (:func:`model_fingerprint`); a stored covariance of other models is not used
    fingerprint: str = ""
    #: the projector corners' own noise, the camera corners' carried over taken out
    sigma_projector_own_px: float = 0.0

    def to_json(self) -> dict:
        return {"version": FORMAT_VERSION, "fingerprint": self.fingerprint, "names": list(self.names),
                "cov": self.cov.tolist(),
                "sigma_camera_px": self.sigma_camera_px, "sigma_projector_px": self.sigma_projector_px,
                "sigma_projector_own_px": self.sigma_projector_own_px,
                "n_camera_views": self.n_camera_views, "n_poses": self.n_poses, "camera_fixed": self.camera_fixed}

    @classmethod
    def from_json(cls, d: dict) -> "ProcamCovariance":
        if not isinstance(d, dict) or d.get("version") != FORMAT_VERSION:
            raise ValueError("covariance: expected an object of version 1")
        names = [str(n) for n in d["names"]]
        cov = np.asarray(d["cov"], np.float64)
        if cov.shape != (len(names), len(names)) or not np.all(np.isfinite(cov)):
            raise ValueError("covariance.cov: expected a finite square matrix matching names")
        return cls(names, cov, float(d["sigma_camera_px"]), float(d["sigma_projector_px"]),
                   int(d["n_camera_views"]), int(d["n_poses"]), bool(d.get("camera_fixed", False)),
                   str(d.get("fingerprint", "")), float(d.get("sigma_projector_own_px", 0.0)))


def _T(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t).ravel()
    return T


def _pnp(obj, img, model: CameraModel):
    ok, r, t = cv2.solvePnP(np.asarray(obj, np.float64), np.asarray(img, np.float64).reshape(-1, 1, 2), model.K,
                            model.dist)
    # refine to the least-squares optimum (the linearisation point of the stage)
    r, t = cv2.solvePnPRefineLM(np.asarray(obj, np.float64), np.asarray(img, np.float64).reshape(-1, 1, 2),
                                model.K, model.dist, r, t)
    return r.ravel(), t.ravel()


def _proj_jac(obj, r, t, model: CameraModel, free_dist):
    """Residual model (N*2,) and its Jacobian by (pose 6, intrinsics 4 + free dist)."""
    q, J = cv2.projectPoints(np.asarray(obj, np.float64).reshape(-1, 1, 3), np.asarray(r, np.float64),
                             np.asarray(t, np.float64), model.K, model.dist)
    J = np.asarray(J, np.float64)
    Jpose = J[:, 0:6]
    Jin = np.concatenate([J[:, 6:7], J[:, 7:8], J[:, 8:9], J[:, 9:10], J[:, [10 + k for k in free_dist]]], axis=1)
    return q.reshape(-1), Jpose, Jin


def _stage_jacobian(views, model: CameraModel, free_dist, n_i: int, rows: int):
    """One intrinsics stage (camera or projector) linearised at its solution: the Jacobian
    of its ``rows`` stacked reprojections with respect to (the ``n_i`` intrinsics, then 6 pose
    parameters per view), and the residuals (px)."""
    J = np.zeros((rows, n_i + 6 * len(views)))
    res = []
    row = 0
    for k, (o, im) in enumerate(views):
        r, t = _pnp(o, im, model)
        q, Jp, Ji = _proj_jac(o, r, t, model, free_dist)
        m = len(q)
        J[row:row + m, :n_i] = Ji
        J[row:row + m, n_i + 6 * k:n_i + 6 * k + 6] = Jp
        res.append(q - im.reshape(-1))
        row += m
    return J, np.concatenate(res)


def _lsq_map(J: np.ndarray, rows: int) -> np.ndarray:
    """The first ``rows`` rows of (J^T J)^-1 J^T, by the normal equations with the columns
    scaled to unit norm (the parameters differ by orders of magnitude)."""
    s = np.linalg.norm(J, axis=0)
    s[s == 0] = 1.0
    Js = J / s
    H = Js.T @ Js
    try:
        M = np.linalg.solve(H, Js.T)
    except np.linalg.LinAlgError:
        M = np.linalg.pinv(Js, rcond=1e-12)
    return (M / s[:, None])[:rows]


def procam_covariance(camera: CameraModel, projector: CameraModel, T_proj_color: np.ndarray, poses,
                      camera_views=None, projector_model: str = "radial2", camera_free_dist=None,
                      camera_fixed: bool | None = None, T_color_depth: np.ndarray | None = None,
                      depth_scale_estimated: bool = False) -> ProcamCovariance:
    """The covariance of the sequential solve (module docstring) at its solution.

    Args:
        poses: the Gray-code poses (``object_mm`` (N, 3), ``camera_px``, ``projector_px``),
            :class:`calibration.procam.ProcamPose` or alike.
        camera_views: the camera-only views as ``(object_mm, image_px)`` pairs (the
            camera step's other views); None or empty with ``camera_fixed``.
        projector_model: the lens model solved (:data:`PROJECTOR_FREE_DIST`).
        camera_free_dist: the camera's free distortion indices (default: all of its vector).
        camera_fixed: the camera's intrinsics are not from these views (factory values or
            another file): taken as exact. Default: fixed when there are no camera views.
        T_color_depth: given when the depth-to-colour transform was estimated from the same
            board poses (:mod:`calibration.depth_extrinsics`: each board's plane by colour PnP
            against the depth's plane): its estimate follows the boards' colour poses, so it
            shares their error with ``T_proj_color`` (a focal length off moves both). Adds
            ``T_color_depth.wx .. wz`` (a small rotation of the colour frame, rad, applied
            as ``P_color' = (I + [w]x) (P_color - t) + t + dt``), ``.tx .. tz`` (mm) and, with
            ``depth_scale_estimated``, ``T_color_depth.s`` (relative): the share of the board
            poses' error (the depth planes' own noise is left out).
    """
    if projector_model not in PROJECTOR_FREE_DIST:
        raise ValueError(f"unknown projector model {projector_model!r}")
    camera_views = list(camera_views or [])
    if camera_fixed is None:
        camera_fixed = not camera_views
    cfree = tuple(range(camera.dist.size)) if camera_free_dist is None else tuple(camera_free_dist)
    pfree = PROJECTOR_FREE_DIST[projector_model]
    poses = [p for p in poses if len(p.object_mm) >= 6]
    if len(poses) < 3:
        raise ValueError(f"{len(poses)} poses: too few for a covariance")
    n_ci, n_pi = 4 + len(cfree), 4 + len(pfree)

    # --- the observation vector z: [camera-only views | pose camera corners | pose projector corners]
    cam_only = [(np.asarray(o, np.float64), np.asarray(i, np.float64).reshape(-1, 2)) for o, i in camera_views]
    pose_cam = [(np.asarray(p.object_mm, np.float64), np.asarray(p.camera_px, np.float64).reshape(-1, 2))
                for p in poses]
    pose_prj = [(np.asarray(p.object_mm, np.float64), np.asarray(p.projector_px, np.float64).reshape(-1, 2))
                for p in poses]
    sizes_a = [2 * len(o) for o, _ in cam_only]
    sizes_c = [2 * len(o) for o, _ in pose_cam]
    n_a, n_c = sum(sizes_a), sum(sizes_c)
    n_z = n_a + 2 * n_c
    off_cam = n_a                 # pose camera corners start here
    off_prj = n_a + n_c           # pose projector corners start here

    # --- stage A: camera intrinsics + a pose per view, on the camera-only views and the pose camera corners
    views_a = cam_only + pose_cam
    rows_a = sum(sizes_a) + n_c
    if not camera_fixed:
        JA, ra = _stage_jacobian(views_a, camera, cfree, n_ci, rows_a)
        dof_a = max(rows_a - JA.shape[1], 1)
        sigma_c = float(np.sqrt(ra @ ra / dof_a))
        MA = _lsq_map(JA, n_ci)                          # (n_ci, rows_a): the rows of z_A in order
        G_c = np.zeros((n_ci, n_z))
        G_c[:, :rows_a] = MA                              # z order: camera-only views then pose camera corners
    else:
        G_c = np.zeros((n_ci, n_z))
        res = np.concatenate([_proj_jac(o, *_pnp(o, im, camera), camera, cfree)[0] - im.reshape(-1)
                              for o, im in pose_cam])
        sigma_c = float(np.sqrt(res @ res / max(len(res) - 6 * len(pose_cam), 1)))

    # --- stage B: projector intrinsics + a pose per pose in the projector frame, on the projector corners
    JB, rb = _stage_jacobian(pose_prj, projector, pfree, n_pi, n_c)
    sigma_p = float(np.sqrt(rb @ rb / max(n_c - JB.shape[1], 1)))
    G_p = np.zeros((n_pi, n_z))
    G_p[:, off_prj:off_prj + n_c] = _lsq_map(JB, n_pi)

    # --- stage C: T_proj_color + a board pose per pose in the colour frame, intrinsics fixed
    Rt, tt = T_proj_color[:3, :3], T_proj_color[:3, 3]
    rT = cv2.Rodrigues(Rt)[0].ravel()
    npose = len(poses)
    JX = np.zeros((2 * n_c, 6 + 6 * npose))
    JTh = np.zeros((2 * n_c, n_ci + n_pi))
    pnp = []
    row = 0
    for k, ((o, imc), (_, imp)) in enumerate(zip(pose_cam, pose_prj)):
        r, t = _pnp(o, imc, camera)
        q, Jp, Ji = _proj_jac(o, r, t, camera, cfree)
        m = len(q)
        JX[row:row + m, 6 + 6 * k:12 + 6 * k] = Jp
        JTh[row:row + m, :n_ci] = Ji
        pnp.append((r, t, Jp, Ji, row, m))
        # the board in the projector frame: R3 = R_T R_b, t3 = R_T t_b + t_T (cv2.composeRT)
        r3, t3, dr3dr1, dr3dt1, dr3dr2, dr3dt2, dt3dr1, dt3dt1, dt3dr2, dt3dt2 = cv2.composeRT(
            r.reshape(3, 1), t.reshape(3, 1), rT.reshape(3, 1), tt.reshape(3, 1))
        qp, Jpp, Jip = _proj_jac(o, r3.ravel(), t3.ravel(), projector, pfree)
        d_board = np.block([[dr3dr1, dr3dt1], [dt3dr1, dt3dt1]])     # d(r3, t3) / d(r_b, t_b)
        d_T = np.block([[dr3dr2, dr3dt2], [dt3dr2, dt3dt2]])         # d(r3, t3) / d(r_T, t_T)
        rp = row + n_c
        JX[rp:rp + m, 0:6] = Jpp @ d_T
        JX[rp:rp + m, 6 + 6 * k:12 + 6 * k] = Jpp @ d_board
        JTh[rp:rp + m, n_ci:] = Jip
        pnp[-1] = (r, t, Jp, Ji, row, m, Jpp @ d_board, Jip, Jpp @ d_T)
        row += m
    MC = _lsq_map(JX, 6)                                  # (6, 2 n_c): z_C = [pose camera; pose projector corners]
    G_theta = np.vstack([G_c, G_p])
    G_T = -(MC @ JTh) @ G_theta
    G_T[:, off_cam:off_cam + n_c] += MC[:, :n_c]
    G_T[:, off_prj:off_prj + n_c] += MC[:, n_c:]

    blocks = [G_c, G_p, G_T] if not camera_fixed else [G_p, G_T]
    dnames = []
    if T_color_depth is not None:
        G_D = _depth_extrinsics_map(pose_cam, pnp, G_c, G_p, G_T, off_cam, off_prj, n_c,
                                    np.asarray(T_color_depth, np.float64), depth_scale_estimated, sigma_c, sigma_p)
        blocks.append(G_D)
        dnames = ["T_color_depth." + n for n in ("wx", "wy", "wz", "tx", "ty", "tz")] + (
            ["T_color_depth.s"] if depth_scale_estimated else [])
    G = np.vstack(blocks)
    # a pose's projector corners are its camera corners carried through a local homography
    # into the decoded code: an error of a camera corner reaches its projector corner as
    # H dz_c (H = d projector px / d camera px through the board's plane), and only the rest
    # is the projector corners' own noise
    H = _corner_transfer(pose_cam, pnp, camera, projector, T_proj_color)      # (n_c, n_c) block-diagonal 2x2
    carried = float(np.mean(np.sum(H * H, axis=0))) * sigma_c ** 2            # mean variance per coordinate
    sigma_own = float(np.sqrt(max(sigma_p ** 2 - carried, 0.25 * sigma_p ** 2)))
    G_cam = G[:, :off_prj].copy()
    G_cam[:, off_cam:off_cam + n_c] += G[:, off_prj:off_prj + n_c] @ H
    G_own = G[:, off_prj:]
    cov = sigma_c ** 2 * (G_cam @ G_cam.T) + sigma_own ** 2 * (G_own @ G_own.T)
    own = sigma_own
    cnames = ["camera." + n for n in ("fx", "fy", "cx", "cy")] + ["camera." + DIST_NAMES[k] for k in cfree]
    pnames = ["projector." + n for n in ("fx", "fy", "cx", "cy")] + ["projector." + DIST_NAMES[k] for k in pfree]
    names = ([] if camera_fixed else cnames) + pnames + ["T_proj_color." + n for n in T_NAMES] + dnames
    return ProcamCovariance(names, 0.5 * (cov + cov.T), sigma_c, sigma_p, len(cam_only), npose, bool(camera_fixed),
                            sigma_projector_own_px=own)


def _corner_transfer(pose_cam, pnp, camera: CameraModel, projector: CameraModel, T_proj_color) -> np.ndarray:
    """(n_c, n_c): d (projector px) / d (camera px) of every pose corner (2 x 2 blocks on the
    diagonal), through the board's plane: the camera pixel's ray meets the board, the point
    goes into the projector."""
    n_c = sum(2 * len(o) for o, _ in pose_cam)
    H = np.zeros((n_c, n_c))
    R_pc, t_pc = T_proj_color[:3, :3], T_proj_color[:3, 3]
    rp = cv2.Rodrigues(R_pc)[0]
    row = 0
    for (o, im), (r, t, *_rest) in zip(pose_cam, pnp):
        m, e = _board_plane(r, t)
        cols = []
        for du in ((0.5, 0.0), (0.0, 0.5)):
            qs = []
            for sgn in (1.0, -1.0):
                px = (im + sgn * np.asarray(du)).reshape(-1, 1, 2)
                xn = cv2.undistortPoints(px, camera.K, camera.dist).reshape(-1, 2)
                ray = np.c_[xn, np.ones(len(xn))]
                X = ray * (e / (ray @ m))[:, None]
                q, _ = cv2.projectPoints(X.reshape(-1, 1, 3), rp, t_pc, projector.K, projector.dist)
                qs.append(q.reshape(-1, 2))
            cols.append(qs[0] - qs[1])                       # per unit camera px (the step is 1 px in all)
        for j in range(len(o)):
            H[row + 2 * j:row + 2 * j + 2, row + 2 * j] = cols[0][j]
            H[row + 2 * j:row + 2 * j + 2, row + 2 * j + 1] = cols[1][j]
        row += 2 * len(o)
    return H


def _board_plane(r, t):
    R = cv2.Rodrigues(np.asarray(r, np.float64))[0]
    m = R[:, 2]
    return m, float(m @ np.asarray(t, np.float64).ravel())


def _depth_extrinsics_map(pose_cam, pnp, G_c, G_p, G_T, off_cam, off_prj, n_c, T_cd, with_scale, sigma_c,
                          sigma_p):
    """The linear map from the observations to (w, dt[, ds]) of the depth-to-colour estimate:
    each board's colour pose as :func:`calibration.depth_extrinsics.board_pose_color` solves
    it (its camera and projector corners, each weighted by its device's noise, the camera,
    projector and ``T_proj_color`` fixed), the depth planes fixed, the rigid motion (and
    scale) that keeps the depth planes on the moved colour planes in the least-squares sense
    (the board's corners as the plane's points)."""
    t_cd = T_cd[:3, 3]
    n_d = 7 if with_scale else 6
    wc, wp = 1.0 / max(sigma_c, 1e-9), 1.0 / max(sigma_p, 1e-9)
    rows_T, rows_z = [], []
    for (o, _), (r, t, Jp, Ji, row, m, Jpb, Jip, JpT) in zip(pose_cam, pnp):
        # the pose's linear dependence on the observations: dx = M (dz_k - J_theta dtheta - J_T dT)
        Jx = np.vstack([wc * Jp, wp * Jpb])
        M = np.linalg.pinv(Jx)
        Mc, Mp = M[:, :m] * wc, M[:, m:] * wp
        Gk = -(Mc @ Ji) @ G_c - (Mp @ Jip) @ G_p - (Mp @ JpT) @ G_T
        Gk[:, off_cam + row:off_cam + row + m] += Mc
        Gk[:, off_prj + row:off_prj + row + m] += Mp
        R = cv2.Rodrigues(r)[0]
        P = o @ R.T + t                                        # the corners in the colour frame
        mk, ek = _board_plane(r, t)
        # d (signed distance of P from the board plane) / d pose, by central differences
        Jpl = np.zeros((len(P), 6))
        x0 = np.r_[r, t]
        for j in range(6):
            h = 1e-6 * max(1.0, abs(x0[j]))
            xp, xm = x0.copy(), x0.copy()
            xp[j] += h
            xm[j] -= h
            mp, ep = _board_plane(xp[:3], xp[3:])
            mm, em = _board_plane(xm[:3], xm[3:])
            Jpl[:, j] = ((P @ mp - ep) - (P @ mm - em)) / (2 * h)
        # d (signed distance) / d (w, dt, ds) of the estimate moving the depth points
        JT = np.zeros((len(P), n_d))
        JT[:, 0:3] = np.cross(P - t_cd, mk)
        JT[:, 3:6] = mk
        if with_scale:
            JT[:, 6] = (P - t_cd) @ mk
        rows_T.append(JT)
        rows_z.append(Jpl @ Gk)                                 # the boards' planes moving with the observations
    # the estimate keeps the depth planes on the colour planes: JT d_theta_D + Jz dz = 0 (least squares)
    return -np.linalg.pinv(np.vstack(rows_T)) @ np.vstack(rows_z)


def projector_param_names(projector_model: str) -> list[str]:
    """The names of the projector's intrinsics and ``T_proj_color`` in a covariance."""
    return (["projector." + n for n in ("fx", "fy", "cx", "cy")]
            + ["projector." + DIST_NAMES[k] for k in PROJECTOR_FREE_DIST[projector_model]]
            + ["T_proj_color." + n for n in T_NAMES])


def projection_jacobian(P_color: np.ndarray, projector: CameraModel, T_proj_color: np.ndarray,
                        projector_model: str) -> tuple[np.ndarray, np.ndarray]:
    """Projector pixels of points ``P_color`` (N, 3) and the Jacobian (N, 2, n) of each by
    :func:`projector_param_names` (the order of a covariance's projector block)."""
    P = np.asarray(P_color, np.float64).reshape(-1, 1, 3)
    r = cv2.Rodrigues(np.asarray(T_proj_color, np.float64)[:3, :3])[0]
    t = np.asarray(T_proj_color, np.float64)[:3, 3]
    q, J = cv2.projectPoints(P, r, t, projector.K, projector.dist)
    J = np.asarray(J, np.float64)
    free = PROJECTOR_FREE_DIST[projector_model]
    Jn = np.concatenate([J[:, 6:10], J[:, [10 + k for k in free]], J[:, 0:6]], axis=1)
    return q.reshape(-1, 2), Jn.reshape(-1, 2, Jn.shape[1])


# --- from a calibration file ---------------------------------------------------------------

def model_fingerprint(cal) -> str:
    """A short hash of the models a covariance describes (camera, projector, ``T_proj_color``,
    ``T_color_depth``, to 1e-9): a stored covariance is used only for the same models (a
    re-registration or an edit makes it stale)."""
    import hashlib

    parts = [cal.camera.K, cal.camera.dist]
    if cal.projector is not None:
        parts += [cal.projector.K, cal.projector.dist, cal.T_proj_color]
    parts.append(cal.T_color_depth)
    data = np.concatenate([np.round(np.asarray(a, np.float64).ravel(), 9) for a in parts])
    return hashlib.sha256(data.tobytes()).hexdigest()[:16]


def _camera_only_views(cal, pose_names: set[str]):
    """(object_mm, image_px) of the calibration's camera-only views, the board's points from
    its spec (the estimated shape of the poses' points where they match)."""
    from calibration.boards import BoardSpec
    from calibration.detect import board_object_points

    obs = cal.observations or {}
    views = obs.get("camera_views") or []
    if not views or not obs.get("board"):
        return []
    nominal = board_object_points(BoardSpec.parse(obs["board"]))
    out = []
    for v in views:
        if v.get("name") in pose_names:
            continue
        ids = np.asarray(v.get("ids", []), int)
        img = np.asarray(v.get("image_px", []), np.float64).reshape(-1, 2)
        if len(ids) < 6 or len(ids) != len(img) or ids.max() >= len(nominal):
            continue
        out.append((nominal[ids], img))
    return out


def calibration_covariance(cal) -> ProcamCovariance | None:
    """The covariance of a :class:`calibration.calfile.Calibration`: the one stored in its
    optional top-level ``covariance`` field, else computed from its observations (the
    Gray-code poses and camera views the solve used); None when it has no projector or
    too few poses."""
    if cal.projector is None:
        return None
    stored = (cal.extra or {}).get("covariance")
    if stored is not None:
        try:
            cov = ProcamCovariance.from_json(stored)
        except (ValueError, KeyError, TypeError):
            cov = None
        if cov is not None and cov.fingerprint == model_fingerprint(cal):
            return cov
    from calibration.procam import ProcamPose

    obs = cal.observations or {}
    raw = obs.get("procam_poses") or []
    try:
        poses = [ProcamPose.from_json(p) for p in raw]
    except (KeyError, TypeError, ValueError):
        return None
    poses = [p for p in poses if len(p.object_mm) >= 6]
    if len(poses) < 3:
        return None
    model = ((cal.reports or {}).get("procam") or {}).get("projector_model") or _guess_model(cal.projector)
    views = _camera_only_views(cal, {p.name for p in poses})
    cam_rep = (cal.reports or {}).get("camera") or {}
    fixed = "rms_px" not in cam_rep           # factory intrinsics or another file's camera: taken as exact
    dep = (cal.reports or {}).get("depth_extrinsics") or {}
    estimated = bool(dep.get("accepted")) and (dep.get("used") or {}).get("T_color_depth") == "estimated"
    scale = estimated and (dep.get("used") or {}).get("depth_scale") == "estimated"
    cov = procam_covariance(cal.camera, cal.projector, cal.T_proj_color, poses, views, projector_model=model,
                            camera_fixed=fixed, T_color_depth=cal.T_color_depth if estimated else None,
                            depth_scale_estimated=scale)
    cov.fingerprint = model_fingerprint(cal)
    return cov


def _guess_model(projector: CameraModel) -> str:
    d = projector.dist
    if d.size >= 4 and np.any(d[2:4] != 0):
        return "standard"
    if d.size >= 5 and d[4] != 0:
        return "radial3"
    return "radial2"


def attach_covariance(cal) -> ProcamCovariance | None:
    """Compute the covariance and keep it in the calibration's optional top-level
    ``covariance`` field (written with the file; older apps keep it as an unknown field),
    with the fingerprint of the models it belongs to."""
    try:
        cov = calibration_covariance(cal)
    except (ValueError, np.linalg.LinAlgError, cv2.error):      # observations that do not fix it
        cov = None
    if cov is not None and np.all(np.isfinite(cov.cov)):
        cal.extra["covariance"] = cov.to_json()
        return cov
    cal.extra.pop("covariance", None)
    return None
