"""Opening a rig from a ``--rig`` spec: ``sim``, ``realsense[:SERIAL]`` or ``bag:FILE``.

    rig = open_rig("realsense")        # falls back to the virtual rig when no camera is connected
    rig.source.read()                   # FrameSource
    rig.projector                       # ProjectorOutput for the virtual rig, else None
    print(rig.message)                  # what was opened, and why (e.g. the fallback)
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

from app.devices.base import FrameSource, ProjectorOutput
from app.devices.spec import RIG_HELP, RigSpec


@dataclass
class OpenedRig:
    source: FrameSource
    projector: ProjectorOutput | None     # the virtual projector for ``sim``; real ones are the GUI's window
    kind: str                             # what was actually opened: sim | realsense | bag
    message: str                          # one line for the user
    rig: object | None = None             # the VirtualRig, for ``sim``
    fell_back: bool = False


def open_rig(spec: str | RigSpec, *, surface: str = "wavy", scale: float = 1.0, seed: int = 0, streams=None,
             real_time: bool = True, loop: bool = False, fallback: bool = True, sim_config=None,
             resilient: bool | None = None, need_color: bool = True, calibration=None) -> OpenedRig:
    """Open the rig ``spec`` names. ``realsense`` without a serial falls back to the
    virtual rig when no camera is connected or pyrealsense2 cannot load (if
    ``fallback``), and says so in ``message``. A camera is wrapped in a
    :class:`~app.devices.resilient.ResilientSource` that reconnects it when librealsense
    reports the same serial again (``resilient``, None: yes; False: the bare source; the
    camera's own methods, such as its exposure controls, stay reachable through the
    wrapper). The virtual rig (it is never unplugged) and a recording (its end is the
    end; its notices are passed on as they are) are never wrapped. A recording plays at its own resolution
    with its own intrinsics; one without colour is refused unless ``need_color=False``
    (the consumer needs depth alone: it is then played depth-only); a damaged one plays
    what is readable and says so in ``message`` (and through the source's
    ``take_notices``). With ``calibration``, a recording or camera the calibration was
    not made with (another serial, another depth or colour resolution) is refused, both
    named (:func:`app.rigs.match.calibration_mismatch`). Raises ``ValueError`` (bad spec,
    unreadable recording, a calibration that does not fit), ``FileNotFoundError`` or the
    RealSense errors otherwise."""
    spec = RigSpec.parse(spec) if isinstance(spec, str) else spec
    if spec.kind == "sim":
        return _open_sim(surface, scale, seed, sim_config, "the virtual rig")
    from app.devices.realsense import RealSenseUnavailable

    if spec.kind == "bag":
        if not spec.path.is_file():
            raise FileNotFoundError(f"recording {spec.path} does not exist")
        from app.devices.realsense.source import RealSenseSource

        src = RealSenseSource(bag=spec.path, real_time=real_time, loop=loop, need_color=need_color)
        _refuse_other_calibration(calibration, src)
        pace = "real time" if real_time else "as fast as possible"
        d = src.depth_model.size
        what = f"depth {d[0]}x{d[1]}" + (f", colour {src.color_model.size[0]}x{src.color_model.size[1]}"
                                         if src.color_model is not None else ", no colour")
        damaged = "; damaged: playing what is readable" if src.report is not None and src.report.needs_repair else ""
        return OpenedRig(src, None, "bag", f"playing {spec.path} ({src.identity.name} {src.identity.serial}, {what}, "
                         f"{pace}" + (", looping" if loop else "") + f"){damaged}")
    try:
        from app.devices.realsense.source import NoDevice, RealSenseSource

        try:
            src = RealSenseSource(spec.serial, streams)
        except NoDevice as exc:
            if not fallback or spec.serial is not None:
                raise
            return _open_sim(surface, scale, seed, sim_config, f"{exc}; using the virtual rig instead "
                             "(or play a recording with --rig bag:FILE)", fell_back=True)
    except RealSenseUnavailable as exc:
        if not fallback or spec.serial is not None:
            raise
        return _open_sim(surface, scale, seed, sim_config, f"{exc}; using the virtual rig instead", fell_back=True)
    _refuse_other_calibration(calibration, src)
    msg = (f"{src.identity.name} {src.identity.serial} (firmware {src.identity.firmware}, "
           f"USB {getattr(src, 'usb_type', '?')})")
    if resilient is None or resilient:
        src = resilient_camera(src, streams)
    return OpenedRig(src, None, "realsense", msg)


def _refuse_other_calibration(calibration, src) -> None:
    if calibration is None:
        return
    from app.rigs.match import calibration_mismatch

    why = calibration_mismatch(calibration, src)
    if why:
        src.close()
        raise ValueError(why)


def resilient_camera(src, streams=None):
    """Wrap an open :class:`RealSenseSource` so that it survives unplugging: reopened
    (same serial, same streams) when librealsense's devices-changed callback sees it again."""
    from app.devices.realsense.source import DeviceWatcher, RealSenseSource
    from app.devices.resilient import ResilientSource

    watcher = DeviceWatcher()
    serial = src.identity.serial
    first = [src]

    def factory():
        return first.pop() if first else RealSenseSource(serial, streams)

    wrapped = ResilientSource(factory, available=watcher.present)
    wrapped.watcher = watcher
    return wrapped


def _open_sim(surface, scale, seed, sim_config, message, fell_back=False) -> OpenedRig:
    from app.sim import make_rig

    rig = make_rig(surface, scale, seed, config=sim_config)
    return OpenedRig(rig.camera, rig.projector, "sim", message, rig=rig, fell_back=fell_back)


def add_rig_arguments(parser: argparse.ArgumentParser, default: str = "realsense") -> None:
    """``--rig``, ``--fast`` and ``--loop`` for every command that takes a rig."""
    parser.add_argument("--rig", default=default, metavar="RIG", help=f"{RIG_HELP} (default: {default})")
    parser.add_argument("--fast", action="store_true", help="play a recording as fast as possible (not real time)")
    parser.add_argument("--loop", action="store_true", help="loop a recording")
