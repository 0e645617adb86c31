"""Helpers for the device tests: small virtual rigs and their expected frames
(a plain module, not a conftest, so that it shadows no other folder's conftest; the
test modules import the fixtures they use)."""

import numpy as np
import pytest

from app.sim import make_rig as make_virtual_rig
from app.sim.geometry import make_T, rot_xyz_deg

SCALE = 0.25
N_FRAMES = 4
# a clearly non-trivial depth -> colour rotation, so a transposed or inverted matrix shows
T_COLOR_DEPTH = make_T(rot_xyz_deg(2.0, -3.0, 1.5), [14.7, 0.4, 1.3])


def make_rig(depth_unit_mm=1.0, seed=5, T_color_depth=T_COLOR_DEPTH, noise=True):
    return make_virtual_rig("wavy", SCALE, seed, noise_free=not noise, depth_unit_mm=depth_unit_mm,
                            T_color_depth=T_color_depth.copy())


def expected_frames(n=N_FRAMES, **kw):
    """What the rig renders: a fresh rig with the same seed gives the same frames."""
    rig = make_rig(**kw)
    return rig, [rig.camera.read() for _ in range(n)]


@pytest.fixture(scope="session")
def rig_recording(tmp_path_factory):
    """A recording of ``make_rig()``'s first ``N_FRAMES`` frame sets, made through librealsense."""
    from app.devices.realsense.record import export_rig_recording

    path = tmp_path_factory.mktemp("rec") / "rig.db3"
    export_rig_recording(make_rig(), path, N_FRAMES)
    return path


@pytest.fixture(scope="session")
def rig_recording_01mm(tmp_path_factory):
    """Two noise-free frame sets in depth units of 0.1 mm."""
    from app.devices.realsense.record import export_rig_recording

    path = tmp_path_factory.mktemp("rec01") / "rig_01mm.db3"
    export_rig_recording(make_rig(depth_unit_mm=0.1, noise=False), path, 2)
    return path


def surface_residual_mm(rig, Z_color):
    """Height of colour-frame depth points above the rig's true surface (mm), through
    OpenCV's own undistortion of the colour pixels."""
    import cv2

    from app.sim.geometry import apply_T

    H, W = Z_color.shape
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    m = Z_color > 0
    pts = np.stack([u[m], v[m]], 1).astype(np.float64).reshape(-1, 1, 2)
    n = cv2.undistortPoints(pts, rig.config.color.K, rig.config.color.dist).reshape(-1, 2)
    P = np.c_[n * Z_color[m][:, None], Z_color[m]]
    Pw = apply_T(rig.config.T_world_color, P)
    return Pw[:, 2] - rig.surface.h(Pw[:, 0], Pw[:, 1]), m
