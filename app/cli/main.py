"""The ``omnisurface`` command line."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

from app import __version__
from app.cli.common import (CliParser, add_realism_arguments, board_spec, check_out_dir, fail, nonempty,
                            positive_int, print_result, rig_scale, seed_int, spacing_mm)


def _add_surface_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--surface", type=nonempty, default="wavy",
                   help="plane, wavy, corner, floor, boxes, or a .npy height map (mm)")
    p.add_argument("--spacing", type=spacing_mm, default=None, metavar="MM", help="grid spacing of a .npy height map")
    p.add_argument("--seed", type=seed_int, default=0, help="random seed (frames are deterministic from it)")


def build_parser() -> argparse.ArgumentParser:
    parser = CliParser(prog="omnisurface", description="Distortion-free projection onto non-flat "
                                     "workspaces with a projector and a RealSense D435.")
    parser.add_argument("--version", action="version", version=f"omnisurface {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", title="commands",
                                description="omnisurface COMMAND --help tells more")

    sim = sub.add_parser("sim", help="the virtual rig: render, bench, calibrate, bump")
    sim_sub = sim.add_subparsers(dest="sim_command", metavar="COMMAND", title="commands")
    r = sim_sub.add_parser("render", help="render one colour + depth frame with ground truth")
    _add_surface_args(r)
    r.add_argument("--projector-image", type=Path, default=None, metavar="PNG",
                   help="image the projector shows (default: a grid test pattern)")
    r.add_argument("--board", type=board_spec, default=None, metavar="SPEC",
                   help="also place a calibration board, e.g. chess:9x6:25 or charuco:5x7:40:20:DICT_6X6_250")
    r.add_argument("--noise-free", action="store_true", help="no depth or sensor noise")
    add_realism_arguments(r)
    r.add_argument("--scale", type=rig_scale, default=1.0, help="resolution factor of every device (default 1)")
    r.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="folder for color.png, depth_mm.png, depth_colour.png and truth.json")
    r.add_argument("--overwrite", action="store_true", help="replace files already in DIR")

    b = sim_sub.add_parser("bench", help="time the virtual rig's frames on this machine")
    b.add_argument("--surface", type=nonempty, default="wavy",
                   help="plane, wavy, corner, floor, boxes, or a .npy height map (default wavy)")
    b.add_argument("--frames", type=positive_int, default=15, help="frames timed per figure (median reported)")
    b.add_argument("--scale", type=rig_scale, default=1.0, help="resolution factor of every device (default 1)")
    b.add_argument("--json", action="store_true", help="print one JSON object")
    add_realism_arguments(b)

    from app.cli import calibrate as cli_calibrate
    cli_calibrate.register(sub, sim_sub)
    from app.cli import bump as cli_bump
    cli_bump.register(sim_sub)
    from app.cli import devices as cli_devices
    cli_devices.register(sub)
    from app.cli import surface as cli_surface
    cli_surface.register(sub)
    from app.cli import refine as cli_refine
    cli_refine.register(sub)
    from app.cli import serve as cli_serve
    cli_serve.register(sub)
    from app.cli import soak as cli_soak
    cli_soak.register(sub)
    from app.cli import safety as cli_safety
    cli_safety.register(sub)
    from app.cli import budget as cli_budget
    cli_budget.register(sub)
    from app.cli import area as cli_area
    cli_area.register(sub)
    from app.cli import inspect as cli_inspect
    cli_inspect.register(sub)
    from app.cli import board as cli_board
    cli_board.register(sub)
    from app.cli import plan as cli_plan
    cli_plan.register(sub)
    return parser


def commands(parser: argparse.ArgumentParser | None = None) -> list[tuple[str, str]]:
    """``(name, one-line help)`` of every top-level subcommand, in the order of ``--help``."""
    parser = parser or build_parser()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help or "" for a in action._choices_actions}
            return [(name, helps.get(name, "")) for name in action.choices]
    return []


def cmd_sim_render(args) -> int:
    import cv2

    from app.io import atomic_write_json, atomic_write_png, check_writable
    from app.sim import load_surface, make_rig
    from app.sim.geometry import make_T, rot_xyz_deg
    from app.viz import depth_false_colour, scaled_grid_pattern

    try:
        surface = load_surface(args.surface, args.spacing)
    except ValueError as exc:
        return fail(str(exc))
    out: Path = args.out
    names = ["color.png", "depth_mm.png", "depth_colour.png", "truth.json"]
    try:
        check_out_dir(out)
        check_writable([out / n for n in names], args.overwrite)
    except (ValueError, FileExistsError) as exc:
        return fail(str(exc))
    rig = make_rig(surface, args.scale, args.seed, noise_free=args.noise_free, realism=args.realism,
                   device_seed=args.device_seed, **args.rig_config.overrides)
    w, h = rig.projector.size
    if args.projector_image is not None:
        img = cv2.imread(str(args.projector_image), cv2.IMREAD_COLOR)
        if img is None:
            return fail(f"cannot read projector image {args.projector_image}")
        if img.shape[:2] != (h, w):
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    else:
        img = scaled_grid_pattern((w, h))
    if args.board:
        try:
            # a board 80 mm in front of the base plane, tilted by 25 degrees, seen by the camera
            rig.place_board(args.board, make_T(rot_xyz_deg(180 + 25, 10, 5), [-100.0, 60.0, 80.0]))
        except ValueError as exc:
            return fail(str(exc))
    print(f"rendering {surface.name} at {rig.config.color.size[0]}x{rig.config.color.size[1]} ...", file=sys.stderr)
    rig.projector.show(img)
    # a few frames: the projector's lag (up to 100 ms) has passed and the auto-exposure settled by the last
    for _ in range(4 if rig.config.sources else 1):
        frames = rig.camera.read()
    depth_mm = frames.depth_mm
    depth_png = np.clip(np.round(depth_mm), 0, 65535).astype(np.uint16)
    atomic_write_png(out / "color.png", frames.color)
    atomic_write_png(out / "depth_mm.png", depth_png)
    atomic_write_png(out / "depth_colour.png", depth_false_colour(depth_mm))
    truth = rig.truth.models()
    valid = depth_mm > 0
    truth["render"] = {"seed": args.seed, "noise_free": bool(args.noise_free),
                       "projector_image": str(args.projector_image) if args.projector_image else "grid",
                       "depth_valid_fraction": float(valid.mean()),
                       "depth_range_mm": [float(depth_mm[valid].min()), float(depth_mm[valid].max())]
                       if valid.any() else None}
    atomic_write_json(out / "truth.json", truth)
    for n in names:
        print(out / n)
    return 0


def cmd_sim_bench(args) -> int:
    from app.bench.rig import run_bench

    print_result(run_bench(args.surface, frames=args.frames, scale=args.scale, realism=args.realism,
                           device_seed=args.device_seed, rig_overrides=args.rig_config.overrides), args.json, width=32)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run one command; every refusal and failure is one ``omnisurface: error:`` line on
    stderr (set ``OMNISURFACE_DEBUG=1`` to see the traceback of an unexpected one)."""
    try:
        return _run(argv)
    except SystemExit as exc:                   # argparse: --help, --version, a refused argument
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else fail(str(exc.code)))
    except KeyboardInterrupt:
        print("omnisurface: interrupted", file=sys.stderr)
        return 130
    except MemoryError:
        if os.environ.get("OMNISURFACE_DEBUG"):
            raise
        fail("out of memory: the inputs ask for more than this machine has (a smaller --scale or input?)")
        return 1
    except Exception as exc:  # noqa: BLE001 - the last resort: one line, never a traceback
        if os.environ.get("OMNISURFACE_DEBUG"):
            raise
        fail(f"unexpected {type(exc).__name__}: {' '.join(str(exc).split())[:300]} "
             "(OMNISURFACE_DEBUG=1 shows where; please report it)")
        return 1


