"""The robot scene without a network: TTL, heartbeats, atomic replacement, limits, drawing, robot frame."""

import base64
import math

import cv2
import numpy as np
import pytest

from app.api.robot_frame import check_rigid, fit_rigid, mark_positions
from app.api.scene import RobotScene, prepare
from app.api.schema import LIMITS, RequestError
from app.warp import ContentGrid

GRID = ContentGrid.for_area((300.0, 200.0), 2.0)


def arrow(x=100.0, y=80.0, **kw):
    return {"kind": "arrow", "position_mm": [x, y], "size_mm": 60.0, **kw}


def lit(img, xy_mm):
    u, v = np.round(GRID.plane_to_px(np.asarray(xy_mm, float))).astype(int)
    return int(img[v, u].max())


def test_ttl_expires_at_its_time_and_says_so():
    s = RobotScene()
    s.put("a", arrow(ttl_s=2.0), "robot", now=10.0)
    s.put("b", arrow(), "robot", now=10.0)
    assert s.tick(11.99) == []
    ev = s.tick(12.0)
    assert ev == [{"type": "symbol_expired", "id": "a", "owner": "robot", "reason": "ttl"}]
    assert set(s.specs()) == {"b"}


def test_heartbeat_loss_removes_only_that_clients_symbols():
    s = RobotScene()
    s.heartbeat("arm", now=0.0, timeout_s=1.0)
    s.put("a1", arrow(), "arm", now=0.0)
    s.put("a2", arrow(), "arm", now=0.0)
    s.put("o1", arrow(), "operator", now=0.0)
    s.heartbeat("arm", now=0.9)
    assert s.tick(1.5) == []                      # 0.6 s since the last beat
    ev = s.tick(2.0)
    assert len(ev) == 1 and ev[0]["type"] == "client_lost" and sorted(ev[0]["removed"]) == ["a1", "a2"]
    assert set(s.specs()) == {"o1"}
    assert s.tick(10.0) == []                     # once


def test_replace_is_all_or_nothing():
    s = RobotScene()
    s.replace({"a": arrow(), "b": arrow(50, 50)}, "r", 0.0)
    v = s.version
    bad = {"c": arrow(), "d": {"kind": "image", "position_mm": [0, 0], "image_base64": "iVBORw0KGgoAAAA"}}
    with pytest.raises(RequestError, match="symbols.d: image_base64"):
        s.replace(bad, "r", 0.0)
    assert set(s.specs()) == {"a", "b"} and s.version == v


def test_symbol_count_is_bounded():
    s = RobotScene()
    s.replace({f"s{i}": arrow() for i in range(LIMITS["symbols"])}, "r", 0.0)
    with pytest.raises(RequestError) as e:
        s.put("one-more", arrow(), "r", 0.0)
    assert e.value.status == 409
    s.put("s0", arrow(1, 1), "r", 0.0)            # replacing one is fine


def test_arrow_is_drawn_where_it_is_placed_and_rotated():
    s = RobotScene()
    s.put("a", arrow(150, 100, rotation_deg=90, color="#00ff00"), "r", 0.0)
    img = s.render(GRID, 0.0)
    assert tuple(img[int(round(GRID.plane_to_px(np.array([150.0, 100.0]))[1])),
                     int(round(GRID.plane_to_px(np.array([150.0, 100.0]))[0]))]) == (0, 255, 0)
    # pointing +y (rotated 90 deg): the tip 30 mm above the centre, nothing 30 mm to the right
    assert lit(img, (150, 128)) == 255 and lit(img, (150, 133)) == 0
    assert lit(img, (178, 100)) == 0
    assert prepare(arrow(150, 100, rotation_deg=90)).tip_mm == pytest.approx([150, 130])


