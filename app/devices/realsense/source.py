"""The RealSense frame source: a live D400 camera or a recording played back as one.

Implements :class:`app.devices.base.FrameSource`. Everything librealsense reports
is converted at this boundary: intrinsics -> :class:`CameraModel`, extrinsics ->
``T_color_depth`` (4x4, mm, depth -> colour), depth scale -> ``depth_unit_mm``,
colour -> BGR uint8, depth -> uint16 device units, timestamps in ms.

    src = RealSenseSource()                       # first connected camera
    src = RealSenseSource(serial="123456789012")  # a given one
    src = RealSenseSource(bag="session.db3", real_time=False, loop=True)
    frames = src.read(timeout_s=1.0)

A recording is played at its own resolution with its own intrinsics. Before librealsense
opens it, the file is read by :mod:`app.devices.realsense.inspect`: a recording
librealsense would refuse (truncated, unindexed, unreadable bytes, a frame that does not
decode) is played from a repaired copy of what is readable (a temporary file, removed by
:meth:`RealSenseSource.close`), and the damage is told through
:meth:`RealSenseSource.take_notices`: once at the start, then each lost stretch of frames
when playback reaches it (frame numbers and times). Its end raises
:class:`RecordingEnded`, which says "ended" (or "ended early" where the file is cut
short), never damage. A recording without a colour stream is refused with one line
saying so, or played depth-only with ``need_color=False`` (``FrameSet.color`` is then
None and ``color_model`` None: for consumers of depth alone, such as the live pipeline).
"""

from __future__ import annotations

import shutil
import tempfile
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.devices.base import DeviceDisconnected, DeviceIdentity, FrameSet
from app.devices.realsense._loader import load_pyrealsense2
from app.devices.realsense.convert import T_from_extrinsics, camera_model_from_intrinsics, depth_unit_mm_from_scale


class RecordingEnded(DeviceDisconnected):
    """A recording played to its end (and does not loop)."""


class NoDevice(RuntimeError):
    """No RealSense camera is connected (or none with the requested serial)."""


@dataclass(frozen=True)
class StreamConfig:
    """Requested streams (the default is the project's: depth 848x480, colour 1280x720, 30 fps)."""

    depth_size: tuple[int, int] = (848, 480)
    color_size: tuple[int, int] = (1280, 720)
    fps: int = 30
    depth_fps: int | None = None   # None: ``fps``
    color_fps: int | None = None

    @property
    def fps_depth(self) -> int:
        return int(self.depth_fps or self.fps)

    @property
    def fps_color(self) -> int:
        return int(self.color_fps or self.fps)

    def describe(self) -> str:
        (dw, dh), (cw, ch) = self.depth_size, self.color_size
        return f"depth {dw}x{dh}@{self.fps_depth} + colour {cw}x{ch}@{self.fps_color}"


@dataclass(frozen=True)
class DeviceInfo:
    """One connected camera, as ``omnisurface devices`` lists it."""

    name: str
    serial: str
    firmware: str
    usb_type: str
    product_line: str = ""
    recommended_firmware: str = ""
    depth_modes: tuple = field(default=(), compare=False)   # ((w, h, fps), ...) of z16 depth
    color_modes: tuple = field(default=(), compare=False)   # ((w, h, fps), ...) of bgr8/rgb8 colour

    @property
    def usb2(self) -> bool:
        return is_usb2(self.usb_type)

    def to_json(self) -> dict:
        return {"name": self.name, "serial": self.serial, "firmware": self.firmware, "usb_type": self.usb_type,
                "usb2": self.usb2, "product_line": self.product_line,
                "recommended_firmware": self.recommended_firmware,
                "depth_modes": [list(m) for m in self.depth_modes], "color_modes": [list(m) for m in self.color_modes]}


def is_usb2(usb_type: str) -> bool:
    """True for a USB 2 link (librealsense's usb_type_descriptor: "2.0", "2.1", "3.2", ...)."""
    return str(usb_type).strip().startswith("2")


