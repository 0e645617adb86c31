"""``omnisurface area``: the projection-area step without the GUI.

It projects white and black, finds the footprint, fits the reference plane and picks
the correction rectangle (:func:`app.surface.area.detect_projection_area`, the same
function the GUI's Projection area step runs), then writes the calibration with its
``projection_area`` to a new file. With the virtual rig (``--rig sim``) the rig's own
projector shows the patterns, so no screen is needed. A real camera's projector is a
screen, which this command does not open: it says so and names the GUI's step. A
recording cannot project at all.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from app.cli.common import (add_realism_arguments, check_out_file, fail, finite_float, nonempty, rig_scale,
                            save_with_fallback, seed_int, spacing_mm)


def register(sub) -> None:
    p = sub.add_parser("area", help="the projection-area step without the GUI")
    add_area_args(p)


def add_area_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--calib", type=Path, required=True, metavar="IN.json",
                   help="a camera + projector calibration (omnisurface sim calibrate, calibrate procam, the GUI)")
    p.add_argument("--rig", type=nonempty, default="sim", metavar="sim|realsense[:SERIAL]|bag:FILE",
                   help="the camera; only the virtual rig (sim, the default) projects without a screen")
    p.add_argument("--surface", type=nonempty, default="wavy",
                   help="virtual rig: plane, wavy, corner, floor, boxes or a .npy")
    p.add_argument("--spacing", type=spacing_mm, default=None, metavar="MM", help="virtual rig: .npy grid spacing")
    p.add_argument("--sim-scale", type=rig_scale, default=1.0, metavar="F",
                   help="virtual rig resolution factor (the calibration's)")
    p.add_argument("--seed", type=seed_int, default=0, help="virtual rig: random seed")
    add_realism_arguments(p)
    p.add_argument("--projector-screen", default=None, metavar="INDEX|NAME",
                   help="a real camera's projector screen (not available headless: use the GUI's step)")
    p.add_argument("--aspect", type=finite_float(0.1, 10), default=None, metavar="W/H",
                   help="the correction area's width / height (default 1.6, the paper's 400 x 250 mm)")
    p.add_argument("--out", type=Path, required=True, metavar="OUT.json",
                   help="the calibration with the projection area (written atomically)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace OUT if it exists (the old file is kept as OUT.json.YYYYMMDD-HHMMSS.bak)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def area_summary(area) -> dict:
    """What the command prints of a :class:`~app.surface.area.ProjectionArea`."""
    rep = area.report
    fit = rep.get("plane_fit", {})
    return {"size_mm": [round(area.size_mm[0], 1), round(area.size_mm[1], 1)],
            "plane_fit_rms_mm": fit.get("rms_mm"), "plane_fit_points": fit.get("n_points"),
            "valid_depth_fraction": rep.get("valid_depth_fraction"),
            "cross_check_max_mm": rep.get("cross_check_max_mm"), "cross_check_ok": rep.get("cross_check_ok"),
            "warning": rep.get("warning")}


def summary_lines(s: dict) -> list[str]:
    """The summary as lines for a person."""
    w, h = s["size_mm"]
    vf = s["valid_depth_fraction"]
    cc = s["cross_check_max_mm"]
    return [f"correction area {w:.0f} x {h:.0f} mm",
            f"  plane fit RMS {s['plane_fit_rms_mm']:.2f} mm over {s['plane_fit_points']} depth points",
            "  valid depth " + ("-" if vf is None else f"{100 * vf:.1f} %") + " of the footprint",
            "  corner cross-check " + ("-" if cc is None else f"{cc:.1f} mm")
            + (" (ok)" if s["cross_check_ok"] else " (FAILED: recalibrate)")]


def _say(msg: str) -> None:
    print(f"omnisurface area: {msg}", file=sys.stderr, flush=True)


def run(args) -> int:
    from app.devices.spec import RigSpec
    from app.io import check_writable
    from app.rigs.match import calibration_mismatch, compare_device, device_mismatch
    from app.rigs.open import open_rig
    from app.surface.area import DEFAULT_ASPECT, AreaDetectionError, check_devices, detect_projection_area
    from app.sim import load_surface, rig_config
    from calibration.calfile import load_calibration, save_calibration

    t0 = time.perf_counter()
    try:
        spec = RigSpec.parse(args.rig)
        cal = load_calibration(args.calib)
        check_out_file(args.out, "calibration.json")
        check_writable([args.out], args.overwrite)
    except (ValueError, FileExistsError) as exc:       # CalibrationFileError is a ValueError
        return fail(str(exc))
    if cal.projector is None:
        return fail(f"{args.calib} has no projector calibration: calibrate the projector first "
                    "(omnisurface sim calibrate, calibrate procam, or the GUI)")
    if args.aspect is not None and not args.aspect > 0:
        return fail(f"--aspect must be a positive number, got {args.aspect:g}")
    if spec.kind == "bag":
        return fail("a recording cannot project the area step's white and black: run it with the camera and "
                    "its projector, or on the virtual rig (--rig sim)")
    if spec.kind == "realsense":
        screen = f" --projector-screen {args.projector_screen}" if args.projector_screen else \
            " --projector-screen INDEX|NAME"
        return fail(f"with a real camera the projector is a screen, which this command does not open: run the "
                    f"GUI's Projection area step (omnisurface --rig {args.rig} --calib {args.calib}{screen})")
    if args.projector_screen is not None:
        _say("warning: --projector-screen is not used with the virtual rig (its own projector shows the patterns)")
    try:
        surface = load_surface(args.surface, args.spacing)
    except ValueError as exc:
        return fail(str(exc))
    _say(f"opening the virtual rig ({surface.name}, scale {args.sim_scale:g})")
    try:
        rig = open_rig(spec, surface=surface, scale=args.sim_scale, seed=args.seed, fallback=False,
                       sim_config=rig_config(1.0, args.seed, realism=args.realism, device_seed=args.device_seed,
                                             **args.rig_config.overrides))
    except (ValueError, OSError, RuntimeError) as exc:
        return fail(str(exc))
    try:
        why = calibration_mismatch(cal, rig.source)          # another serial or resolution, both named
        if why:
            return fail(f"{why} (a --sim-scale mismatch?)" if "resolution" in why else why)
        ident = getattr(rig.source, "identity", None)
        if compare_device(cal.device, ident) == "unrecorded":
            _say(f"warning: {device_mismatch(cal.device, ident)}")
        try:
            check_devices(cal, rig.source, rig.projector)
        except AreaDetectionError as exc:
            return fail(f"{exc} (a --sim-scale mismatch?)" if " px" in str(exc) else str(exc))
        _say("projecting white and black, reading depth, fitting the plane and the correction area")
        try:
            area = detect_projection_area(rig.source, rig.projector, cal, aspect=args.aspect or DEFAULT_ASPECT)
        except AreaDetectionError as exc:
            return fail(f"the projection area was not found: {exc}")
    finally:
        rig.source.close()
    cal.set_projection_area(area)
    from app.accuracy.uncertainty import uncertainty_report

    try:                       # the predicted landing error over the new area (docs/uncertainty.md)
        cal.reports["uncertainty"] = uncertainty_report(cal, area)
    except ValueError:
        cal.reports.pop("uncertainty", None)
    # atomic; the input's other fields (cal.extra) kept; beside it or in the temp folder if that fails
    out, why = save_with_fallback(lambda path: save_calibration(cal, path), args.out)
    s = area_summary(area)
    s["predicted_rmse_mm"] = (cal.reports.get("uncertainty") or {}).get("predicted_rmse_mm")
    if s["warning"]:
        _say(f"warning: {s['warning']}")
    if args.json:
        print(json.dumps({**s, "out": str(out), "seconds": round(time.perf_counter() - t0, 1)}))
        return fail(why) if why else 0
    for line in summary_lines(s):
        print(line)
    if s["predicted_rmse_mm"] is not None:
        print(f"  predicted landing error {s['predicted_rmse_mm']:.2f} mm RMS (docs/uncertainty.md)")
    print(f"wrote {out}")
    return fail(why) if why else 0
