"""Print the virtual rig's physics figures quoted in docs/virtual-rig.md.

Run: .venv/bin/python tools/rig_figures.py
"""

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "sim"))

import test_physics as tp  # noqa: E402  (the tests' own independent expectations)

from app.sim import VirtualRig, make_rig  # noqa: E402

rig = make_rig("plane", 0.5, noise_free=True, depth_unit_mm=0.02)
cfg = rig.config
depth = rig.render_depth() * cfg.depth_unit_mm
exact = rig.truth.depth_mm()
v = depth > 0
print(f"noise-free plane, depth vs exact: max {np.abs(depth - exact)[v].max():.4f} mm")
for scale in (0.5, 1.0):
    f, p = tp.dot_centroids(scale)
    print(f"dot centroid error at scale {scale}: max {np.linalg.norm(f - p, axis=1).max():.4f} px")
for D in (500.0, 1000.0):
    c = tp.straight_down_config(D)
    r = VirtualRig("plane", c)
    z = r.render_depth() * c.depth_unit_mm
    t = r.truth.depth_mm()
    ok = z > 0
    model = D ** 2 * c.depth_noise.subpixel / (c.depth.K[0, 0] * c.baseline_mm)
    print(f"depth sigma at {D:.0f} mm: measured {(z - t)[ok].std():.3f} mm, model {model:.3f} mm, "
          f"ratio {(z - t)[ok].std() / model:.3f}")
