"""``omnisurface calibrate camera|procam`` and ``omnisurface sim calibrate``."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from app import __version__
from app.cli.common import (add_realism_arguments, board_spec, check_out_file, fail, finite_float, nonempty,
                            int_in, positive_int, rig_scale, save_with_fallback, seed_int, size_wxh, spacing_mm)

#: the projector sizes ``--projector`` takes (px per side)
PROJECTOR_SIDE = (16, 16384)


def register(sub, sim_sub) -> None:
    cal = sub.add_parser("calibrate", help="calibrate camera or camera + projector from images")
    cal_sub = cal.add_subparsers(dest="calibrate_command", metavar="COMMAND", title="commands")
    c = cal_sub.add_parser("camera", help="camera intrinsics from board images")
    c.add_argument("--images", type=Path, required=True, metavar="DIR", help="folder of board images")
    c.add_argument("--board", type=board_spec, required=True, metavar="SPEC",
                   help="chess:COLSxROWS:SQUARE_MM (inner corners) or charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT")
    c.add_argument("--model", default="standard", choices=["standard", "rational"],
                   help="distortion model: standard = k1 k2 p1 p2 k3, rational = + k4 k5 k6")
    c.add_argument("--out", type=Path, required=True, metavar="FILE.json",
                   help="the calibration file to write (an existing one is kept as a dated .bak)")
    c.add_argument("--json", action="store_true", help="print one JSON object instead of a summary")
    c.add_argument("--corners", default="saddle", choices=["saddle", "classic"],
                   help="corner refinement: the saddle-point fit (default: a third lower RMS on real images than "
                        "classic, drops covered corners) or OpenCV's cornerSubPix alone (classic)")

    p = cal_sub.add_parser("procam", help="camera + projector from Gray code captures of a board")
    p.add_argument("--captures", type=Path, required=True, metavar="DIR",
                   help="one folder per board pose, each with the camera images in pattern order "
                        "(Gray code pairs, white, black), e.g. graycode_00.png ...")
    p.add_argument("--projector", type=size_wxh(*PROJECTOR_SIDE), required=True, metavar="WxH",
                   help=f"projector resolution, e.g. 1920x1080 ({PROJECTOR_SIDE[0]} to {PROJECTOR_SIDE[1]} px a side)")
    p.add_argument("--board", type=board_spec, required=True, metavar="SPEC",
                   help="chess:COLSxROWS:SQUARE_MM (inner corners) or charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT")
    p.add_argument("--step", type=positive_int, default=1, help="Gray code pattern step (projector px per stripe)")
    p.add_argument("--camera", type=Path, default=None, metavar="FILE.json",
                   help="camera intrinsics from an earlier calibration (default: from the white images)")
    p.add_argument("--black-thr", type=finite_float(0, 255), default=40.0,
                   help="white - black contrast a lit pixel needs")
    p.add_argument("--white-thr", type=finite_float(0, 255), default=5.0,
                   help="pattern - inverse difference a bit needs")
    p.add_argument("--out", type=Path, required=True, metavar="FILE.json",
                   help="the calibration file to write (an existing one is kept as a dated .bak)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a summary")

    s = sim_sub.add_parser("calibrate", help="the whole calibration flow on the virtual rig")
    s.add_argument("--surface", type=nonempty, default="plane",
                   help="plane, wavy, corner, floor, boxes, or a .npy height map")
    s.add_argument("--spacing", type=spacing_mm, default=None, metavar="MM", help="grid spacing of a .npy height map")
    s.add_argument("--poses", type=positive_int, default=12, help="board poses with Gray code (default 12)")
    s.add_argument("--camera-views", type=int_in(0, 1000), default=12,
                   help="extra camera-only board views (default 12)")
    s.add_argument("--seed", type=seed_int, default=0, help="random seed of the frames and poses (default 0)")
    s.add_argument("--scale", type=rig_scale, default=1.0, help="device resolution factor (default 1)")
    add_realism_arguments(s)
    s.add_argument("--no-area", action="store_true",
                   help="skip the projection-area step (by default it follows on the same rig, so that the file "
                        "serves omnisurface serve, evaluate --calib and the GUI's Live directly)")
    s.add_argument("--out", type=Path, required=True, metavar="FILE.json",
                   help="the calibration file to write (an existing one is kept as a dated .bak)")
    s.add_argument("--json", action="store_true", help="print one JSON object instead of a summary")


def _images_in(folder: Path) -> list[Path]:
    from calibration.camera import IMAGE_SUFFIXES

    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def _camera_json(model, rms) -> dict:
    return {"K": model.K.tolist(), "dist": model.dist.tolist(), "rms_px": rms, "image_size": list(model.size)}


def cmd_camera(args) -> int:
    from calibration.boards import BoardSpec
    from calibration.calfile import Calibration, device_record, save_calibration
    from calibration.camera import calibrate_camera_images
    from calibration.errors import CalibrationError

    try:
        check_out_file(args.out, "camera.json")
        spec = BoardSpec.parse(args.board)
        if not args.images.is_dir():
            raise CalibrationError(f"image folder not found: {args.images}")
        paths = _images_in(args.images)
        if not paths:
            raise CalibrationError(f"no images (.png, .jpg, ...) in {args.images}")
        res = calibrate_camera_images(paths, spec, model=args.model, method=args.corners)
    except (CalibrationError, ValueError) as exc:
        return fail(str(exc))
    report = res.report()
    cal = Calibration.for_camera(res.model, board=str(spec), report=report,
                                 device=device_record("images", str(args.images.name)), app_version=__version__)
    written, why = save_with_fallback(lambda path: save_calibration(cal, path), args.out)
    out = {"rms_px": res.rms_px, "K": res.model.K.tolist(), "dist": res.model.dist.tolist(),
           "image_size": list(res.model.size), "views_used": len(res.views_used),
           "views_rejected": report["views_rejected"], "worst_view": report["worst_view"],
           "per_view_rms_px": report["per_view_rms_px"], "std": report["std"],
           "coverage_fraction": report["coverage_fraction"], "out": str(written)}
    if args.json:
        print(json.dumps(out))
        return fail(why) if why else 0
    K = res.model.K
    print(f"camera calibrated from {len(res.views_used)} views: RMS {res.rms_px:.3f} px "
          f"(worst {report['worst_view']}: {res.per_view_rms_px[report['worst_view']]:.3f} px)")
    print(f"  fx {K[0, 0]:.2f} +- {res.std['fx']:.2f}  fy {K[1, 1]:.2f} +- {res.std['fy']:.2f}  "
          f"cx {K[0, 2]:.2f} +- {res.std['cx']:.2f}  cy {K[1, 2]:.2f} +- {res.std['cy']:.2f} px")
    print(f"  dist {np.array2string(res.model.dist, precision=5)}")
    print(f"  image coverage {100 * report['coverage_fraction']:.0f} % of an 8x6 grid")
    for r in report["views_rejected"]:
        print(f"  rejected {r['view']}: {r['reason']}")
    print(f"wrote {written}")
    return fail(why) if why else 0


def _procam_json(cal, pc) -> dict:
    return {"camera": _camera_json(cal.camera, pc.camera_rms_px),
            "projector": _camera_json(cal.projector, pc.projector_rms_px),
            "stereo_rms_px": pc.stereo_rms_px, "R_proj_color": cal.T_proj_color[:3, :3].tolist(),
            "t_proj_color_mm": cal.T_proj_color[:3, 3].tolist(), "poses_used": len(pc.per_pose),
            "baseline_mm": pc.baseline_mm, "angle_deg": pc.angle_deg, "warnings": pc.warnings}


def _is_pattern_folder(paths: list[Path], first_pattern) -> bool:
    """Whether a pose folder holds the projected patterns themselves (its first image is the first pattern)."""
    import cv2

    if not paths:
        return False
    first = cv2.imread(str(paths[0]), cv2.IMREAD_GRAYSCALE)
    if first is None or first.shape != first_pattern()[:2]:
        return False
    return np.array_equal(first, first_pattern(True))


def _procam_poses(args, spec, layout):
    """Per pose folder: the board in the white image, the decoded Gray code, the
    corner correspondences. Returns ``(poses, detections, lines, camera size)``."""
    from calibration.camera import read_images
    from calibration.correspondences import pose_correspondences
    from calibration.detect import detect_board
    from calibration.errors import CalibrationError
    from calibration.graycode import decode, patterns

    (w, h), step = layout.size, layout.step
    folders = sorted(p for p in args.captures.iterdir() if p.is_dir())
    if not folders:
        raise CalibrationError(f"no pose folders in {args.captures} (one folder per board pose)")
    made = []

    def first_pattern(image: bool = False):
        """The first pattern's shape, or the pattern (made once, and only for an image of
        its shape: a big projector's whole sequence is gigabytes)."""
        if not image:
            return h, w
        if not made:
            made.append(patterns((w, h), step)[0])
        return made[0]

    poses, dets, lines = [], [], []
    cam_size = None
    for folder in folders:
        paths = _images_in(folder)
        if _is_pattern_folder(paths, first_pattern):
            lines.append(f"{folder.name}: holds the projected patterns themselves, not a capture; skipped")
            continue
        if len(paths) != layout.n_images:
            raise CalibrationError(f"{folder.name}: {len(paths)} images, but a {w}x{h} projector with step "
                                   f"{step} needs {layout.n_images} (Gray code pairs, white, black)")
        images, size = read_images(paths)
        if cam_size is not None and size != cam_size:
            raise CalibrationError(f"{folder.name}: images are {size[0]}x{size[1]}, earlier poses "
                                   f"{cam_size[0]}x{cam_size[1]}")
        cam_size = size
        det = detect_board(images[-2], spec, name=folder.name)
        if det is None:
            lines.append(f"{folder.name}: board {spec} not found in the white image; pose skipped")
            continue
        corr = pose_correspondences(folder.name, det,
                                    decode(images, layout, black_thr=args.black_thr, white_thr=args.white_thr))
        lines.append(corr.summary())
        poses.append(corr.pose(full_decode=True))
        dets.append(det)
    return poses, dets, lines, cam_size


