"""Render the picture of the virtual rig used in the README and docs/virtual-rig.md.

Run: .venv/bin/python tools/make_rig_picture.py docs/images/virtual-rig.jpg
"""

import sys

import cv2
import numpy as np

from app.sim import make_rig
from app.sim.geometry import make_T, rot_xyz_deg
from app.viz import depth_false_colour, grid_pattern


def panel(surface, board=None):
    rig = make_rig(surface, seed=1)
    if board:
        rig.place_board(board, make_T(rot_xyz_deg(180 + 25, 10, 5), [-100.0, 60.0, 110.0]))
    w, h = rig.projector.size
    rig.projector.show(grid_pattern((w, h)))
    f = rig.camera.read()
    color = cv2.resize(f.color, (640, 360), interpolation=cv2.INTER_AREA)
    depth = depth_false_colour(f.depth_mm)
    depth = cv2.resize(depth, (round(depth.shape[1] * 360 / depth.shape[0]), 360), interpolation=cv2.INTER_AREA)
    label = f"{surface}" + (f" + {board}" if board else "")
    cv2.putText(color, label, (12, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2, cv2.LINE_AA)
    return np.hstack([color, depth])


if __name__ == "__main__":
    rows = [panel("wavy"), panel("boxes", "chess:9x6:25")]
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows]
    cv2.imwrite(sys.argv[1], np.vstack(rows), [cv2.IMWRITE_JPEG_QUALITY, 88])
