"""Command line of the surface / warp engine: ``evaluate``, ``bench``, ``demo``.

Registered by :mod:`app.cli.main` (``register(subparsers)``, ``dispatch(args)``)."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from app.cli.common import (add_albedo_argument, add_realism_arguments, check_out_dir, check_out_file, fail,
                            finite_float, int_in, nonempty, positive_int, print_result, rig_scale, seed_int,
                            spacing_mm)

COMMANDS = ("evaluate", "bench", "demo")


def register(sub) -> None:
    e = sub.add_parser("evaluate", help="landing error (mm) of the pre-warp on the virtual rig")
    src = e.add_mutually_exclusive_group(required=True)
    src.add_argument("--calib", type=Path, metavar="FILE.json", help="the calibration under test")
    src.add_argument("--truth-calibration", action="store_true",
                     help="use the virtual rig's exact calibration (the error floor of the warp itself)")
    e.add_argument("--surface", type=nonempty, default="wavy",
                   help="plane, wavy, corner, floor, boxes, or a .npy height map (mm)")
    e.add_argument("--spacing", type=spacing_mm, default=None, metavar="MM", help="grid spacing of a .npy height map")
    e.add_argument("--method", choices=("geometric", "paper"), default="geometric",
                   help="the pre-warp: geometric (exact rays onto the surface, default) or the paper's")
    e.add_argument("--points", type=int_in(1, 10000), default=40, help="number of target points (default 40)")
    e.add_argument("--seed", type=seed_int, default=0, help="seed of the rig's noise and of the targets")
    e.add_argument("--scale", type=rig_scale, default=1.0,
                   help="resolution factor of the virtual rig (must match the calibration; default 1)")
    e.add_argument("--view", default=None, metavar="X,Y,Z",
                   help="perspective viewing model: the eye in the plane frame (mm); default orthographic")
    e.add_argument("--plot", type=Path, default=None, metavar="PNG", help="write the paper's Fig. 7 plot here")
    e.add_argument("--overwrite", action="store_true", help="replace an existing plot file")
    e.add_argument("--json", action="store_true", help="print one JSON object (default: a readable summary)")
    e.add_argument("--photometric", action="store_true",
                   help="measure the photometric compensation instead: grey uniformity and chart colour error, "
                        "without and with it (docs/photometric.md)")
    add_albedo_argument(e)
    add_realism_arguments(e)

    b = sub.add_parser("bench", help="time the live path (refine + warp map + remap)")
    b.add_argument("--frames", type=positive_int, default=10000,
                   help="frames timed (default 10000, also the RSS window)")
    b.add_argument("--method", choices=("geometric", "paper"), default="geometric",
                   help="the pre-warp: geometric (exact rays onto the surface, default) or the paper's")
    b.add_argument("--surface", type=nonempty, default="wavy",
                   help="plane, wavy, corner, floor, boxes, or a .npy height map (default wavy)")
    b.add_argument("--threads", type=int_in(1, 1024), default=None, help="OpenCV threads (default: OpenCV's choice)")
    b.add_argument("--full-depth", action="store_true",
                   help="refine the whole depth frame, not only the part the projector's rays can cross")
    b.add_argument("--json", action="store_true", help="print one JSON object")
    b.add_argument("--gui", action="store_true",
                   help="the operator GUI's Live instead: input and painted fps, camera-to-window latency, GUI "
                        "stalls (omnisurface bench --gui [--fps 90] [--seconds 20] [--scale 1] [--runs N] "
                        "[--threads] [--json]; ui/bench_gui.py)")
    add_realism_arguments(b)

    d = sub.add_parser("demo", help="headless demo on the virtual rig, with pictures")
    d.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder for the pictures and report.json")
    d.add_argument("--surface", type=nonempty, default="wavy",
                   help="plane, wavy, corner, floor, boxes, or a .npy height map (default wavy)")
    d.add_argument("--seconds", type=finite_float(0, 86400, lo_open=True), default=3.0,
                   help="how long the live pipeline runs (default 3)")
    d.add_argument("--scale", type=rig_scale, default=1.0, help="resolution factor of the virtual rig (default 1)")
    dsrc = d.add_mutually_exclusive_group()
    dsrc.add_argument("--truth-calibration", action="store_true",
                      help="use the rig's exact calibration instead of calibrating it")
    dsrc.add_argument("--calib", type=Path, default=None, metavar="FILE.json",
                      help="use this calibration (e.g. from omnisurface sim calibrate) instead of calibrating")
    d.add_argument("--overwrite", action="store_true", help="replace files already in DIR")
    add_realism_arguments(d)


def dispatch(args) -> int:
    if args.command == "evaluate":
        return cmd_evaluate(args)
    if args.command == "bench":
        return cmd_bench(args)
    if args.command == "demo":
        return cmd_demo(args)
    raise ValueError(f"not a surface command: {args.command}")


def _rig_config(args, cal):
    from app.sim import rig_config

    cfg = rig_config(args.scale, args.seed, realism=args.realism, device_seed=args.device_seed,
                     **args.rig_config.overrides)
    if tuple(cal.projector.size) != tuple(cfg.projector.size):
        raise ValueError(f"the calibration's projector is {cal.projector.size[0]}x{cal.projector.size[1]} px, the "
                         f"virtual rig's at --scale {args.scale:g} is {cfg.projector.size[0]}x{cfg.projector.size[1]}"
                         " px: pass the --scale the calibration was made at")
    return cfg


def cmd_evaluate(args) -> int:
    from app.accuracy.evaluate import evaluate, exaggeration_for, fig7_plot, summary_lines
    from app.io import atomic_write_png, check_writable
    from app.sim import load_surface
    from app.warp import Perspective
    from calibration.calfile import CalibrationFileError, load_calibration

    if args.points < 1:
        return fail("--points must be at least 1")
    try:
        surface = load_surface(args.surface, args.spacing)
        if args.albedo is not None:
            from app.sim.albedo import with_albedo

            surface = with_albedo(surface, args.albedo, args.albedo_width)
    except ValueError as exc:
        return fail(str(exc))
    if args.photometric and (args.plot is not None or args.view or args.method != "geometric"):
        return fail("--photometric takes none of --plot, --view, --method paper")
    if args.truth_calibration:
        from app.sim import make_rig

        cal = make_rig(surface, args.scale, args.seed, realism=args.realism, device_seed=args.device_seed,
                       **args.rig_config.overrides).truth.calibration()
    else:
        try:
            cal = load_calibration(args.calib)
        except CalibrationFileError as exc:
            return fail(str(exc))
        if cal.projector is None:
            return fail(f"{args.calib} is a camera-only calibration (no projector): evaluate needs a camera + "
                        "projector calibration (omnisurface sim calibrate, calibrate procam, or the GUI)")
    view = None
    if args.view:
        try:
            eye = tuple(float(v) for v in args.view.split(","))
            if not all(math.isfinite(v) and abs(v) <= 1e5 for v in eye):
                raise ValueError(f"each coordinate must be a finite number of mm within 100 m, got {args.view}")
            view = Perspective(eye)
        except ValueError as exc:
            return fail(f"--view: expected X,Y,Z in mm with Z > 0 ({exc})")
    if args.plot is not None:
        try:
            check_out_file(args.plot, "fig7.png")
            check_writable([args.plot], args.overwrite)
        except (ValueError, FileExistsError) as exc:
            return fail(str(exc))
    if args.photometric:
        return _evaluate_photometric(args, cal, surface)
    try:
        cfg = _rig_config(args, cal)
        res = evaluate(cal, surface, method=args.method, points=args.points, seed=args.seed, config=cfg, view=view,
                       progress=lambda m: print(m + " ...", file=sys.stderr))
    except ValueError as exc:
        return fail(str(exc))
    except RuntimeError as exc:        # AreaDetectionError and friends
        return fail(str(exc))
    s = res.summary
    if args.plot is not None:
        title = (f"{s['surface']}, {s['method']}: RMSE {s['rmse_mm']:.2f} mm, mean {s['mean_mm']:.2f} mm, "
                 f"max {s['max_mm']:.2f} mm, n = {s['n']}") if s["n"] else f"{s['surface']}: no dot found"
        k = exaggeration_for(res.targets_mm, res.landed_mm, res.size_mm)
        atomic_write_png(args.plot, fig7_plot(res.targets_mm, res.landed_mm, res.size_mm, title=title, exaggerate=k))
        s["plot"] = str(args.plot)
        s["plot_error_exaggeration"] = k
    return _print_summary(s, args.json, summary_lines)


def _print_summary(s: dict, as_json: bool, summary_lines) -> int:
    """One JSON object, or the readable summary lines of ``s``."""
    if as_json:
        print(json.dumps(s))
    else:
        for line in summary_lines(s):
            print(line)
    return 0


def _evaluate_photometric(args, cal, surface) -> int:
    from app.accuracy.photometric import evaluate_photometric, summary_lines
    from app.photometric.model import PhotometricError

    try:
        cfg = _rig_config(args, cal)
        s = evaluate_photometric(cal, surface, config=cfg, seed=args.seed,
                                 progress=lambda m: print(m + " ...", file=sys.stderr))
    except (ValueError, RuntimeError, PhotometricError) as exc:
        return fail(str(exc))
    return _print_summary(s, args.json, summary_lines)


def cmd_bench(args) -> int:
    from app.bench.live import run_bench

    if args.gui:      # (the omnisurface command runs it: ui.launcher; the core has no Qt)
        return fail("bench --gui runs the Qt GUI: start it with the omnisurface command")

    if args.frames < 1:
        return fail("--frames must be at least 1")
    res = run_bench(frames=args.frames, surface=args.surface, method=args.method, threads=args.threads,
                    crop_depth=not args.full_depth, realism=args.realism, device_seed=args.device_seed,
                    rig_overrides=args.rig_config.overrides,
                    progress=lambda m: print(m, file=sys.stderr))

    print_result(res, args.json)
    return 0


def cmd_demo(args) -> int:
    from app.accuracy.demo import DEMO_FILES, run_demo
    from app.io import check_writable

    try:
        check_out_dir(args.out)
        check_writable([args.out / n for n in DEMO_FILES], args.overwrite)
    except (ValueError, FileExistsError) as exc:
        return fail(str(exc))
    if args.seconds <= 0:
        return fail("--seconds must be positive")
    cal = None
    if args.calib is not None:
        from calibration.calfile import CalibrationFileError, load_calibration
        try:
            cal = load_calibration(args.calib)
        except CalibrationFileError as exc:
            return fail(str(exc))
    try:
        report = run_demo(args.out, surface=args.surface, seconds=args.seconds, scale=args.scale,
                          truth_calibration=args.truth_calibration, calibration=cal,
                          calibration_path=str(args.calib) if args.calib else None,
                          realism=args.realism, device_seed=args.device_seed,
                          rig_overrides=args.rig_config.overrides, progress=lambda m: print(m, file=sys.stderr))
    except (ValueError, RuntimeError) as exc:
        return fail(str(exc))
    for n in DEMO_FILES:
        print(args.out / n)
    ev = report["evaluation"]
    fps = report["live"]["fps"]
    if ev["n"]:
        print(f"geometric RMSE {ev['rmse_mm']:.3f} mm ({ev['error_pct']:.3f} % of the area's diagonal), max "
              f"{ev['max_mm']:.3f} mm over {ev['n']} targets; live "
              + (f"{fps:.1f} fps" if fps else f"{report['live']['frames']} frame(s)"), file=sys.stderr)
    return 0