def check_modes(streams: StreamConfig, depth_modes, color_modes, usb_type: str = "") -> str | None:
    """None when the device offers the requested modes, else a message naming the
    modes that do work (on a USB 2 link the camera offers far fewer)."""
    want_d = (*streams.depth_size, streams.fps_depth)
    want_c = (*streams.color_size, streams.fps_color)
    missing = []
    if tuple(want_d) not in {tuple(m) for m in depth_modes}:
        missing.append(("depth", want_d, depth_modes))
    if tuple(want_c) not in {tuple(m) for m in color_modes}:
        missing.append(("colour", want_c, color_modes))
    if not missing:
        return None
    link = f"the camera is on a USB {usb_type} link" if is_usb2(usb_type) else ""
    parts = []
    for what, (w, h, f), modes in missing:
        avail = ", ".join(f"{mw}x{mh}@{mf}" for mw, mh, mf in sorted(set(map(tuple, modes)), reverse=True)) or "none"
        parts.append(f"{what} {w}x{h}@{f} is not offered (available: {avail})")
    msg = "; ".join(parts)
    if link:
        msg = (f"{link}, which limits the modes; {msg}. Fix: use a USB 3 port and cable (blue port, short "
               "USB 3 cable, no USB 2 hub), or choose one of the available modes")
    return msg


def _modes(sensor, rs, stream, formats) -> tuple:
    out = set()
    for p in sensor.get_stream_profiles():
        if p.stream_type() == stream and p.format() in formats and p.is_video_stream_profile():
            v = p.as_video_stream_profile()
            out.add((v.width(), v.height(), v.fps()))
    return tuple(sorted(out, reverse=True))


def _info(dev, rs, what, default=""):
    return dev.get_info(what) if dev.supports(what) else default


def device_info(dev) -> DeviceInfo:
    rs = load_pyrealsense2()
    ci = rs.camera_info
    depth_modes, color_modes = (), ()
    for s in dev.query_sensors():
        depth_modes += _modes(s, rs, rs.stream.depth, (rs.format.z16,))
        color_modes += _modes(s, rs, rs.stream.color, (rs.format.bgr8, rs.format.rgb8))
    return DeviceInfo(name=_info(dev, rs, ci.name), serial=_info(dev, rs, ci.serial_number),
                      firmware=_info(dev, rs, ci.firmware_version), usb_type=_info(dev, rs, ci.usb_type_descriptor),
                      product_line=_info(dev, rs, ci.product_line),
                      recommended_firmware=_info(dev, rs, ci.recommended_firmware_version),
                      depth_modes=depth_modes, color_modes=color_modes)


def list_devices() -> list[DeviceInfo]:
    """The connected RealSense cameras (raises ``RealSenseUnavailable`` without pyrealsense2)."""
    rs = load_pyrealsense2()
    return [device_info(d) for d in rs.context().query_devices()]


class DeviceWatcher:
    """Tracks which serials are connected, from librealsense's devices-changed
    callback (no polling of the USB bus on every frame)."""

    def __init__(self) -> None:
        rs = load_pyrealsense2()
        self._rs = rs
        self._lock = threading.Lock()
        self._ctx = rs.context()
        self._devices = {_info(d, rs, rs.camera_info.serial_number): d for d in self._ctx.query_devices()}
        self.events: list[tuple[str, str]] = []    # ("removed" | "added", serial), oldest first
        self._ctx.set_devices_changed_callback(self._changed)

    def _changed(self, info) -> None:
        rs = self._rs
        with self._lock:
            for s, d in list(self._devices.items()):
                if info.was_removed(d):
                    del self._devices[s]
                    self.events.append(("removed", s))
            for d in info.get_new_devices():
                s = _info(d, rs, rs.camera_info.serial_number)
                self._devices[s] = d
                self.events.append(("added", s))

    def present(self, serial: str | None = None) -> bool:
        with self._lock:
            return bool(self._devices) if serial is None else serial in self._devices


