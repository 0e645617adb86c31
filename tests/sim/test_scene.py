"""Surfaces, ray casting, boards, determinism and the device seams of the virtual rig."""

import cv2
import numpy as np
import pytest

from app.devices import FrameSource, ProjectorOutput
from app.sim import Lighting, VirtualRig, builtin, from_callable, from_heightmap, load_surface, make_rig
from app.sim.geometry import make_T, rot_xyz_deg
from app.sim.raycast import cast_surface

SMALL = 0.25


def _wavy_formula(x, y):
    # the documented built-in wavy wall, written out independently
    return 20.0 * np.sin(2 * np.pi * x / 170.0 + 0.4) + 7.0 * np.sin(2 * np.pi * y / 230.0 + 1.1)


def test_builtin_wavy_is_the_documented_formula():
    x, y = np.meshgrid(np.linspace(-300, 300, 61), np.linspace(-200, 200, 41))
    np.testing.assert_allclose(builtin("wavy").h(x, y), _wavy_formula(x, y), atol=1e-12)


@pytest.mark.parametrize("name", ["wavy", "corner", "boxes"])
def test_raycast_finds_the_first_hit_within_0_01_mm(name):
    surf = builtin(name)
    rng = np.random.default_rng(1)
    o = np.array([-60.0, -30.0, 500.0])
    target = np.c_[rng.uniform(-250, 250, 300), rng.uniform(-160, 160, 300), np.zeros(300)]
    d = target - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t = cast_surface(surf, o, d)
    assert np.all(np.isfinite(t))
    P = o + t[:, None] * d
    gap = P[:, 2] - surf.h(P[:, 0], P[:, 1])
    # on a step edge the hit is on the vertical wall: there, check the jump is straddled
    wall = np.abs(gap) > 0.01
    if name != "boxes":
        assert not wall.any(), f"max |z - h| = {np.abs(gap).max():.4f} mm"
    for i in np.nonzero(wall)[0]:
        before = P[i] - 0.01 * d[i]
        after = P[i] + 0.01 * d[i]
        assert before[2] > surf.h(before[0], before[1]) and after[2] <= surf.h(after[0], after[1]) + 1e-9
    # brute force: no earlier crossing on a 0.05 mm grid along each ray
    ts = np.arange(300.0, 1.0, -0.05)[::-1]
    for i in range(0, 300, 7):
        pts = o + np.outer(ts[ts < t[i] - 0.02], d[i])
        assert np.all(pts[:, 2] > surf.h(pts[:, 0], pts[:, 1])), f"ray {i} crosses earlier"


def test_heightmap_and_callable_give_the_frames_of_the_builtin(tmp_path):
    ref = make_rig("wavy", SMALL, 3)
    cfg = ref.config
    spacing = 1.0
    xs = np.arange(-800, 800 + spacing, spacing)  # wider than the depth camera's view
    ys = np.arange(-550, 550 + spacing, spacing)
    X, Y = np.meshgrid(xs, ys)
    path = tmp_path / "wavy.npy"
    np.save(path, _wavy_formula(X, Y).astype(np.float32))
    from_file = VirtualRig(load_surface(str(path), spacing), cfg)
    from_fn = VirtualRig(from_callable(_wavy_formula, albedo=builtin("wavy").albedo), cfg)
    from_file.surface.albedo = builtin("wavy").albedo
    d_ref = ref.truth.depth_mm()
    for other, tol in ((from_fn, 0.01), (from_file, 0.05)):
        d = other.truth.depth_mm()
        # where the sensor measures (at grazing rays, beyond its limit, the 0.003 mm
        # interpolation error of a 1 mm map is magnified along the ray)
        both = ref.truth.depth_valid() & (d > 0)
        assert both.mean() > 0.95
        assert np.abs(d - d_ref)[both].max() < tol
        # validity is a threshold (grazing angle, shadow): pixels right at it may flip
        assert (other.truth.depth_valid() == ref.truth.depth_valid()).mean() > 0.999
    f_ref = ref.camera.read()
    for other in (from_fn, from_file):
        f = other.camera.read()
        diff = np.abs(f.color.astype(int) - f_ref.color.astype(int))
        assert diff.mean() < 0.05 and diff.max() <= 2
        same = (f.depth_raw == f_ref.depth_raw).mean()
        assert same > 0.995