def test_shapes_far_outside_the_area_cost_nothing_and_break_nothing():
    s = RobotScene()
    s.put("huge", {"kind": "stop", "position_mm": [9000, -9000], "size_mm": 5000}, "r", 0.0)
    s.put("tiny", {"kind": "text", "text": "x", "position_mm": [10, 10], "size_mm": 0.01}, "r", 0.0)
    s.put("big-text", {"kind": "text", "text": "W" * 200, "position_mm": [0, 100], "size_mm": 500}, "r", 0.0)
    img = s.render(GRID, 0.0)
    assert img.shape == (400, 600, 3) and s.draw_errors == []
    assert img[:, :, 0].mean() > 50               # the big text covers much of the area


def test_blink_alternates_and_steady_symbols_stay():
    s = RobotScene()
    s.put("steady", arrow(60, 60), "r", 0.0)
    s.put("blink", arrow(200, 120, blink_hz=2.0), "r", 0.0)
    on, off = s.render(GRID, 0.1), s.render(GRID, 0.35)
    assert lit(on, (200, 120)) == 255 and lit(off, (200, 120)) == 0
    assert lit(on, (60, 60)) == lit(off, (60, 60)) == 255
    assert s.blink_key(0.1) == ("blink",) and s.blink_key(0.35) == ()


def test_polygon_zone_and_outline():
    s = RobotScene()
    s.put("zone", {"kind": "polygon", "points_mm": [[20, 20], [120, 20], [120, 90], [20, 90]], "filled": True,
                   "color": "#ff0000"}, "r", 0.0)
    s.put("part", {"kind": "polygon", "points_mm": [[180, 40], [260, 40], [260, 160], [180, 160]], "line_mm": 4},
          "r", 0.0)
    img = s.render(GRID, 0.0)
    assert tuple(img[GRID.size_px[1] - 1 - 110, 140]) == (0, 0, 255)      # inside the zone: red (BGR)
    assert lit(img, (220, 100)) == 0 and lit(img, (180, 100)) == 255 and lit(img, (186, 100)) == 0


def test_image_symbol_and_background_image():
    tile = np.zeros((20, 40, 3), np.uint8)
    tile[:, :20] = (255, 0, 0)
    ok, png = cv2.imencode(".png", tile)
    b64 = base64.b64encode(png.tobytes()).decode()
    s = RobotScene()
    s.put("img", {"kind": "image", "image_base64": b64, "position_mm": [150, 100], "size_mm": 80}, "r", 0.0)
    img = s.render(GRID, 0.0)
    # left half blue, right half black; width given: aspect kept (80 x 40 mm)
    assert tuple(img[200, 300 - 40]) == (255, 0, 0)
    assert lit(img, (130, 100 + 18)) == 255 and lit(img, (130, 100 + 23)) == 0
    assert lit(img, (150 - 38, 100)) == 255 and lit(img, (150 - 43, 100)) == 0
    # a background image fills the area (contain: 2:1 tile in a 3:2 area) under the symbols
    s.set_image(tile)
    bg = s.render(GRID, 0.0)
    assert tuple(bg[200, 10]) == (255, 0, 0) and tuple(bg[200, 590]) == (0, 0, 0)
    assert tuple(bg[5, 10]) == (0, 0, 0)          # letterbox bar above the 600 x 300 px image


def test_a_png_header_claiming_a_huge_image_is_refused_before_decoding():
    ok, png = cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))
    raw = bytearray(png.tobytes())
    raw[16:20] = (100000).to_bytes(4, "big")
    raw[20:24] = (100000).to_bytes(4, "big")
    with pytest.raises(RequestError, match="more than the limit") as e:
        prepare({"kind": "image", "position_mm": [0, 0], "image_base64": base64.b64encode(bytes(raw)).decode()})
    assert e.value.status == 413


