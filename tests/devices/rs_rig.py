"""Helpers for the device tests: small virtual rigs and their expected frames
(a plain module, not a conftest, so that it shadows no other folder's conftest; the
test modules import the fixtures they use)."""

from pathlib import Path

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


N12 = 12


@pytest.fixture(scope="session")
def rig12(tmp_path_factory):
    """12 frame sets of ``make_rig()`` through librealsense's recorder: long enough that
    damage in its middle leaves frames on both sides."""
    from app.devices.realsense.record import export_rig_recording

    path = tmp_path_factory.mktemp("rig12") / "rig12.db3"
    export_rig_recording(make_rig(), path, N12)
    return path


@pytest.fixture(scope="session")
def rig_depth_only(tmp_path_factory):
    """``make_rig()``'s first 3 frames, depth alone (no colour stream)."""
    from app.devices.realsense.record import export_rig_recording

    path = tmp_path_factory.mktemp("depth_only") / "depth_only.db3"
    export_rig_recording(make_rig(), path, 3, color=False)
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


#: ../shared/data beside the repository (as tests/conftest.py's shared_data)
SHARED_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
REAL_BAG = "realsense-d435-bag-librealsense/single_depth_color_640x480.bag"


@pytest.fixture(scope="session")
def real_bag():
    """librealsense's own recording of a real D435 (../shared/data; skipped where absent)."""
    path = SHARED_DATA / REAL_BAG
    if not path.is_file():
        pytest.skip(f"{REAL_BAG} not in ../shared/data (relative to the repository)")
    return path


def write_rosbag1_frames(real_bag, out, n, period_ns=166_666_667):
    """A rosbag1 recording of ``n`` depth + colour frame sets in librealsense's layout,
    written with rosbags from the real bag: its device, streams and options as they are,
    then its first depth frame and its colour frame ``n`` times, frame numbers and stamps
    counting up (depth 169, 170, ...; colour 162, 163, ...), one frame set per ``period_ns``.
    Chunks of about 300 kB hold a frame or two each, so damage can hit one in the middle."""
    from rosbags.rosbag1 import Reader, Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    with Reader(real_bag) as r:
        conns = list(r.connections)
        for c in conns:
            ts.register(get_types_from_msg(c.msgdef.data, c.msgtype))
        msgs = list(r.messages())
    depth = [m for m in msgs if "Depth_0/image" in m[0].topic]
    depth = depth[:1 + sum(1 for m in depth[1:] if "metadata" in m[0].topic and m[1] == depth[0][1])]
    color = [m for m in msgs if "Color_0/image" in m[0].topic]
    with Writer(out) as w:
        w.chunk_threshold = 300_000
        cm = {c.id: w.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest) for c in conns}
        for c, t, raw in msgs:
            if "/image/" not in c.topic:
                w.write(cm[c.id], t, raw)
        for k in range(n):
            for group in (depth, color):
                for c, t, raw in group:
                    m = ts.deserialize_ros1(raw, c.msgtype)
                    if c.msgtype == "sensor_msgs/msg/Image":
                        m.header.seq += k
                        ns = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec + k * period_ns
                        m.header.stamp.sec, m.header.stamp.nanosec = divmod(ns, 1_000_000_000)
                    elif m.key == "Frame Counter":
                        m.value = str(int(m.value) + k)
                    w.write(cm[c.id], t + k * period_ns, ts.serialize_ros1(m, c.msgtype))
    return out


def without_index(src, dst):
    """``src`` as its recorder leaves it when it is stopped before closing the file: the
    index (connections and chunk infos at the end) missing, ``index_pos`` 0."""
    import struct

    raw = bytearray(src.read_bytes())
    at = raw.index(b"index_pos=", 0, 4096) + len(b"index_pos=")
    index_pos = struct.unpack_from("<Q", raw, at)[0]
    struct.pack_into("<Q", raw, at, 0)
    dst.write_bytes(bytes(raw[:index_pos]))
    return dst


def hand_calibration(src, distance_mm=1200.0):
    """A calibration for frame source ``src`` made by hand (not by the code under test): its
    own device and models, a 640x360 projector 60 mm beside the colour camera looking the
    same way, and a 800 x 500 mm projection area facing the camera ``distance_mm`` away."""
    from app.surface.area import ProjectionArea
    from calibration.calfile import Calibration
    from calibration.models import CameraModel

    proj = CameraModel(K=np.array([[420.0, 0, 320], [0, 420.0, 180], [0, 0, 1]]), dist=np.zeros(5), size=(640, 360),
                       name="projector")
    T_proj_color = np.eye(4)
    T_proj_color[0, 3] = -60.0
    cal = Calibration(camera=src.color_model, projector=proj, T_proj_color=T_proj_color, depth=src.depth_model,
                      T_color_depth=src.T_color_depth, depth_unit_mm=src.depth_unit_mm,
                      device=src.identity.to_json())
    T = np.eye(4)      # plane x right, y up, z towards the camera; origin at the area's bottom-left
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [-400.0, 250.0, distance_mm]
    cal.set_projection_area(ProjectionArea(T_color_plane=T, size_mm=(800.0, 500.0)))
    return cal


class Sink:
    """A projector output that keeps the last frame."""

    def __init__(self, size=(640, 360)):
        self.size = size
        self.last = None

    def show(self, image):
        self.last = image


def assert_librealsense_refuses(path, match: str) -> None:
    """librealsense's own playback refuses the recording at ``path`` with an error matching
    ``match`` (what the app's source must then work around)."""
    from app.devices.realsense._loader import load_pyrealsense2

    rs = load_pyrealsense2()
    cfg = rs.config()
    cfg.enable_device_from_file(str(path), repeat_playback=False)
    with pytest.raises(RuntimeError, match=match):
        cfg.resolve(rs.pipeline_wrapper(rs.pipeline()))
