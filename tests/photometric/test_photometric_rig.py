"""``omnisurface evaluate --photometric`` on the virtual rig at a quarter of its resolution,
and the rig's ``--albedo`` textures."""

import contextlib
import io
import json

import cv2
import numpy as np
import pytest

from app.cli.main import main


def _run(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def patches_quarter():
    rc, out, _ = _run(["evaluate", "--photometric", "--truth-calibration", "--surface", "plane", "--albedo", "patches",
                       "--scale", "0.25", "--realism", "ideal", "--json"])
    assert rc == 0
    return json.loads(out)


def test_photometric_evaluate_on_patches_meets_the_targets(patches_quarter):
    r = patches_quarter
    # the coloured sheets make the projected grey uneven; compensated it is nearly flat
    assert r["cov_before"] > 0.15            # measured 0.171
    assert r["cov_after"] < 0.032            # measured 0.0217
    # the chart's colours: better than halved (measured 17.1 -> 5.3)
    assert r["delta_e_before"] > 15.0
    assert r["delta_e_after"] < 7.0
    assert r["delta_e_after"] < 0.5 * r["delta_e_before"]
    # the clipping rule gives up the sheets' deepest channels (measured 18 %)
    assert 12.0 < r["clipped_pct"] < 24.0
    assert r["model"]["clip_rule"] == "global brightness scaling"
    assert r["surface"] == "plane+patches" and r["resolution_scale"] == 0.25
    assert r["extra_ms"] > 0.0 and r["remap_ms"] > 0.0


def test_photometric_albedo_image_file_and_refusals(tmp_path):
    from app.sim.albedo import load_albedo

    img = np.zeros((20, 40, 3), np.uint8)
    img[:, :20] = (255, 0, 0)          # left half blue (BGR), right half mid grey
    img[:, 20:] = (128, 128, 128)
    path = tmp_path / "print.png"
    cv2.imwrite(str(path), img)
    alb = load_albedo(str(path), width_mm=400.0)    # 10 mm per pixel, centred
    a = alb(np.array([-150.0, 150.0, 300.0]), np.array([0.0, 0.0, 0.0]))
    assert a[0] == pytest.approx([1.0, 0.0, 0.0], abs=1e-6)                  # linear reflectance
    assert a[1] == pytest.approx([(128 / 255) ** 2.2] * 3, abs=1e-4)          # sRGB-like, linearized
    assert a[2] == pytest.approx([0.5, 0.5, 0.5])                            # beyond the print
    # an unknown name or a missing file: one line, before any rig is built
    rc, _, err = _run(["evaluate", "--photometric", "--truth-calibration", "--albedo", "marble"])
    assert rc == 2
    assert err.strip().splitlines() == ["omnisurface: error: unknown albedo 'marble': use one of wood, poster, "
                                        "patches or an image file (.png)"]
    rc, _, err = _run(["evaluate", "--photometric", "--truth-calibration", "--albedo", str(tmp_path / "no.png")])
    assert rc == 2
    assert err.strip().splitlines() == [f"omnisurface: error: albedo image not found: {tmp_path / 'no.png'}"]
