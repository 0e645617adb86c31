"""The ``omnisurface`` command line, run as a user runs it."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

from app import __version__

REPO = Path(__file__).resolve().parents[2]


def omni(*args):
    return subprocess.run([sys.executable, "-m", "app.cli.main", *args], cwd=REPO, capture_output=True, text=True)


def test_version():
    r = omni("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"omnisurface {__version__}"


def test_sim_render_writes_frames_and_truth_and_refuses_to_overwrite(tmp_path):
    out = tmp_path / "render"
    r = omni("sim", "render", "--surface", "wavy", "--scale", "0.25", "--seed", "4", "--out", str(out))
    assert r.returncode == 0, r.stderr
    color = cv2.imread(str(out / "color.png"), cv2.IMREAD_UNCHANGED)
    depth = cv2.imread(str(out / "depth_mm.png"), cv2.IMREAD_UNCHANGED)
    truth = json.loads((out / "truth.json").read_text())
    assert color.shape == (180, 320, 3) and color.dtype == np.uint8
    assert depth.shape == (120, 212) and depth.dtype == np.uint16
    assert truth["surface"] == "wavy" and truth["render"]["seed"] == 4
    valid = depth > 0
    # the wavy wall is 0.5 m away and waves by +-27 mm
    assert 0.9 < valid.mean() and 400 < np.median(depth[valid]) < 600
    lo, hi = truth["render"]["depth_range_mm"]
    assert depth[valid].min() == round(lo) and depth[valid].max() == round(hi)
    assert len(truth["T_proj_color"]) == 4 and truth["projector"]["size"] == [480, 270]
    again = omni("sim", "render", "--surface", "wavy", "--scale", "0.25", "--out", str(out))
    assert again.returncode == 2 and "would overwrite" in again.stderr and "--overwrite" in again.stderr
    assert json.loads((out / "truth.json").read_text())["render"]["seed"] == 4  # untouched


def test_sim_render_heightmap_needs_its_spacing(tmp_path):
    np.save(tmp_path / "h.npy", np.zeros((10, 10), np.float32))
    r = omni("sim", "render", "--surface", str(tmp_path / "h.npy"), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "--spacing" in r.stderr and "Traceback" not in r.stderr
    r = omni("sim", "render", "--surface", "moon", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "unknown surface" in r.stderr