def _given_camera(path: Path | None, cam_size):
    """The camera model of ``--camera`` (None without), checked against the captures' size."""
    from calibration.calfile import load_calibration
    from calibration.errors import CalibrationError

    if path is None:
        return None
    camera = load_calibration(path).camera
    if tuple(camera.size) != tuple(cam_size):
        raise CalibrationError(f"{path}: camera is {camera.size[0]}x{camera.size[1]}, the captures "
                               f"are {cam_size[0]}x{cam_size[1]}")
    return camera


def cmd_procam(args) -> int:
    from calibration.boards import BoardSpec
    from calibration.calfile import Calibration, device_record, save_calibration
    from calibration.camera import calibrate_camera
    from calibration.errors import CalibrationError
    from calibration.graycode import GrayCodeLayout
    from calibration.procam import MIN_POSES, calibrate_procam

    try:
        check_out_file(args.out, "calibration.json")
        spec = BoardSpec.parse(args.board)
        w, h = args.projector
        if 2 * args.step > min(w, h):
            raise CalibrationError(f"--step {args.step} leaves fewer than 2 stripes across a {w}x{h} projector "
                                   f"(at most {min(w, h) // 2})")
        layout = GrayCodeLayout((w, h), args.step)
        if not args.captures.is_dir():
            raise CalibrationError(f"captures folder not found: {args.captures}")
        poses, dets, lines, cam_size = _procam_poses(args, spec, layout)
        if len(poses) < MIN_POSES:
            for ln in lines:
                print(ln, file=sys.stderr)
        camera = _given_camera(args.camera, cam_size)
        pc = calibrate_procam(poses, cam_size, (w, h), camera=camera)
        cam_report = {"source": str(args.camera)} if camera is not None else \
            calibrate_camera(dets, cam_size, reject_outliers=False).report() if len(dets) >= 4 else {}
    except (CalibrationError, ValueError) as exc:
        return fail(str(exc))

    cal = Calibration.for_procam(pc, board=str(spec), poses=poses, camera_report=cam_report,
                                 device=device_record("images", args.captures.name), app_version=__version__)
    from calibration.covariance import attach_covariance

    attach_covariance(cal)                    # the parameters' covariance, an optional field of the file
    written, why = save_with_fallback(lambda path: save_calibration(cal, path), args.out)
    out = _procam_json(cal, pc)
    out["out"] = str(written)
    if args.json:
        print(json.dumps(out))
        return fail(why) if why else 0
    for ln in lines:
        print(ln)
    print(f"camera RMS {pc.camera_rms_px:.3f} px, projector RMS {pc.projector_rms_px:.3f} px, "
          f"stereo RMS {pc.stereo_rms_px:.3f} px over {len(pc.per_pose)} poses")
    Kp = pc.projector.K
    print(f"  projector fx {Kp[0, 0]:.1f} fy {Kp[1, 1]:.1f} cx {Kp[0, 2]:.1f} cy {Kp[1, 2]:.1f} px; "
          f"baseline {pc.baseline_mm:.1f} mm, angle {pc.angle_deg:.1f} deg")
    for wmsg in pc.warnings:
        print(f"  warning: {wmsg}")
    print(f"wrote {written}")
    return fail(why) if why else 0