def _run(argv: list[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "sim" and args.sim_command == "render":
        return cmd_sim_render(args)
    if args.command == "sim" and args.sim_command == "bench":
        return cmd_sim_bench(args)
    if args.command == "sim" and args.sim_command == "bump":
        from app.cli import bump as cli_bump
        return cli_bump.dispatch(args)
    if args.command == "calibrate" or (args.command == "sim" and args.sim_command == "calibrate"):
        from app.cli import calibrate as cli_calibrate
        return cli_calibrate.dispatch(args)
    if args.command in ("evaluate", "bench", "demo"):
        from app.cli import surface as cli_surface
        return cli_surface.dispatch(args)
    if args.command in ("devices", "record"):
        from app.cli import devices as cli_devices
        return cli_devices.dispatch(args)
    if args.command == "bench-refine":
        from app.cli import refine as cli_refine
        return cli_refine.dispatch(args)
    if args.command == "error-budget":
        from app.cli import budget as cli_budget
        return cli_budget.dispatch(args)
    if args.command == "serve":
        from app.cli import serve as cli_serve
        return cli_serve.run(args)
    if args.command == "area":
        from app.cli import area as cli_area
        return cli_area.run(args)
    if args.command == "inspect":
        from app.cli import inspect as cli_inspect
        return cli_inspect.run(args)
    if args.command == "board":
        from app.cli import board as cli_board
        return cli_board.run(args)
    if args.command == "plan":
        from app.cli import plan as cli_plan
        return cli_plan.run(args)
    if args.command == "api-schema":
        from app.cli import serve as cli_serve
        return cli_serve.run_schema(args)
    if args.command == "api-bench":
        from app.cli import serve as cli_serve
        return cli_serve.run_bench(args)
    if args.command == "soak":
        from app.cli import soak as cli_soak
        return cli_soak.dispatch(args)
    if args.command == "bench-safety":
        from app.cli import safety as cli_safety
        return cli_safety.dispatch(args)
    parser.print_help()
    return 0


if __name__ == "__main__":
    sys.exit(main())