def test_heightmap_beyond_its_edge_is_the_base_plane():
    surf = from_heightmap(np.full((11, 21), 7.0, np.float32), spacing_mm=10.0)
    # 21 columns span x in [-100, 100], 11 rows span y in [-50, 50]
    assert surf.h(np.array([0.0, 99.0, 0.0]), np.array([0.0, 0.0, 49.0])).tolist() == [7.0, 7.0, 7.0]
    assert surf.h(np.array([115.0, 0.0]), np.array([0.0, 65.0])).tolist() == [0.0, 0.0]


def test_bad_surfaces_are_refused_with_a_reason(tmp_path):
    with pytest.raises(ValueError, match="unknown surface"):
        load_surface("sphere")
    np.save(tmp_path / "h.npy", np.zeros((4, 4), np.float32))
    with pytest.raises(ValueError, match="spacing"):
        load_surface(str(tmp_path / "h.npy"))
    np.save(tmp_path / "bad.npy", np.full((4, 4), np.nan, np.float32))
    with pytest.raises(ValueError, match="NaN"):
        load_surface(str(tmp_path / "bad.npy"), 1.0)


def test_same_seed_same_frames_different_seed_different_noise():
    def frames(seed):
        rig = make_rig("floor", SMALL, seed)
        return [rig.camera.read() for _ in range(2)]

    a, b, c = frames(5), frames(5), frames(6)
    for fa, fb, fc in zip(a, b, c):
        np.testing.assert_array_equal(fa.color, fb.color)
        np.testing.assert_array_equal(fa.depth_raw, fb.depth_raw)
        assert not np.array_equal(fa.color, fc.color)
        assert not np.array_equal(fa.depth_raw, fc.depth_raw)
    # consecutive frames differ in noise only
    assert not np.array_equal(a[0].depth_raw, a[1].depth_raw)
    assert np.abs(a[0].color.astype(int) - a[1].color.astype(int)).mean() < 3


@pytest.mark.parametrize("spec", ["chess:9x6:25", "charuco:5x7:30:22:DICT_6X6_250"])
def test_rendered_board_is_found_where_the_truth_says(spec):
    rig = make_rig("plane", 0.5)
    rig.place_board(spec, make_T(rot_xyz_deg(180 + 20, 12, 4), [-110.0, 70.0, 160.0]))
    gray = cv2.cvtColor(rig.camera.read().color, cv2.COLOR_BGR2GRAY)
    truth = rig.truth.board_corners_px()
    if spec.startswith("chess"):
        ok, corners = cv2.findChessboardCornersSB(gray, (9, 6), flags=cv2.CALIB_CB_ACCURACY)
        assert ok
        found = corners.reshape(-1, 2)
        if np.linalg.norm(found[0] - truth[0]) > np.linalg.norm(found[0] - truth[-1]):
            found = found[::-1]  # the detector may start from the other end
        err = np.linalg.norm(found - truth, axis=1)
    else:
        board = cv2.aruco.CharucoBoard((5, 7), 30.0, 22.0, cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250))
        corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(gray)
        assert ids is not None and len(ids) == 24
        err = np.linalg.norm(corners.reshape(-1, 2) - truth[ids.ravel()], axis=1)
    assert np.median(err) < 0.1 and err.max() < 0.3, f"corner errors median {np.median(err):.3f} max {err.max():.3f} px"


def test_board_occludes_the_surface_in_depth():
    rig = make_rig("plane", SMALL, noise_free=True)
    before = rig.truth.depth_mm()
    rig.place_board("chess:9x6:25", make_T(rot_xyz_deg(180, 0, 0), [-100.0, -60.0, 100.0]))
    after = rig.truth.depth_mm()
    closer = (after > 0) & (before - after > 90)
    assert closer.mean() > 0.05  # the board, 100 mm above the plane, shows up nearer


def test_virtual_devices_implement_the_seams():
    rig = make_rig("plane", SMALL)
    assert isinstance(rig.camera, FrameSource)
    assert isinstance(rig.projector, ProjectorOutput)
    f = rig.camera.read()
    cw, ch = rig.camera.color_model.size
    dw, dh = rig.camera.depth_model.size
    assert f.color.shape == (ch, cw, 3) and f.color.dtype == np.uint8
    assert f.depth_raw.shape == (dh, dw) and f.depth_raw.dtype == np.uint16
    assert f.depth_mm.dtype == np.float32
    np.testing.assert_allclose(f.depth_mm, f.depth_raw * rig.camera.depth_unit_mm)
    g = rig.camera.read()
    assert g.color_frame_number == f.color_frame_number + 1
    assert g.depth_timestamp_ms - f.depth_timestamp_ms == pytest.approx(1000 / rig.config.fps)
    np.testing.assert_allclose(rig.camera.T_color_depth, rig.config.T_color_depth)
    with pytest.raises(ValueError, match="projector image must be uint8"):
        rig.projector.show(np.zeros((10, 10), np.uint8))


