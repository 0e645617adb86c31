"""``omnisurface serve``: the robot API with live projection, headless.

With the virtual rig (``--rig sim``) and no projector screen it runs without any
window: the rig's projector shows the frames. With a real camera the projector is a
screen, so ``--projector-screen`` runs the GUI's live panel with the API (the
``omnisurface`` launcher routes it there); without it this command says so.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

LOOPBACK = ("127.0.0.1", "::1", "localhost")


def add_serve_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--calib", type=Path, required=True, metavar="FILE.json",
                   help="calibration with a projection area (from the GUI or omnisurface calibrate/area)")
    p.add_argument("--rig", default="sim", metavar="sim|realsense[:SERIAL]|bag:FILE")
    p.add_argument("--surface", default="wavy", help="virtual rig surface (plane, wavy, corner, floor, boxes, .npy)")
    p.add_argument("--sim-scale", type=float, default=1.0, metavar="F", help="virtual rig resolution factor")
    p.add_argument("--projector-screen", default=None, metavar="INDEX|NAME",
                   help="show the projector frames on this screen (runs the GUI's live panel)")
    p.add_argument("--host", default="127.0.0.1", help="interface to listen on (default 127.0.0.1, loopback only)")
    p.add_argument("--port", type=int, default=8765)
    p.add_argument("--allow-remote", action="store_true",
                   help="required to listen on a non-loopback interface; a bearer token is then always required")
    p.add_argument("--auth", action="store_true", help="require the bearer token on loopback too")
    p.add_argument("--token-file", type=Path, default=None,
                   help="token file (default: ~/.config/omnisurface/api-token, created 0600)")
    p.add_argument("--rate", type=float, default=50.0, help="requests per second per client (burst: twice that)")
    p.add_argument("--seconds", type=float, default=None, help="stop after this long (default: until Ctrl-C)")


def register(sub) -> None:
    p = sub.add_parser("serve", help="the robot API (JSON over HTTP + WebSocket events) with live projection")
    add_serve_args(p)
    s = sub.add_parser("api-schema", help="print (or write) the robot API's OpenAPI document")
    s.add_argument("--out", type=Path, default=None, metavar="FILE.json", help="write it here (atomically)")
    b = sub.add_parser("api-bench", help="time the robot API on the virtual rig (render, PUT-to-shown, live loop)")
    b.add_argument("--surface", default="wavy")
    b.add_argument("--scale", type=float, default=1.0)
    b.add_argument("--updates", type=int, default=40)
    b.add_argument("--json", action="store_true")


def run_bench(args) -> int:
    from app.bench.api import run_api_bench
    from app.cli.common import print_result
    print_result(run_api_bench(args.surface, args.scale, args.updates), args.json, width=28)
    return 0


def run_schema(args) -> int:
    import json

    from app.api.schema import openapi
    text = json.dumps(openapi(), indent=1, sort_keys=True) + "\n"
    if args.out is None:
        sys.stdout.write(text)
        return 0
    from calibration.fileio import atomic_write_bytes
    print(atomic_write_bytes(args.out, text.encode()))
    return 0


def auth_settings(host: str, allow_remote: bool, auth: bool, token_file) -> tuple[str | None, str]:
    """The token to require (None: none) and a line saying so. Raises ``ValueError``
    for a non-loopback host without ``--allow-remote``."""
    from app.api.auth import load_or_create_token

    remote = host not in LOOPBACK
    if remote and not allow_remote:
        raise ValueError(f"--host {host} listens beyond this machine: add --allow-remote (a bearer token is then "
                         "required on every request)")
    if not (remote or auth):
        return None, "no token required (loopback only)"
    token, path, created = load_or_create_token(token_file)
    return token, f"bearer token required: {'created' if created else 'read from'} {path} (mode 0600)"


def run(args) -> int:
    from app.api.service import ApiService, ProjectionTarget, gated_output
    from app.content import SymbolScene
    from app.rigs.open import open_rig
    from app.live.pipeline import LivePipeline
    from calibration.calfile import CalibrationFileError, load_calibration

    def fail(msg):
        print(f"omnisurface serve: error: {msg}", file=sys.stderr)
        return 2

    try:
        token, auth_line = auth_settings(args.host, args.allow_remote, args.auth, args.token_file)
        cal = load_calibration(args.calib)
    except (ValueError, PermissionError, CalibrationFileError) as exc:
        return fail(str(exc))
    if cal.projection_area is None:
        return fail(f"{args.calib} has no projection area: run the area step first")
    try:
        rig = open_rig(args.rig, surface=args.surface, scale=args.sim_scale, fallback=False)
    except (ValueError, OSError, RuntimeError) as exc:
        return fail(str(exc))
    if rig.projector is None:
        rig.source.close()
        return fail("a real camera projects through a screen: add --projector-screen INDEX|NAME (runs the GUI)")
    from app.rigs.match import calibration_device_warning
    ident = getattr(rig.source, "identity", None)
    warning = calibration_device_warning(cal, ident) if ident is not None else None
    if warning:
        print(f"omnisurface serve: warning: {warning}", file=sys.stderr, flush=True)
    if tuple(cal.projector.size) != tuple(rig.projector.size):
        rig.source.close()
        return fail(f"the calibration's projector is {cal.projector.size[0]}x{cal.projector.size[1]} px, the "
                    f"rig's {rig.projector.size[0]}x{rig.projector.size[1]} (a --sim-scale mismatch?)")
    gate = gated_output(rig.projector)
    try:
        pipeline = LivePipeline(rig.source, gate, cal, SymbolScene())   # black until a robot says more
    except (ValueError, RuntimeError) as exc:
        return fail(f"cannot start live projection: {exc}")
    device = {"kind": rig.kind, "message": rig.message}
    if ident is not None:
        device.update(ident.to_json())
    target = ProjectionTarget(pipeline, gate, device=device, calib_path=args.calib)
    if warning:
        target.extra_faults.append(f"calibration: {warning}")
    service = ApiService(target, token=token, rate_per_s=args.rate, burst=2 * args.rate)
    pipeline.start()
    try:
        url = service.start(args.host, args.port)
    except OSError as exc:
        pipeline.stop()
        return fail(str(exc))
    print(f"omnisurface serve: {rig.message}; robot API at {url}/api/v1 ({auth_line}); schema at "
          f"{url}/api/v1/openapi.json", flush=True)
    done = threading.Event()
    signal.signal(signal.SIGINT, lambda *a: done.set())
    signal.signal(signal.SIGTERM, lambda *a: done.set())
    done.wait(args.seconds)
    service.stop()
    pipeline.stop()
    rig.source.close()
    print("omnisurface serve: stopped", flush=True)
    return 0