def test_robot_frame_positions_and_rotations_map_to_the_plane():
    a = math.radians(30)
    T = np.eye(4)
    T[:3, :3] = [[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]]
    T[:3, 3] = [100, 50, -700]
    s = RobotScene(T_plane_robot=T)
    p = prepare({"kind": "arrow", "position_mm": [10, 0, 700], "rotation_deg": 15, "frame": "robot"}, T)
    assert p.center_mm == pytest.approx([100 + 10 * math.cos(a), 50 + 10 * math.sin(a)])
    assert p.rotation_deg == pytest.approx(45)
    with pytest.raises(RequestError, match="registered robot frame"):
        RobotScene().put("x", {"kind": "arrow", "position_mm": [0, 0], "frame": "robot"}, "r", 0.0)
    s.put("x", {"kind": "arrow", "position_mm": [0, 0], "frame": "robot"}, "r", 0.0)


def test_fit_rigid_recovers_a_known_transform_and_refuses_a_line():
    rng = np.random.default_rng(3)
    A = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    A *= np.sign(np.linalg.det(A))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = A, [300, -20, 850]
    plane = np.c_[mark_positions((340, 210), 5), rng.normal(0, 5, 5)]
    robot = (plane - T[:3, 3]) @ A                       # robot = T^-1 plane
    Tf, res = fit_rigid(robot + rng.normal(0, 0.1, robot.shape), plane)
    assert np.abs(Tf[:3, :3] - A).max() < 2e-3 and np.abs(Tf[:3, 3] - T[:3, 3]).max() < 1.0
    assert res.max() < 0.5
    check_rigid(Tf)
    with pytest.raises(ValueError, match="line"):
        fit_rigid(robot[:3] * [1, 0, 0], np.c_[np.arange(3) * 50.0, np.zeros((3, 2))])


def test_a_scene_too_heavy_to_draw_is_refused_whole():
    s = RobotScene(grid=GRID)
    heavy = {f"t{i}": {"kind": "text", "text": "W" * 200, "position_mm": [150, 100], "size_mm": 500}
             for i in range(40)}
    with pytest.raises(RequestError, match="times over") as e:
        s.replace(heavy, "r", 0.0)
    assert e.value.status == 409 and len(s) == 0
    from app.api.scene import DRAW_BUDGET_AREAS
    for i in range(int(DRAW_BUDGET_AREAS)):           # as many area-filling symbols as the budget says fit
        s.put(f"big{i}", {"kind": "stop", "position_mm": [150, 100], "size_mm": 5000}, "r", 0.0)
    with pytest.raises(RequestError, match="times over"):
        s.put("one-more", {"kind": "stop", "position_mm": [150, 100], "size_mm": 5000}, "r", 0.0)


@pytest.mark.parametrize("kind", ["arrow", "stop", "target", "outline", "text"])
def test_a_symbol_placed_by_the_operator_or_a_robot_is_the_same_pixels(kind):
    """One renderer: the operator's Symbol in a SymbolScene and the robot API's symbol in the
    plane frame (same position, size, rotation, colour) draw identical pixels."""
    from app.content import Symbol, SymbolScene
    grid = ContentGrid.for_area((300.0, 200.0), 3.7)          # a scale that is not a round number
    text = "Pick 3 gy" if kind == "text" else ""
    cases = [((120.3, 85.7), 60.0, 0.0), ((41.0, 150.2), (80.0, 35.0), 37.0), ((295.0, 5.0), 90.0, -121.5),
             ((150.0, 100.0), 5.0, 200.0), ((-20.0, 210.0), 400.0, 12.0)]    # small, partly outside, huge
    if kind == "text":
        cases = [(p, s if np.isscalar(s) else s[1], r) for p, s, r in cases]
    for pos, size, rot in cases:
        operator = SymbolScene([Symbol(kind, pos, size, rot, (40, 200, 255), text)]).render(grid)
        spec = {"kind": kind, "position_mm": list(pos), "size_mm": size if np.isscalar(size) else list(size),
                "rotation_deg": rot, "color": "#ffc828"}
        if text:
            spec["text"] = text
        s = RobotScene(grid=grid)
        s.put("x", spec, "r", 0.0)
        robot = s.render(grid, 0.0)
        assert operator.max() > 0, (pos, size, rot)
        assert np.array_equal(operator, robot), (kind, pos, size, rot)