@pytest.mark.parametrize("latency", [0, 2])
def test_projected_image_appears_after_the_projector_latency(latency):
    rig = make_rig("plane", SMALL, noise_free=True, projector_latency_frames=latency)
    pw, ph = rig.projector.size
    dark = rig.camera.read().color.mean()
    rig.projector.show(np.full((ph, pw), 255, np.uint8))
    means = [rig.camera.read().color.mean() for _ in range(latency + 2)]
    lit = [m > dark + 20 for m in means]
    assert lit == [False] * latency + [True, True]


def test_auto_exposure_adapts_and_can_be_locked():
    rig = make_rig("plane", SMALL, lighting=Lighting(auto_exposure=True))
    pw, ph = rig.projector.size
    rig.projector.show(np.full((ph, pw), 255, np.uint8))
    e0 = rig.camera.exposure
    for _ in range(3):
        rig.camera.read()
    assert rig.camera.exposure < e0  # a bright scene lowers the exposure
    rig.camera.set_auto_exposure(False, exposure=1.0)
    a = rig.camera.read().color.mean()
    rig.projector.blank()
    rig.camera.read()
    rig.projector.show(np.full((ph, pw), 255, np.uint8))
    b = rig.camera.read().color.mean()
    assert rig.camera.exposure == 1.0 and abs(a - b) < 0.5


@pytest.mark.parametrize("surface", ["wavy", "floor"])
def test_grey_and_colour_paths_render_the_same_grey_image(surface):
    # a grey image on a scene of one tint takes a one-plane shortcut; it must equal
    # the full three-plane rendering of the same image given as BGR
    rig = make_rig(surface, SMALL, noise_free=True)
    pw, ph = rig.projector.size
    grey = (np.indices((ph, pw)).sum(axis=0) % 7 * 36).astype(np.uint8)
    a = rig.render_color(grey).astype(int)
    b = rig.render_color(np.dstack([grey] * 3)).astype(int)
    assert np.abs(a - b).max() <= 1
    # the wavy wall has one tint (shortcut taken); the floor's planks do not
    assert (rig._color_geom["tint"] is None) == (surface == "floor")


def test_a_board_pose_recomputes_only_what_it_changes_and_gets_the_same_frame():
    spec = "chess:9x6:18"
    T = make_T(rot_xyz_deg(180 + 25, -15, 10), [-60.0, 20.0, 120.0])
    rig = make_rig("boxes", SMALL, noise_free=True)
    rig.camera.read()                               # board-free geometry cached
    rig.place_board(spec, T)
    partial = rig.render_color(np.full(rig.projector.size[::-1], 255, np.uint8))
    # reference: every sub-sample recomputed from scratch with the board in the scene
    hs, ws = rig._color_rays().shape[:2]
    rig._apply_board = lambda g, rect: rig._fill_color_geometry(g, (0, hs, 0, ws))
    rig.set_board(rig.board)
    full = rig.render_color(np.full(rig.projector.size[::-1], 255, np.uint8))
    assert rig._color_geom["kind"].max() == 2  # the board is in view
    np.testing.assert_array_equal(partial, full)


def test_an_albedo_image_paints_the_surface():
    from app.sim import albedo_from_image

    img = np.zeros((200, 300, 3), np.uint8)
    img[:, :150] = (255, 255, 255)   # left half white (x < 0), right half black, 2 mm per pixel
    a = albedo_from_image(img, 2.0, outside=(0.5, 0.5, 0.5))
    vals = a(np.array([-100.0, 100.0, 400.0]), np.array([0.0, 0.0, 0.0]))
    np.testing.assert_allclose(vals, [[1, 1, 1], [0, 0, 0], [0.5, 0.5, 0.5]], atol=1e-6)
    surf = builtin("plane")
    surf.albedo = a
    rig = make_rig(surf, SMALL, noise_free=True)
    pw, ph = rig.projector.size
    frame = rig.render_color(np.full((ph, pw), 255, np.uint8)).astype(float)
    # the camera sees the white half of the footprint bright and the black half dark
    u = rig.truth.color_pixels(np.array([[-60.0, 0, 0], [60.0, 0, 0]]))
    (ul, vl), (ur, vr) = np.round(u).astype(int)
    assert frame[vl, ul].mean() > 150 and frame[vr, ur].mean() < 20
    with pytest.raises(ValueError, match="albedo image must be"):
        albedo_from_image(np.zeros((4,), np.uint8), 1.0)
