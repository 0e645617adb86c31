"""A robot program in another process places an arrow through the API; on the virtual
rig its tip lands on the TRUE (wavy) surface where the robot asked, and an update is
followed within 2 depth frames."""

import json
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from app.api.service import ApiService, rig_target
from app.warp.geometry import invert_T, transform

REPO = Path(__file__).resolve().parents[2]
SCALE = 0.5          # projector 960 x 540: about 0.45 mm per projector pixel on the surface
TIP_BOUND_MM = 1.5   # the bound

ROBOT = textwrap.dedent("""
    import json, sys
    from app.api.client import OmnisurfaceClient
    omni = OmnisurfaceClient(sys.argv[1], client_id="arm")
    for line in sys.stdin:                      # one command per line from the test: x y rotation
        x, y, rot = map(float, line.split())
        r = omni.put_symbol("path", kind="arrow", position_mm=[x, y], size_mm=80, rotation_deg=rot,
                            color="#00ff00")
        print(json.dumps(r), flush=True)
""")


@pytest.fixture(scope="module")
def live():
    rig, area, target = rig_target("wavy", SCALE, seed=4)
    pipeline = target.pipeline
    svc = ApiService(target)
    pipeline.start()
    url = svc.start("127.0.0.1", 0)
    yield rig, area, pipeline, svc, url
    svc.stop()
    pipeline.stop()


def landed_tip(rig, area, frame, rotation_deg):
    """Where the arrow's tip lands on the true surface, in the plane frame: the lit
    projector pixels cast by the rig's own ray caster, the extreme one along the arrow."""
    vv, uu = np.nonzero(frame[..., 1] > 127)
    Pw = rig.truth.projector_points(uu.astype(np.float64), vv.astype(np.float64))
    xy = transform(invert_T(rig.config.T_world_color @ area.T_color_plane), Pw)[:, :2]
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    a = np.radians(rotation_deg)
    d, n = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])
    s = xy @ d
    near = s > s.max() - 1.0                     # the lit pixels within 1 mm of the extreme
    return s.max() * d + float(np.median(xy[near] @ n)) * n


def wait_shown(pipeline, svc, version, timeout_s=20.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        t = svc.target
        if t.shown_version is not None and t.shown_version >= version and pipeline.frames >= t.shown_since_frame:
            return t.shown_since_frame, pipeline.last_frame.copy()
        time.sleep(0.01)
    raise AssertionError(f"version {version} not shown within {timeout_s} s")


def test_robot_arrow_tip_lands_within_bound_and_follows_updates(live):
    rig, area, pipeline, svc, url = live
    W, H = area.size_mm
    robot = subprocess.Popen([sys.executable, "-c", ROBOT, url], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                             text=True, cwd=REPO)
    errors, lags = [], []
    try:
        for x, y, rot in [(0.45 * W, 0.5 * H, 20.0), (0.6 * W, 0.35 * H, 135.0), (0.3 * W, 0.7 * H, -60.0)]:
            robot.stdin.write(f"{x} {y} {rot}\n")
            robot.stdin.flush()
            ack = json.loads(robot.stdout.readline())
            since, frame = wait_shown(pipeline, svc, ack["version"])
            lags.append(since - ack["frame"])
            a = np.radians(rot)
            want = np.array([x, y]) + 40.0 * np.array([np.cos(a), np.sin(a)])
            errors.append(float(np.linalg.norm(landed_tip(rig, area, frame, rot) - want)))
    finally:
        robot.stdin.close()
        robot.wait(10)
    print(f"\narrow tip errors (mm): {[round(e, 2) for e in errors]}; frames from ack to shown: {lags}")
    assert max(errors) < TIP_BOUND_MM
    assert max(lags) <= 2
