"""The picture in docs/robot-api.md: a robot scene placed through the API, as the
virtual rig's colour camera sees it on the wavy surface, with the plane frame and a
registered robot frame drawn in.

Run: .venv/bin/python tools/robot_api_figure.py [--out docs/images/robot-api.jpg] [--scale 0.5]
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.api.client import OmnisurfaceClient  # noqa: E402
from app.api.service import ApiService, rig_target  # noqa: E402


def axes(img, cal, T_color_frame, length, labels, origin_label):
    P = np.array([[0, 0, 0], [length, 0, 0], [0, length, 0], [0, 0, length]], np.float64)
    Pc = P @ T_color_frame[:3, :3].T + T_color_frame[:3, 3]
    uv, _ = cv2.projectPoints(Pc, np.zeros(3), np.zeros(3), cal.camera.K, cal.camera.dist)
    uv = uv.reshape(-1, 2)
    o = tuple(np.round(uv[0]).astype(int))
    for k, (col, lab) in enumerate(zip([(60, 60, 255), (60, 220, 60), (255, 140, 40)], labels)):
        q = tuple(np.round(uv[k + 1]).astype(int))
        cv2.arrowedLine(img, o, q, (0, 0, 0), 6, cv2.LINE_AA, tipLength=0.12)
        cv2.arrowedLine(img, o, q, col, 3, cv2.LINE_AA, tipLength=0.12)
        cv2.putText(img, lab, (q[0] + 6, q[1] + 6), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 0, 0), 4, cv2.LINE_AA)
        cv2.putText(img, lab, (q[0] + 6, q[1] + 6), cv2.FONT_HERSHEY_SIMPLEX, 0.8, col, 2, cv2.LINE_AA)
    cv2.putText(img, origin_label, (o[0] - 40, o[1] + 30), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 0, 0), 4, cv2.LINE_AA)
    cv2.putText(img, origin_label, (o[0] - 40, o[1] + 30), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2,
                cv2.LINE_AA)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/images/robot-api.jpg"))
    ap.add_argument("--scale", type=float, default=0.5)
    args = ap.parse_args(argv)
    rig, area, target = rig_target("wavy", args.scale, seed=3)
    cal, pipe = target.calibration, target.pipeline
    svc = ApiService(target)
    url = svc.start("127.0.0.1", 0)
    W, H = area.size_mm
    omni = OmnisurfaceClient(url, client_id="arm-1")
    # a robot base beside the area, its x along the plane's -y (turned by -90 degrees)
    a = math.radians(-90)
    T = np.eye(4)
    T[:3, :3] = [[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]]
    T[:3, 3] = [W * 0.5, H + 60.0, 0.0]
    omni.set_robot_frame(T)
    omni.replace_scene({
        "zone": {"kind": "polygon", "points_mm": [[0.62 * W, 0.12 * H], [0.95 * W, 0.12 * H], [0.95 * W, 0.6 * H],
                                                  [0.62 * W, 0.6 * H]], "filled": True, "color": "#c00000"},
        "stop": {"kind": "stop", "position_mm": [0.785 * W, 0.36 * H], "size_mm": 50, "color": "#ffffff"},
        "path": {"kind": "arrow", "position_mm": [0.3 * W, 0.45 * H], "size_mm": 110, "rotation_deg": 25,
                 "color": "#00ff40"},
        "part": {"kind": "polygon", "points_mm": [[0.08 * W, 0.7 * H], [0.3 * W, 0.7 * H], [0.3 * W, 0.9 * H],
                                                  [0.16 * W, 0.95 * H], [0.08 * W, 0.9 * H]], "line_mm": 3,
                 "color": "#ffd000"},
        "pick": {"kind": "target", "position_mm": [0.19 * W, 0.82 * H], "size_mm": 25, "color": "#ffd000"},
        "say": {"kind": "text", "text": "PICKING THIS PART", "position_mm": [0.3 * W, 0.17 * H], "size_mm": 12,
                "color": "#ffffff"},
    })
    for _ in range(4):
        pipe.step()
    svc.refresh()
    for _ in range(3):
        pipe.step()
    img = rig.camera.read().color.copy()
    svc.stop()
    Tcp = area.T_color_plane
    axes(img, cal, Tcp, 80.0, ["x", "y", "z"], "plane")
    axes(img, cal, Tcp @ T, 60.0, ["x", "y", "z"], "robot")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(args.out.stem + ".tmp" + args.out.suffix)
    cv2.imwrite(str(tmp), img, [cv2.IMWRITE_JPEG_QUALITY, 88])
    tmp.replace(args.out)
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
