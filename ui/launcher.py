"""The ``omnisurface`` console script.

With a subcommand (``sim render``, ``--version``, ...) it hands over to the
headless command line :func:`app.cli.main.main` and never imports Qt, so those
commands work on machines without a display or Qt libraries. Without one it
starts the operator GUI (Qt is imported only then).
"""

from __future__ import annotations

import argparse
import sys


def _subcommands() -> set[str]:
    from app.cli.main import build_parser

    parser = build_parser()
    for action in parser._actions:  # the sub-parser action lists the subcommands
        if isinstance(action, argparse._SubParsersAction):
            return set(action.choices)
    return set()


def build_gui_parser() -> argparse.ArgumentParser:
    import textwrap

    from app.cli.common import CliParser
    from app.cli.main import commands

    listed = commands()
    width = max(len(name) for name, _ in listed) + 2
    p = CliParser(         # a refused option is one line, as for the commands
        prog="omnisurface", formatter_class=argparse.RawDescriptionHelpFormatter,
        usage="omnisurface [GUI OPTIONS] | omnisurface COMMAND [OPTIONS]",
        description=textwrap.fill("Distortion-free projection onto non-flat workspaces with a projector and a "
                                  "RealSense D435. Without a command this starts the operator GUI (the options "
                                  "below); a command runs headless.", 78),
        epilog="commands (omnisurface COMMAND --help tells more):\n"
               + "\n".join(f"  {name:{width}s}{what}" for name, what in listed))
    p.add_argument("--version", action="store_true", help="print the version and exit")
    p.add_argument("--rig", default=None, metavar="sim|realsense[:SERIAL]|bag:FILE",
                   help="the camera (default: the last one used, else a connected RealSense, else the virtual rig)")
    p.add_argument("--surface", default=None, metavar="NAME|FILE.npy",
                   help="virtual rig surface: plane, wavy, corner, floor, boxes or a .npy height map (default wavy)")
    p.add_argument("--sim-scale", type=float, default=1.0, metavar="F",
                   help="virtual rig resolution factor (default 1; 0.5 for a faster preview on slow machines)")
    from app.cli.common import add_realism_arguments
    add_realism_arguments(p)
    p.add_argument("--calib", default=None, metavar="FILE.json", help="load this calibration file")
    p.add_argument("--projector-screen", default=None, metavar="INDEX|NAME",
                   help="the screen the projector is on (index in the screen list or its name)")
    p.add_argument("--live", action="store_true",
                   help="with --calib: open straight into Live with the projector window fullscreen")
    from app.cli.common import add_safety_arguments
    add_safety_arguments(p)
    api = p.add_argument_group("robot API (docs/robot-api.md)")
    api.add_argument("--no-api", action="store_true", help="do not serve the robot API")
    api.add_argument("--api-host", default="127.0.0.1", help="interface to listen on (default loopback only)")
    api.add_argument("--api-port", type=int, default=8765, help="TCP port to listen on (default 8765)")
    api.add_argument("--allow-remote", action="store_true",
                     help="required for a non-loopback --api-host; a bearer token is then required")
    api.add_argument("--api-auth", action="store_true", help="require the bearer token on loopback too")
    api.add_argument("--token-file", default=None, help="token file (default ~/.config/omnisurface/api-token)")
    api.add_argument("--api-rate", type=float, default=50.0, help="requests per second per client")
    return p


def serve_gui_argv(argv: list[str]) -> list[str]:
    """``omnisurface serve ... --projector-screen X``: the GUI's options for the same job
    (Live on that screen with the calibration, and the API as asked)."""
    from app.cli.serve import add_serve_args

    sp = argparse.ArgumentParser(prog="omnisurface serve")
    add_serve_args(sp)
    a = sp.parse_args(argv)
    out = ["--calib", str(a.calib), "--rig", a.rig, "--surface", a.surface, "--sim-scale", str(a.sim_scale),
           "--projector-screen", a.projector_screen, "--live", "--api-host", a.host, "--api-port", str(a.port),
           "--api-rate", str(a.rate), "--realism", a.realism, "--device-seed", str(a.device_seed),
           "--rig-config", a.rig_config.source, "--safety-stale-ms", str(a.safety_stale_ms)]
    if a.allow_remote:
        out.append("--allow-remote")
    if a.auth:
        out.append("--api-auth")
    if a.token_file is not None:
        out += ["--token-file", str(a.token_file)]
    return out


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # app.cli.main's grammar: the subcommand comes first (``omnisurface sim render ...``); a
    # word after a GUI option is that option's value (``--rig sim``)
    if argv and argv[0] == "serve" and any(a == "--projector-screen" or a.startswith("--projector-screen=")
                                           for a in argv):
        argv = serve_gui_argv(argv[1:])      # a real projector is a screen: the GUI's Live with the API
    elif argv and argv[0] == "bench" and "--gui" in argv:
        from ui.bench_gui import main as bench_gui   # the operator GUI's Live, measured (Qt from here on)

        return bench_gui(argv[1:])
    elif (argv and argv[0] in _subcommands()) or argv == ["--version"]:
        from app.cli.main import main as cli_main

        return cli_main(argv)
    elif argv and not argv[0].startswith("-"):      # the GUI takes no words of its own: a mistyped command
        from app.cli.common import fail, unknown_command

        return fail(unknown_command(argv[0], sorted(_subcommands())))
    parser = build_gui_parser()
    opts = parser.parse_args(argv)
    if opts.version:
        from app.cli.main import main as cli_main

        return cli_main(["--version"])
    if opts.sim_scale <= 0 or opts.sim_scale > 1:
        parser.error(f"--sim-scale must be in (0, 1], got {opts.sim_scale}")
    if opts.live and not opts.calib:
        parser.error("--live needs --calib FILE.json (a calibration to run with)")
    from app.session import DeviceChoice

    if opts.rig is not None:
        try:
            DeviceChoice.parse(opts.rig, surface=opts.surface or "wavy")
        except ValueError as exc:
            parser.error(str(exc))
    from ui.app import run_gui  # Qt is imported here, not before

    return run_gui(opts)


if __name__ == "__main__":
    sys.exit(main())