def cmd_sim_calibrate(args) -> int:
    from app.system.progress import Progress
    from app.sim import load_surface
    from app.calibrate.simulated import compare_to_truth, simulate_calibration
    from app.cli.area import area_summary, summary_lines
    from app.surface.area import AreaDetectionError, ProjectionArea
    from calibration.calfile import save_calibration
    from calibration.errors import CalibrationError

    try:
        check_out_file(args.out, "calibration.json")
        surface = load_surface(args.surface, args.spacing)
    except ValueError as exc:
        return fail(str(exc))
    t0 = time.perf_counter()
    last = [0.0]

    def progress(p: Progress) -> None:
        if not args.json and (time.perf_counter() - last[0] > 2.0 or p.done is None):
            last[0] = time.perf_counter()
            print(f"  {p.message} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)

    try:
        from app.sim import rig_config
        # the configuration at full resolution: simulate_calibration scales it by --scale
        config = rig_config(1.0, args.seed, realism=args.realism, device_seed=args.device_seed,
                            **args.rig_config.overrides)
        cal, rig = simulate_calibration(surface, poses=args.poses, camera_views=args.camera_views, seed=args.seed,
                                        scale=args.scale, on_progress=progress, area=not args.no_area,
                                        config=config)
    except AreaDetectionError as exc:
        return fail(f"the projection area was not found: {exc} (--no-area skips that step)")
    except (CalibrationError, RuntimeError) as exc:
        return fail(str(exc))
    errors = compare_to_truth(cal, rig)
    cal.reports["vs_truth"] = errors
    from calibration.covariance import attach_covariance

    attach_covariance(cal)                    # the parameters' covariance, an optional field of the file
    if cal.projection_area is not None:       # the predicted landing error over the area (docs/uncertainty.md)
        from app.accuracy.uncertainty import uncertainty_report

        try:
            cal.reports["uncertainty"] = uncertainty_report(cal, ProjectionArea.from_calibration(cal))
        except ValueError:
            pass
    written, why = save_with_fallback(lambda path: save_calibration(cal, path), args.out)
    pr = cal.reports["procam"]
    out = {"camera": _camera_json(cal.camera, cal.reports["camera"]["rms_px"]),
           "projector": _camera_json(cal.projector, pr["projector_rms_px"]), "stereo_rms_px": pr["stereo_rms_px"],
           "R_proj_color": cal.T_proj_color[:3, :3].tolist(), "t_proj_color_mm": cal.T_proj_color[:3, 3].tolist(),
           "poses_used": pr["poses_used"], "vs_truth": errors, "seconds": round(time.perf_counter() - t0, 1),
           "surface": surface.name, "out": str(written)}
    area = None if cal.projection_area is None else area_summary(ProjectionArea.from_calibration(cal))
    out["area"] = area
    out["predicted_rmse_mm"] = (cal.reports.get("uncertainty") or {}).get("predicted_rmse_mm")
    if area is not None and area["warning"]:
        print(f"omnisurface sim calibrate: warning: {area['warning']}", file=sys.stderr)
    if args.json:
        print(json.dumps(out))
        return fail(why) if why else 0
    e = errors
    print(f"virtual rig '{surface.name}', {pr['poses_used']} poses, {time.perf_counter() - t0:.0f} s")
    print(f"  camera RMS {cal.reports['camera']['rms_px']:.3f} px, projector RMS {pr['projector_rms_px']:.3f} px, "
          f"stereo RMS {pr['stereo_rms_px']:.3f} px")
    print(f"  vs truth: camera fx {e['camera']['fx_pct']:+.3f} % fy {e['camera']['fy_pct']:+.3f} % "
          f"pp ({e['camera']['cx_px']:+.2f}, {e['camera']['cy_px']:+.2f}) px")
    print(f"            projector fx {e['projector']['fx_pct']:+.3f} % fy {e['projector']['fy_pct']:+.3f} % "
          f"pp ({e['projector']['cx_px']:+.2f}, {e['projector']['cy_px']:+.2f}) px")
    print(f"            T_proj_color {e['T_proj_color']['translation_mm']:.3f} mm, "
          f"{e['T_proj_color']['rotation_deg']:.4f} deg")
    hint = (f"no projection area (--no-area): omnisurface area --calib {args.out} --surface {args.surface} "
            f"--sim-scale {args.scale:g} --out FILE.json adds it")
    for line in summary_lines(area) if area is not None else [hint]:
        print(f"  {line}")
    if out["predicted_rmse_mm"] is not None:
        print(f"  predicted landing error {out['predicted_rmse_mm']:.2f} mm RMS over the area (docs/uncertainty.md)")
    print(f"wrote {written}")
    return fail(why) if why else 0


def dispatch(args) -> int:
    if args.command == "calibrate" and args.calibrate_command == "camera":
        return cmd_camera(args)
    if args.command == "calibrate" and args.calibrate_command == "procam":
        return cmd_procam(args)
    if args.command == "sim" and getattr(args, "sim_command", None) == "calibrate":
        return cmd_sim_calibrate(args)
    print("usage: omnisurface calibrate camera|procam ...  (see --help)", file=sys.stderr)
    return 2


