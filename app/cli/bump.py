"""``omnisurface sim bump``: knock the virtual rig's projector during Live; the calibration
health monitor's detection, its estimate of the shift, and the quick re-registration
(:mod:`app.bench.bump`; docs/health.md)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from app.cli.common import add_realism_arguments, fail, finite_float, nonempty, rig_scale, seed_int

#: the keys the issue asks for, in the order printed
KEYS = ("detected_after_s", "estimated_shift_mm", "true_shift_mm", "false_alarms", "quick_s", "rmse_before_mm",
        "rmse_after_bump_mm", "rmse_after_quick_mm")


def register(sim_sub) -> None:
    p = sim_sub.add_parser("bump", help="knock the projector during Live: detection, shift, quick re-registration")
    p.add_argument("--rotate-deg", type=finite_float(-5.0, 5.0), default=0.2, metavar="D",
                   help="turn the projector by D degrees about its x axis (default 0.2)")
    p.add_argument("--translate-mm", type=finite_float(-50.0, 50.0), default=0.0, metavar="T",
                   help="move the projector by T mm along its x axis (default 0)")
    p.add_argument("--still-s", type=finite_float(1.0, 3600.0), default=60.0, metavar="S",
                   help="simulated seconds of still Live before the knock, where every flag is a false alarm "
                        "(default 60; 600 for the issue's ten minutes)")
    p.add_argument("--surface", type=nonempty, default="wavy", help="plane, wavy, corner, floor, boxes (default wavy)")
    p.add_argument("--scale", type=rig_scale, default=0.5, help="resolution factor of the virtual rig (default 0.5)")
    p.add_argument("--seed", type=seed_int, default=0, help="random seed of the rig's frames")
    p.add_argument("--check-hz", type=finite_float(0.5, 30.0), default=4.0, metavar="HZ",
                   help="the monitor's checks per simulated second (default 4)")
    p.add_argument("--calib", type=Path, default=None, metavar="FILE.json",
                   help="the calibration under test (default: the rig's exact calibration)")
    p.add_argument("--no-accuracy", action="store_true", help="skip the three landing-error evaluations")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    add_realism_arguments(p)


def dispatch(args) -> int:
    from app.bench.bump import run_bump_bench

    def say(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    cal = None
    if args.calib is not None:
        from calibration.calfile import CalibrationFileError, load_calibration

        try:
            cal = load_calibration(args.calib)
        except CalibrationFileError as exc:
            return fail(str(exc))
        if cal.projector is None:
            return fail(f"{args.calib}: a camera-only calibration (no projector) cannot project")
    try:
        res = run_bump_bench(rotate_deg=args.rotate_deg, translate_mm=args.translate_mm, still_s=args.still_s,
                             surface=args.surface, scale=args.scale, seed=args.seed, realism=args.realism,
                             device_seed=args.device_seed, calib=cal, check_hz=args.check_hz,
                             evaluate_accuracy=not args.no_accuracy, rig_overrides=args.rig_config.overrides,
                             progress=say)
    except (ValueError, RuntimeError, OSError) as exc:
        return fail(str(exc))
    if args.json:
        print(json.dumps(res))
    else:
        for k in KEYS + tuple(k for k in res if k not in KEYS and k != "events"):
            if k in res:
                print(f"{k:22s} {res[k]}")
    return 0