class RealSenseSource:
    """A RealSense camera (live) or a recording (``bag=``) as a :class:`FrameSource`.

    Args:
        serial: pick the camera with this serial (default: the first one).
        streams: requested modes; checked against what the device offers (USB 2 links offer fewer).
        bag: play this ``.db3``/``.bag`` recording instead of a camera.
        real_time: playback at the recorded pace (True) or as fast as the caller reads (False).
        loop: restart the recording at its end instead of raising :class:`RecordingEnded`.
        align: ``"none"`` (depth in its own frame), ``"color"`` (librealsense's ``align``:
            depth registered to the colour camera; fast, but librealsense keeps the depth
            camera's Z values instead of Z in the colour frame) or ``"own"``
            (:class:`~app.devices.realsense.registration.DepthRegistration`: Z in the colour
            frame; slower). With either, ``depth_model`` is the colour model and
            ``T_color_depth`` the identity.
        record_to: also record the live streams to this file (librealsense's recorder).
        need_color: a recording without a colour stream is refused (True) or played
            depth-only (False; ``FrameSet.color`` and ``color_model`` are then None).
    """

    def __init__(self, serial: str | None = None, streams: StreamConfig | None = None, *, bag: str | Path | None = None,
                 real_time: bool = True, loop: bool = False, align: str = "none",
                 record_to: str | Path | None = None, need_color: bool = True) -> None:
        rs = load_pyrealsense2()
        self._rs = rs
        if align not in ("none", "color", "own"):
            raise ValueError(f"align must be 'none', 'color' or 'own', got {align!r}")
        self.streams = streams or StreamConfig()
        self.bag = Path(bag) if bag is not None else None
        self.loop = bool(loop)
        self.real_time = bool(real_time)
        self.align_mode = align
        self.record_to = Path(record_to) if record_to is not None else None
        self.need_color = bool(need_color)
        self._pipe = None
        self.closed = False
        #: what the file holds (:class:`~app.devices.realsense.inspect.RecordingReport`), for a recording
        self.report = None
        #: the file librealsense plays: the recording, or the repaired copy of a damaged one
        self.played_path = self.bag
        self._repaired_dir: Path | None = None
        self._notices: deque[str] = deque(maxlen=100)
        self._gaps_told: set = set()
        self._last_numbers: dict[str, int] = {}
        self.frames_read = 0
        if self.bag is not None:
            self._check_recording()
        try:
            self._start(serial)
        except BaseException:
            self._drop_repaired()
            raise

    # --- a recording, before librealsense opens it ---------------------------------------------
    def _check_recording(self) -> None:
        """Read the file (see the module docstring): refuse what cannot play, repair what
        librealsense would refuse, and queue the notice of the damage."""
        from app.devices.realsense.bagfile import RecordingFileError
        from app.devices.realsense.inspect import inspect_recording, repair_copy

        bag = self.bag
        if not bag.is_file():
            raise FileNotFoundError(f"recording {bag} does not exist")
        try:
            report = inspect_recording(bag)
        except RecordingFileError as exc:
            raise ValueError(f"cannot play the recording: {exc}") from None
        except Exception as exc:  # the checker itself failed: librealsense still gets its chance
            self._notices.append(f"recording {bag} could not be checked for damage ({type(exc).__name__}: {exc})")
            return
        self.report = report
        depth, color = report.stream("depth"), report.stream("color")
        structural = report.problems()
        why = ("; " + "; ".join(d["message"] for d in structural[:3])) if structural else ""
        if depth is None or depth.frames == 0:
            raise ValueError(f"cannot play recording {bag}: it holds no readable depth frame{why}")
        if self.need_color and (color is None or color.frames == 0):
            held = f"depth {depth.width}x{depth.height} only" if color is None else "no readable colour frame"
            raise ValueError(f"cannot play recording {bag}: the colour stream is missing (it holds {held}); colour "
                             "is needed here (the calibration steps need it; the live projection can play depth only)")
        if report.needs_repair:
            self._repaired_dir = Path(tempfile.mkdtemp(prefix="omnisurface-repaired-"))
            try:
                _, self.played_path = repair_copy(bag, self._repaired_dir / f"repaired{bag.suffix.lower()}")
            except Exception as exc:
                self._drop_repaired()
                raise ValueError(f"cannot play recording {bag}: it is damaged{why}, and what is readable could not "
                                 f"be copied out ({type(exc).__name__}: {exc})") from None
            lost = sum(d.get("frames_lost", 0) for d in report.damage if d["kind"] == "frame_gap")
            lost_txt = f"{lost} frame{'s' if lost != 1 else ''} lost" if lost else "no frame lost in the middle"
            self._notices.append(f"recording {bag} is damaged ({lost_txt}){why}; playing what is readable")

    def _drop_repaired(self) -> None:
        if self._repaired_dir is not None:
            shutil.rmtree(self._repaired_dir, ignore_errors=True)
            self._repaired_dir = None

    def take_notices(self) -> list[str]:
        """What went wrong with the recording since the last call (oldest first): its
        damage at the start, then each stretch of lost frames as playback reaches it."""
        out = []
        while self._notices:
            out.append(self._notices.popleft())
        return out

    def _note_frame(self, stream: str, number: int) -> None:
        """Tell the recording's frame-number gaps as playback passes them."""
        prev = self._last_numbers.get(stream)
        self._last_numbers[stream] = number
        if self.report is None or prev is None or number <= prev + 1:
            return
        for d in self.report.damage:
            if d["kind"] != "frame_gap" or d.get("stream") != stream:
                continue
            first, last = d["frame_numbers"]
            key = (stream, first, last)
            if prev < first and last < number and key not in self._gaps_told:
                self._gaps_told.add(key)
                cause = [x["message"] for x in self.report.problems() if _overlaps(x.get("time_s"), d["time_s"])]
                self._notices.append(f"recording {self.bag}: {d['message']}"
                                     + (f"; the file is damaged there: {cause[0]}" if cause else ""))

    # --- start -----------------------------------------------------------------------------
    def _start(self, serial: str | None) -> None:
        rs = self._rs
        cfg = rs.config()
        if self.bag is not None:
            if not self.played_path.is_file():
                raise FileNotFoundError(f"recording {self.played_path} does not exist")
            # looping is done here (restart at the end): librealsense's own repeat pairs the
            # restarted depth frames with the previous pass's last colour frame
            cfg.enable_device_from_file(str(self.played_path), repeat_playback=False)
            # a recording holds what it holds: take its depth and colour streams as recorded
            cfg.enable_all_streams()
        else:
            devices = list(rs.context().query_devices())
            if not devices:
                raise NoDevice("no RealSense camera is connected" + (f" (wanted serial {serial})" if serial else ""))
            infos = [device_info(d) for d in devices]
            if serial is None:
                info = infos[0]
            else:
                match = [i for i in infos if i.serial == serial]
                if not match:
                    raise NoDevice(f"no RealSense camera with serial {serial} is connected (connected: "
                                   + (", ".join(i.serial for i in infos) or "none") + ")")
                info = match[0]
            msg = check_modes(self.streams, info.depth_modes, info.color_modes, info.usb_type)
            if msg:
                raise ValueError(f"{info.name} {info.serial}: {msg}")
            self.usb_type = info.usb_type
            cfg.enable_device(info.serial)
            s = self.streams
            cfg.enable_stream(rs.stream.depth, s.depth_size[0], s.depth_size[1], rs.format.z16, s.fps_depth)
            cfg.enable_stream(rs.stream.color, s.color_size[0], s.color_size[1], rs.format.bgr8, s.fps_color)
            if self.record_to is not None:
                cfg.enable_record_to_file(str(self.record_to))
        pipe = rs.pipeline()
        try:
            if self.bag is not None:
                # pace the playback before it starts (set after start, the first frames play in
                # real time and the pipeline can drop them), and hold it paused until both
                # sensors have started (else a first frame read before its sensor starts is lost)
                pb = cfg.resolve(rs.pipeline_wrapper(pipe)).get_device().as_playback()
                pb.set_real_time(self.real_time)
                pb.pause()
            profile = pipe.start(cfg)
            if self.bag is not None:
                profile.get_device().as_playback().resume()
        except RuntimeError as exc:
            what = f"recording {self.bag}" if self.bag is not None else "the camera"
            raise ValueError(f"librealsense could not start {what}: {exc}") from None
        self._pipe = pipe
        self._profile = profile
        dev = profile.get_device()
        self._device = dev
        ci = rs.camera_info
        if self.bag is not None:
            pb = dev.as_playback()
            pb.set_real_time(self.real_time)
            self._playback = pb
            self.usb_type = _info(dev, rs, ci.usb_type_descriptor)
        else:
            self._playback = None
        self.identity = DeviceIdentity(kind="recording" if self.bag is not None else "realsense",
                                       name=_info(dev, rs, ci.name, "RealSense"),
                                       serial=_info(dev, rs, ci.serial_number),
                                       firmware=_info(dev, rs, ci.firmware_version))
        kinds = {p.stream_type() for p in profile.get_streams()}
        if rs.stream.depth not in kinds or (rs.stream.color not in kinds and (self.bag is None or self.need_color)):
            pipe.stop()
            missing = " and ".join(k for k, t in (("depth", rs.stream.depth), ("colour", rs.stream.color))
                                   if t not in kinds)
            raise ValueError(f"{'recording ' + str(self.bag) if self.bag else 'the camera'}: the {missing} stream "
                             f"is missing") from None
        dprof = profile.get_stream(rs.stream.depth).as_video_stream_profile()
        cprof = profile.get_stream(rs.stream.color).as_video_stream_profile() if rs.stream.color in kinds else None
        self._dprof, self._cprof = dprof, cprof
        self.raw_depth_model = camera_model_from_intrinsics(dprof.get_intrinsics(), "depth")
        if cprof is not None:
            self.color_model = camera_model_from_intrinsics(cprof.get_intrinsics(), "color")
            self.raw_T_color_depth = T_from_extrinsics(dprof.get_extrinsics_to(cprof))
        else:                               # a depth-only recording (need_color=False)
            self.color_model = None
            self.raw_T_color_depth = None
            if self.align_mode != "none":
                pipe.stop()
                raise ValueError(f"recording {self.bag} has no colour stream to align the depth to")
        depth_sensor = dev.first_depth_sensor()
        self.depth_unit_mm = depth_unit_mm_from_scale(depth_sensor.get_depth_scale())
        self._depth_sensor = depth_sensor
        self._color_sensor = self._find_color_sensor(dev)
        self._color_format = cprof.format() if cprof is not None else None
        self._align = rs.align(rs.stream.color) if self.align_mode == "color" else None
        self._register = None
        if self.align_mode == "own":
            from app.devices.realsense.registration import DepthRegistration

            self._register = DepthRegistration(self.raw_depth_model, self.color_model, self.raw_T_color_depth)
        if self.align_mode != "none":
            self.depth_model = self.color_model
            self.T_color_depth = np.eye(4)
        else:
            self.depth_model = self.raw_depth_model
            self.T_color_depth = self.raw_T_color_depth

    def _find_color_sensor(self, dev):
        rs = self._rs
        for s in dev.query_sensors():
            if any(p.stream_type() == rs.stream.color for p in s.get_stream_profiles()):
                return s
        return None

    # --- frames ----------------------------------------------------------------------------
    def read(self, timeout_s: float = 1.0) -> FrameSet:
        if self.closed:
            raise DeviceDisconnected("the RealSense source is closed")
        rs = self._rs
        deadline = time.monotonic() + timeout_s
        while True:
            fs = self._wait(max(0.0, deadline - time.monotonic()))
            if fs is None and self._playback is not None and self.loop and self._ended():
                self._restart()
                fs = self._wait(max(0.001, deadline - time.monotonic()))
            # streams at different rates can give sets without one of them: wait for a whole one
            if fs is None or (fs.get_depth_frame() and (self._cprof is None or fs.get_color_frame())) \
                    or time.monotonic() >= deadline:
                break
        if fs is None:
            if self._playback is not None and self._ended():
                raise RecordingEnded(self._end_message())
            if self.bag is None and not self._device_connected():
                raise DeviceDisconnected(f"{self.identity.name} {self.identity.serial} was disconnected")
            raise TimeoutError(f"no frames from {self.identity.name} {self.identity.serial} within {timeout_s:g} s")
        if self._align is not None:
            fs = self._align.process(fs)
        d = fs.get_depth_frame()
        c = fs.get_color_frame() if self._cprof is not None else None
        if not d or (self._cprof is not None and not c):
            raise TimeoutError(f"no complete depth + colour frame set within {timeout_s:g} s")
        depth = np.array(d.get_data(), dtype=np.uint16, copy=True)
        if self._register is not None:
            z = self._register(depth.astype(np.float32) * np.float32(self.depth_unit_mm))
            depth = np.clip(np.round(z / np.float32(self.depth_unit_mm)), 0, 65535).astype(np.uint16)
        color, c_ts, c_num = None, float("nan"), -1
        if c is not None:
            color = np.array(c.get_data(), dtype=np.uint8, copy=True)
            if self._color_format == rs.format.rgb8:
                color = np.ascontiguousarray(color[..., ::-1])
            elif self._color_format not in (rs.format.bgr8,):
                raise ValueError(f"colour format {self._color_format} is not supported (record bgr8 or rgb8)")
            c_ts, c_num = float(c.get_timestamp()), int(c.get_frame_number())
        d_num = int(d.get_frame_number())
        if self.bag is not None:
            self.frames_read += 1
            self._note_frame("depth", d_num)
            if c is not None:
                self._note_frame("color", c_num)
        d_ts = float(d.get_timestamp())
        host_t = None
        if self.bag is None and d.get_frame_timestamp_domain() == rs.timestamp_domain.global_time:
            # librealsense's global time is this host's system clock (ms since the epoch):
            # the frame's age now, on the monotonic clock the pipeline measures with
            host_t = time.perf_counter() - max(0.0, time.time() - d_ts / 1000.0)
        return FrameSet(color=color, depth_raw=depth, depth_unit_mm=self.depth_unit_mm,
                        color_timestamp_ms=c_ts, depth_timestamp_ms=d_ts,
                        color_frame_number=c_num, depth_frame_number=d_num, host_time_s=host_t)

    def _end_message(self) -> str:
        """The end of the recording, in words: "ended", or "ended early" where the file is cut short."""
        n = f"{self.frames_read} frame set{'s' if self.frames_read != 1 else ''} played"
        cut = [d for d in (self.report.damage if self.report is not None else []) if d["kind"] == "truncated"]
        if cut:
            return (f"recording {self.bag} ended early ({n}): the file is cut short, what followed "
                    f"{(cut[0].get('time_s') or [None])[0] or 0:.3f} s into it is lost")
        return f"recording {self.bag} ended ({n})"

    def _ended(self) -> bool:
        return self._playback.current_status() == self._rs.playback_status.stopped

    def _wait(self, timeout_s: float):
        """The next frame set within ``timeout_s``, or None; a recording that has ended
        answers at once instead of after the whole timeout."""
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            step = left if self._playback is None else min(left, 0.05)
            try:
                ok, fs = self._pipe.try_wait_for_frames(max(1, int(round(step * 1000))))
            except RuntimeError as exc:
                raise DeviceDisconnected(f"{self.identity.name} {self.identity.serial}: {exc}") from None
            if ok:
                return fs
            if time.monotonic() >= deadline or (self._playback is not None and self._ended()):
                return None

    def raw_frameset(self, timeout_s: float = 2.0):
        """The next librealsense frame set as it comes (unconverted, unaligned), or None
        within ``timeout_s``: for benchmarks that run librealsense's own processing on it."""
        return self._wait(timeout_s)

    def _restart(self) -> None:
        """Play the recording again from its start (``loop``)."""
        try:
            self._pipe.stop()
        except RuntimeError:
            pass
        self._last_numbers.clear()
        self._start(None)

    def _device_connected(self) -> bool:
        rs = self._rs
        try:
            return any(_info(d, rs, rs.camera_info.serial_number) == self.identity.serial
                       for d in rs.context().query_devices())
        except RuntimeError:
            return False

    # --- controls --------------------------------------------------------------------------
    def _set(self, sensor, option, value, what: str) -> None:
        if self.bag is not None:
            raise ValueError(f"{what} cannot be changed on a recording")
        if sensor is None or not sensor.supports(option):
            raise ValueError(f"{self.identity.name} does not support {what}")
        if sensor.is_option_read_only(option):
            raise ValueError(f"{what} is read-only on {self.identity.name} right now")
        r = sensor.get_option_range(option)
        if not (r.min <= value <= r.max):
            raise ValueError(f"{what} must be within [{r.min:g}, {r.max:g}], got {value:g}")
        sensor.set_option(option, float(value))

    def set_emitter(self, enabled: bool, power_mw: float | None = None) -> None:
        """Turn the IR laser projector (emitter) on/off and optionally set its power (mW)."""
        opt = self._rs.option
        self._set(self._depth_sensor, opt.emitter_enabled, 1.0 if enabled else 0.0, "the emitter")
        if power_mw is not None:
            self._set(self._depth_sensor, opt.laser_power, float(power_mw), "the laser power")

    def set_auto_exposure(self, enabled: bool, exposure: float | None = None, gain: float | None = None,
                          sensor: str = "color") -> None:
        """Auto-exposure on (True) or locked (False) on the ``color`` or ``depth`` sensor, with
        an optional manual exposure (us) and gain (set after switching auto-exposure off)."""
        opt = self._rs.option
        s = self._color_sensor if sensor == "color" else self._depth_sensor
        self._set(s, opt.enable_auto_exposure, 1.0 if enabled else 0.0, f"{sensor} auto-exposure")
        if exposure is not None:
            self._set(s, opt.exposure, float(exposure), f"{sensor} exposure")
        if gain is not None:
            self._set(s, opt.gain, float(gain), f"{sensor} gain")

    def set_auto_white_balance(self, enabled: bool, white_balance_k: float | None = None) -> None:
        opt = self._rs.option
        self._set(self._color_sensor, opt.enable_auto_white_balance, 1.0 if enabled else 0.0, "auto white balance")
        if white_balance_k is not None:
            self._set(self._color_sensor, opt.white_balance, float(white_balance_k), "the white balance")

    def set_visual_preset(self, name: str) -> None:
        """A D400 visual preset by name: default, hand, high_accuracy, high_density, medium_density, ..."""
        presets = {n: getattr(self._rs.rs400_visual_preset, n) for n in dir(self._rs.rs400_visual_preset)
                   if not n.startswith("_") and n not in ("name", "value")}
        if name not in presets:
            raise ValueError(f"unknown visual preset {name!r}; choose from {', '.join(sorted(presets))}")
        self._set(self._depth_sensor, self._rs.option.visual_preset, float(int(presets[name])), "the visual preset")

    def lock_for_calibration(self, exposure: float | None = None, gain: float | None = None) -> None:
        """Lock colour auto-exposure and auto white balance (calibration captures need fixed ones)."""
        self.set_auto_exposure(False, exposure, gain, sensor="color")
        self.set_auto_white_balance(False)

    def options(self) -> dict:
        """Current values of the main options of both sensors (what the device supports)."""
        rs = self._rs
        out = {}
        for label, s in (("depth", self._depth_sensor), ("color", self._color_sensor)):
            if s is None:
                continue
            vals = {}
            for o in s.get_supported_options():
                try:
                    vals[str(o).split(".")[-1]] = float(s.get_option(o))
                except RuntimeError:
                    pass
            out[label] = vals
        return out

    # --- playback --------------------------------------------------------------------------
    def set_real_time(self, real_time: bool) -> None:
        if self._playback is None:
            raise ValueError("real-time pacing applies to recordings only")
        self.real_time = bool(real_time)
        self._playback.set_real_time(self.real_time)

    def duration_s(self) -> float | None:
        return self._playback.get_duration().total_seconds() if self._playback is not None else None

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self._pipe.stop()
        except RuntimeError:
            pass
        self._pipe = None
        self._drop_repaired()



def _overlaps(a, b) -> bool:
    """Do two (start, end) time spans in s overlap (None: open)?"""
    if not a or not b:
        return False
    a0, a1 = (a[0] if a[0] is not None else -1e300), (a[1] if a[1] is not None else 1e300)
    b0, b1 = (b[0] if b[0] is not None else -1e300), (b[1] if b[1] is not None else 1e300)
    return a0 <= b1 and b0 <= a1
