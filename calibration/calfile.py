"""Calibration files: the versioned JSON format of ``docs/calibration-format.md``.

A :class:`Calibration` holds everything the live path needs (colour camera,
projector, their relative pose, the depth camera and its pose), the solver
reports, and the raw observations so a solve can be re-run. Writes are atomic
(temporary file, fsync, rename), keep the file's mode and the previous file as a dated
backup (:mod:`calibration.fileio`), and never replace a file that changed on disk
since it was loaded with a stale copy (:func:`save_calibration`). The loader reads
only a regular file of at most :data:`MAX_FILE_BYTES`, checks every field against
its plausible range and names the offending one.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import stat
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from calibration.fileio import atomic_write_bytes
from calibration.models import DIST_LENGTHS, CameraModel

FORMAT = "omnisurface-calibration"
VERSION = 1
#: the top-level fields this app reads; others are kept in ``Calibration.extra`` and written back
KNOWN_FIELDS = frozenset({"format", "version", "created", "app_version", "device", "camera", "projector",
                          "T_proj_color", "depth", "T_color_depth", "depth_unit_mm", "depth_scale", "reports",
                          "observations", "projection_area", "robot_frame"})
#: the keys of a camera model object this app reads; others are kept and written back
MODEL_FIELDS = frozenset({"name", "K", "dist", "size"})
#: the largest calibration file the loader reads (bytes)
MAX_FILE_BYTES = 64 * 1024 * 1024
#: the deepest nesting of JSON arrays and objects the loader accepts
MAX_NESTING = 64
#: plausible ranges the loader holds every field to
MAX_IMAGE_PX = 16384          # image width and height, px
MAX_FOCAL_PER_SIZE = 100.0    # fx < 100 x width, fy < 100 x height
PRINCIPAL_RANGE = (-0.5, 1.5)  # cx in [-0.5, 1.5] x width, cy likewise
MAX_ABS_DIST = 1e3            # |each distortion coefficient|
MAX_TRANSLATION_MM = 1e5      # |t| of every rigid transform
DEPTH_UNIT_RANGE_MM = (0.01, 10.0)
DEPTH_SCALE_RANGE = (0.5, 2.0)
MAX_AREA_MM = 1e4             # each side of the projection area


@dataclass(frozen=True)
class FileIdentity:
    """What a calibration file was when it was loaded (or last saved): its resolved
    path, ``st_mtime_ns``, size and the SHA-256 of its bytes."""

    path: str
    mtime_ns: int
    size: int
    sha256: str


class CalibrationFileError(ValueError):
    """A calibration file is unreadable or invalid; the message names the file and field."""


class CalibrationSaveError(CalibrationFileError, OSError):
    """A save refused before anything was written (the file changed on disk since it was
    loaded, or the file to be replaced is not a calibration or not a regular file). An
    ``OSError`` too, so that whoever handles a failed write handles it (and a result
    can be saved elsewhere)."""


@dataclass
class Calibration:
    """A complete camera + projector (+ depth) calibration.

    Attributes:
        camera: the colour camera.
        projector: the projector as an inverse camera (None in a camera-only calibration).
        T_proj_color: 4x4, colour frame -> projector frame (mm); None with no projector.
        depth: the depth camera (None if unknown).
        T_color_depth: 4x4, depth frame -> colour frame (mm).
        depth_unit_mm: millimetres per raw depth unit (the device's).
        depth_scale: true depth / the device's depth (raw x its unit), estimated with
            ``T_color_depth`` from the board poses (:mod:`calibration.depth_extrinsics`);
            1 when not estimated. :meth:`depth_mm` applies it.
        device: identity of the camera it was made with (``kind``, ``name``, ``serial``).
        reports: solver reports (RMS px, per-view figures, ...), JSON-ready.
        observations: raw observations (corner pixels per pose, ...), JSON-ready.
        projection_area: the detected projection area and plane (added by the area step).
        robot_frame: the registered robot frame, ``{"version": 1, "T_plane_robot": 4x4, ...}``
            (robot frame -> plane frame, mm; added by the robot API's registration), or None.
        extra: top-level fields of the file this app does not know (kept, written back).
        model_extra: per camera model (``camera``, ``projector``, ``depth``), the keys of
            its object this app does not know (kept, written back).
        file: the file it was loaded from or last saved to (:class:`FileIdentity`), or
            None; :func:`save_calibration` checks it before replacing that file.
    """

    camera: CameraModel
    projector: CameraModel | None = None
    T_proj_color: np.ndarray | None = None
    depth: CameraModel | None = None
    T_color_depth: np.ndarray = field(default_factory=lambda: np.eye(4))
    depth_unit_mm: float = 1.0
    depth_scale: float = 1.0
    device: dict = field(default_factory=lambda: {"kind": "unknown", "name": "", "serial": ""})
    reports: dict = field(default_factory=dict)
    observations: dict = field(default_factory=dict)
    projection_area: dict | None = None
    robot_frame: dict | None = None
    created: str = ""
    app_version: str = ""
    extra: dict = field(default_factory=dict)
    model_extra: dict = field(default_factory=dict)
    file: FileIdentity | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if (self.projector is None) != (self.T_proj_color is None):
            raise ValueError("a calibration has both a projector model and T_proj_color, or neither")
        if self.T_proj_color is not None:
            self.T_proj_color = np.asarray(self.T_proj_color, dtype=np.float64)
        self.T_color_depth = np.asarray(self.T_color_depth, dtype=np.float64)

    @property
    def has_projector(self) -> bool:
        return self.projector is not None

    def depth_mm(self, frames) -> np.ndarray:
        """(h, w) float32 depth (mm, 0 = invalid) of a frame set (anything with ``depth_raw``
        and ``depth_unit_mm``): raw x the frame's unit x :attr:`depth_scale`. Every use of
        depth with this calibration goes through here."""
        return frames.depth_raw.astype(np.float32) * np.float32(float(frames.depth_unit_mm) * self.depth_scale)

    # --- building a record (the calibration steps write through these) -------------------

    @classmethod
    def for_camera(cls, camera: CameraModel, *, board: str, report: dict, device: dict,
                   app_version: str, camera_views=None, source: dict | None = None) -> "Calibration":
        """A camera-only calibration: the model, ``reports.camera`` and its observations
        (:func:`observations_record`)."""
        return cls(camera=camera, device=dict(device), reports={"camera": report},
                   observations=observations_record(board, camera.size, camera_views=camera_views, source=source),
                   app_version=app_version)

    @classmethod
    def for_procam(cls, procam, *, board: str, poses, device: dict, app_version: str,
                   camera_report: dict | None = None, camera_views=None, source: dict | None = None,
                   depth: CameraModel | None = None, T_color_depth=None, depth_unit_mm: float = 1.0,
                   depth_scale: float = 1.0, extra_reports: dict | None = None) -> "Calibration":
        """A camera + projector calibration from a
        :class:`~calibration.procam.ProcamCalibration` (its camera, projector,
        ``T_proj_color`` and report) and the poses it was solved from.

        ``reports`` holds ``camera`` (``camera_report``, left out when None), ``procam``
        and then ``extra_reports``; the depth camera (``depth``, ``T_color_depth``
        4x4 mm, ``depth_unit_mm``) comes from the device, or ``T_color_depth`` and
        ``depth_scale`` from their estimate (:mod:`app.calibrate.depth_estimate`).
        """
        reports = {} if camera_report is None else {"camera": camera_report}
        reports["procam"] = procam.report()
        reports.update(extra_reports or {})
        obs = observations_record(board, procam.camera.size, procam.projector.size, camera_views=camera_views,
                                  procam_poses=poses, source=source)
        return cls(camera=procam.camera, projector=procam.projector, T_proj_color=procam.T_proj_color, depth=depth,
                   T_color_depth=np.eye(4) if T_color_depth is None else np.array(T_color_depth, np.float64),
                   depth_unit_mm=float(depth_unit_mm), depth_scale=float(depth_scale), device=dict(device),
                   reports=reports, observations=obs, app_version=app_version)

    def set_projection_area(self, area) -> None:
        """Record the area step's result (a ``ProjectionArea`` or its JSON object)."""
        self.projection_area = area if isinstance(area, dict) or area is None else area.to_json()

    def _model_json(self, key: str, model: CameraModel | None):
        if model is None:
            return None
        return {**self.model_extra.get(key, {}), **model.to_json()}

    def to_json(self) -> dict:
        return {
            **self.extra,
            "format": FORMAT,
            "version": VERSION,
            "created": self.created or datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "app_version": self.app_version,
            "device": dict(self.device),
            "camera": self._model_json("camera", self.camera),
            "projector": self._model_json("projector", self.projector),
            "T_proj_color": self.T_proj_color.tolist() if self.T_proj_color is not None else None,
            "depth": self._model_json("depth", self.depth),
            "T_color_depth": self.T_color_depth.tolist(),
            "depth_unit_mm": self.depth_unit_mm,
            "depth_scale": self.depth_scale,
            "reports": self.reports,
            "observations": self.observations,
            "projection_area": self.projection_area,
            "robot_frame": self.robot_frame,
        }


def device_record(kind: str = "unknown", name: str = "", serial: str = "") -> dict:
    """The ``device`` object of a calibration made without a device identity (image
    folders: ``kind="images"``)."""
    return {"kind": kind, "name": name, "serial": serial}


def observations_record(board: str, camera_size, projector_size=None, camera_views=None, procam_poses=None,
                        source: dict | None = None) -> dict:
    """The ``observations`` object: ``board`` (its spec), ``camera_size`` and
    ``projector_size`` ([w, h] px), ``camera_views`` (board detections: ``name``,
    ``image_px``, ``ids``), ``procam_poses`` (:class:`~calibration.procam.ProcamPose`
    JSON), ``source``; the ones given as None are left out."""
    out = {"board": str(board), "camera_size": [int(v) for v in camera_size]}
    if projector_size is not None:
        out["projector_size"] = [int(v) for v in projector_size]
    if camera_views is not None:
        out["camera_views"] = [{"name": v.name, "image_px": v.image_px.tolist(), "ids": v.ids.tolist()}
                               for v in camera_views]
    if procam_poses is not None:
        out["procam_poses"] = [p.to_json() for p in procam_poses]
    if source is not None:
        out["source"] = source
    return out


# --- validation ------------------------------------------------------------------------

def _fail(path, fieldname: str, why: str):
    raise CalibrationFileError(f"{path}: field '{fieldname}': {why}")


def _short(value) -> str:
    r = repr(value)
    return r if len(r) <= 60 else r[:57] + "..."


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _number(path, name, v, lo: float, hi: float, what: str = "a number") -> float:
    """``v`` as a float if it is a finite number in [lo, hi], else the field is named."""
    if not (_is_number(v) and math.isfinite(v) and lo <= v <= hi):
        _fail(path, name, f"must be {what} between {lo:g} and {hi:g}, got {_short(v)}")
    return float(v)


def _finite_array(path, name, value, shape=None) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        _fail(path, name, "not a numeric array")
    if shape is not None and a.shape != shape:
        _fail(path, name, f"expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        _fail(path, name, "contains NaN or infinity")
    return a


def _rigid(path, name, value) -> np.ndarray:
    T = _finite_array(path, name, value, (4, 4))
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or not math.isclose(np.linalg.det(R), 1.0, abs_tol=1e-6):
        _fail(path, name, "rotation part is not orthonormal with determinant +1")
    if not np.allclose(T[3], [0, 0, 0, 1]):
        _fail(path, name, "last row must be (0, 0, 0, 1)")
    t = float(np.linalg.norm(T[:3, 3]))
    if t >= MAX_TRANSLATION_MM:
        _fail(path, name, f"translation of {t:.4g} mm is not plausible (below {MAX_TRANSLATION_MM:g} mm)")
    return T


def _camera(path, name, d) -> CameraModel:
    if not isinstance(d, dict):
        _fail(path, name, "expected an object with K, dist, size")
    for key in ("K", "dist", "size"):
        if key not in d:
            _fail(path, f"{name}.{key}", "missing")
    size = d["size"]
    if not (isinstance(size, list) and len(size) == 2
            and all(type(v) is int and 1 <= v <= MAX_IMAGE_PX for v in size)):
        _fail(path, f"{name}.size", f"expected [width, height] integers from 1 to {MAX_IMAGE_PX}, got {_short(size)}")
    w, h = size
    K = _finite_array(path, f"{name}.K", d["K"], (3, 3))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if fx <= 0 or fy <= 0:
        _fail(path, f"{name}.K", f"focal lengths must be positive, got fx={fx:g}, fy={fy:g}")
    if fx >= MAX_FOCAL_PER_SIZE * w or fy >= MAX_FOCAL_PER_SIZE * h:
        _fail(path, f"{name}.K", f"focal lengths fx={fx:g}, fy={fy:g} px are not plausible for a {w}x{h} image "
                                 f"(below {MAX_FOCAL_PER_SIZE:g} x the size)")
    lo, hi = PRINCIPAL_RANGE
    if not (lo * w <= cx <= hi * w and lo * h <= cy <= hi * h):
        _fail(path, f"{name}.K", f"principal point ({cx:g}, {cy:g}) px is not plausible for a {w}x{h} image "
                                 f"(within [{lo:g}, {hi:g}] x the size)")
    if abs(K[0, 1]) > fx:
        _fail(path, f"{name}.K", f"skew {K[0, 1]:g} is not plausible (at most fx)")
    dist = _finite_array(path, f"{name}.dist", d["dist"]).reshape(-1)
    if dist.size not in DIST_LENGTHS:
        _fail(path, f"{name}.dist", f"expected {DIST_LENGTHS} coefficients, got {dist.size}")
    if np.any(np.abs(dist) >= MAX_ABS_DIST):
        _fail(path, f"{name}.dist", f"coefficient {float(dist[np.argmax(np.abs(dist))]):g} is not plausible "
                                    f"(|k| below {MAX_ABS_DIST:g})")
    model_name = d.get("name", name)
    if not isinstance(model_name, str):
        _fail(path, f"{name}.name", f"expected a string, got {_short(model_name)}")
    try:
        return CameraModel(K=K, dist=dist, size=(w, h), name=model_name)
    except ValueError as exc:
        _fail(path, f"{name}.K", str(exc))


def _object(path, name, v) -> dict:
    """An optional JSON object: {} when absent or null."""
    if v is None:
        return {}
    if not isinstance(v, dict):
        _fail(path, name, f"expected an object, got {type(v).__name__}")
    return v


def _sub_version(path, name, v) -> None:
    if type(v) is not int or v < 1:
        _fail(path, name, f"expected the integer 1, got {_short(v)}")
    if v > 1:
        _fail(path, name, f"version {v} is newer than this app understands (1): made by a newer app version")


def _check_projection_area(path, a) -> None:
    """What :meth:`app.surface.area.ProjectionArea.from_json` relies on, in range."""
    if not isinstance(a, dict):
        _fail(path, "projection_area", "expected an object or null")
    _sub_version(path, "projection_area.version", a.get("version"))
    for key in ("T_color_plane", "size_mm"):
        if key not in a:
            _fail(path, f"projection_area.{key}", "missing")
    _rigid(path, "projection_area.T_color_plane", a["T_color_plane"])
    size = a["size_mm"]
    if not (isinstance(size, list) and len(size) == 2
            and all(_is_number(s) and math.isfinite(s) and 0 < s < MAX_AREA_MM for s in size)):
        _fail(path, "projection_area.size_mm",
              f"expected [width, height] mm, each above 0 and below {MAX_AREA_MM:g}, got {_short(size)}")
    for key in ("footprint_px", "footprint_plane_mm"):
        if a.get(key) is not None:
            _finite_array(path, f"projection_area.{key}", a[key], (4, 2))
    cc = a.get("cross_check_mm")
    if cc is not None:
        if not (isinstance(cc, list) and len(cc) == 4
                and all(x is None or (_is_number(x) and math.isfinite(x) and x >= 0) for x in cc)):
            _fail(path, "projection_area.cross_check_mm", f"expected 4 distances (mm) or nulls, got {_short(cc)}")
    _object(path, "projection_area.report", a.get("report"))


def _check_robot_frame(path, robot) -> None:
    if not isinstance(robot, dict):
        _fail(path, "robot_frame", "expected an object or null")
    _sub_version(path, "robot_frame.version", robot.get("version", 1))
    if "T_plane_robot" not in robot:
        _fail(path, "robot_frame.T_plane_robot", "missing")
    _rigid(path, "robot_frame.T_plane_robot", robot["T_plane_robot"])
    touches = robot.get("touches", 0)
    if type(touches) is not int or not 0 <= touches <= 1000:
        _fail(path, "robot_frame.touches", f"expected an integer from 0 to 1000, got {_short(touches)}")
    for key in ("rms_mm", "max_mm"):
        if robot.get(key) is not None:
            _number(path, f"robot_frame.{key}", robot[key], 0.0, MAX_TRANSLATION_MM, "a distance (mm)")


def calibration_from_json(d: Any, path: str | Path = "<memory>") -> Calibration:
    """Validate a parsed calibration file and build the :class:`Calibration`. Every
    field is held to its plausible range (the constants above); an error names the
    file and the field."""
    if not isinstance(d, dict):
        raise CalibrationFileError(f"{path}: not a calibration file (top level is not an object)")
    if d.get("format") != FORMAT:
        raise CalibrationFileError(f"{path}: not an Omnisurface calibration file "
                                   f"(format is {_short(d.get('format'))})")
    version = d.get("version")
    if type(version) is not int:               # a bool is not a version
        _fail(path, "version", f"expected the integer {VERSION}, got {_short(version)}")
    if version > VERSION:
        _fail(path, "version", f"made by a newer app version {_short(version)}; this app reads version {VERSION} "
                               "(the file is newer than this app: update Omnisurface to read it)")
    if version < VERSION:
        _fail(path, "version", f"expected {VERSION}, got {_short(version)}")
    if "camera" not in d:
        _fail(path, "camera", "missing")
    if (d.get("projector") is None) != (d.get("T_proj_color") is None):
        _fail(path, "projector" if d.get("projector") is None else "T_proj_color",
              "missing (a projector model and T_proj_color come together)")
    unit = d.get("depth_unit_mm", 1.0)
    if not (_is_number(unit) and math.isfinite(unit) and unit > 0):
        _fail(path, "depth_unit_mm", f"must be a positive number, got {_short(unit)}")
    unit = _number(path, "depth_unit_mm", unit, *DEPTH_UNIT_RANGE_MM, "a unit (mm)")
    scale = d.get("depth_scale", 1.0)
    if not (_is_number(scale) and math.isfinite(scale) and DEPTH_SCALE_RANGE[0] <= scale <= DEPTH_SCALE_RANGE[1]):
        _fail(path, "depth_scale", f"must be a number between {DEPTH_SCALE_RANGE[0]:g} and "
                                   f"{DEPTH_SCALE_RANGE[1]:g} (true depth / the device's), got {_short(scale)}")
    device = _object(path, "device", d.get("device"))
    for key in ("kind", "name", "serial"):
        if device.get(key) is not None and not isinstance(device[key], str):
            _fail(path, f"device.{key}", f"expected a string, got {_short(device[key])}")
    reports = _object(path, "reports", d.get("reports"))
    observations = _object(path, "observations", d.get("observations"))
    robot = d.get("robot_frame")
    if robot is not None:
        _check_robot_frame(path, robot)
    area = d.get("projection_area")
    if area is not None:
        _check_projection_area(path, area)
    model_extra = {}
    for key in ("camera", "projector", "depth"):
        m = d.get(key)
        if isinstance(m, dict) and set(m) - MODEL_FIELDS:
            model_extra[key] = {k: v for k, v in m.items() if k not in MODEL_FIELDS}
    return Calibration(
        camera=_camera(path, "camera", d["camera"]),
        projector=_camera(path, "projector", d["projector"]) if d.get("projector") is not None else None,
        T_proj_color=_rigid(path, "T_proj_color", d["T_proj_color"]) if d.get("T_proj_color") is not None else None,
        depth=_camera(path, "depth", d["depth"]) if d.get("depth") is not None else None,
        T_color_depth=_rigid(path, "T_color_depth", d.get("T_color_depth", np.eye(4).tolist())),
        depth_unit_mm=unit,
        depth_scale=float(scale),
        device=device,
        reports=reports,
        observations=observations,
        projection_area=area,
        robot_frame=robot,
        created=str(d.get("created", "")),
        app_version=str(d.get("app_version", "")),
        extra={k: v for k, v in d.items() if k not in KNOWN_FIELDS},
        model_extra=model_extra,
    )


# --- reading and writing ---------------------------------------------------------------

def _read_regular(path: Path, what: str = "cannot read") -> tuple[bytes, FileIdentity] | None:
    """The bytes of ``path`` and their identity; None when it does not exist. Only a
    regular file of at most :data:`MAX_FILE_BYTES` is read: a folder, a FIFO, a device
    or a socket is refused without being opened (and the open is non-blocking, should
    the path change in between)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise CalibrationFileError(f"{path}: {what} ({exc.strerror or exc})") from None
    if stat.S_ISDIR(st.st_mode):
        raise CalibrationFileError(f"{path}: is a folder, not a calibration file")
    if not stat.S_ISREG(st.st_mode):
        raise CalibrationFileError(f"{path}: is not a regular file (a FIFO, a device or a socket), "
                                   "not a calibration file")
    if st.st_size > MAX_FILE_BYTES:
        raise CalibrationFileError(f"{path}: is {st.st_size} bytes; a calibration file is at most "
                                   f"{MAX_FILE_BYTES // (1024 * 1024)} MB")
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise CalibrationFileError(f"{path}: {what} ({exc.strerror or exc})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise CalibrationFileError(f"{path}: is not a regular file, not a calibration file")
        chunks, n = [], 0
        while n <= MAX_FILE_BYTES:
            b = os.read(fd, min(1 << 20, MAX_FILE_BYTES + 1 - n))
            if not b:
                break
            chunks.append(b)
            n += len(b)
    except OSError as exc:
        raise CalibrationFileError(f"{path}: {what} ({exc.strerror or exc})") from None
    finally:
        os.close(fd)
    if n > MAX_FILE_BYTES:
        raise CalibrationFileError(f"{path}: is larger than {MAX_FILE_BYTES // (1024 * 1024)} MB, "
                                   "not a calibration file")
    data = b"".join(chunks)
    return data, FileIdentity(os.path.realpath(path), st.st_mtime_ns, len(data), hashlib.sha256(data).hexdigest())


def _nesting(obj) -> int:
    """The deepest nesting of lists and objects in ``obj`` (iterative; stops counting
    past :data:`MAX_NESTING`)."""
    deepest, stack = 0, [(obj, 1)]
    while stack:
        o, depth = stack.pop()
        if isinstance(o, dict):
            o = o.values()
        elif not isinstance(o, list):
            continue
        deepest = max(deepest, depth)
        if depth > MAX_NESTING:
            return depth
        stack.extend((c, depth + 1) for c in o if isinstance(c, (list, dict)))
    return deepest


def _parse(path, data: bytes):
    if b"\x00" in data:
        raise CalibrationFileError(f"{path}: is a binary file, not a calibration file (JSON text)")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise CalibrationFileError(f"{path}: is not UTF-8 text (at byte {exc.start}), "
                                   "not a calibration file") from None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CalibrationFileError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    except RecursionError:
        raise CalibrationFileError(f"{path}: JSON nested deeper than {MAX_NESTING} levels, "
                                   "not a calibration file") from None
    except ValueError as exc:                 # e.g. an integer of more than 4300 digits
        raise CalibrationFileError(f"{path}: not valid JSON ({exc})") from None
    if _nesting(d) > MAX_NESTING:
        raise CalibrationFileError(f"{path}: JSON nested deeper than {MAX_NESTING} levels, "
                                   "not a calibration file")
    return d


def load_calibration(path: str | Path) -> Calibration:
    """Read and validate a calibration file (a regular file of at most
    :data:`MAX_FILE_BYTES`, UTF-8 JSON nested at most :data:`MAX_NESTING` deep). The
    result remembers the file (:attr:`Calibration.file`)."""
    path = Path(path)
    got = _read_regular(path)
    if got is None:
        raise CalibrationFileError(f"{path}: cannot read (No such file or directory)")
    data, ident = got
    cal = calibration_from_json(_parse(path, data), path)
    cal.file = ident
    return cal


def _encode(d: dict) -> bytes:
    return (json.dumps(d, indent=1) + "\n").encode()


def _written(path: Path, data: bytes) -> FileIdentity:
    st = os.stat(path)
    return FileIdentity(os.path.realpath(path), st.st_mtime_ns, len(data), hashlib.sha256(data).hexdigest())


def save_calibration(cal: Calibration, path: str | Path, *, only=None) -> Path:
    """Write ``cal`` to ``path`` atomically, keeping the file's mode and the file it
    replaces as a dated backup (:func:`calibration.fileio.atomic_write_bytes`).
    Returns the path.

    A full save (``only`` None) onto the file ``cal`` was loaded from (or last saved
    to) is refused with :class:`CalibrationSaveError` (a :class:`CalibrationFileError`
    and an ``OSError``) when that file changed on disk since then: a stale copy never
    replaces a newer file. So is a save onto a path that is not a regular file.

    ``only`` (names of top-level fields, e.g. ``("robot_frame",)``): the file on disk is
    read again and only those fields are replaced by ``cal``'s, so whatever else it
    holds now (edits made since ``cal`` was loaded, fields and nested fields this app
    does not know) stays as it is on disk; a missing file is written in full."""
    path = Path(path)
    try:
        return _save(cal, path, only)
    except CalibrationSaveError:
        raise
    except CalibrationFileError as exc:
        raise CalibrationSaveError(str(exc)) from None


def _save(cal: Calibration, path: Path, only) -> Path:
    where = os.path.realpath(path)
    current = _read_regular(path, "cannot read the file to be replaced")
    ours = cal.file is not None and cal.file.path == where
    if only is None:
        if current is not None and ours and current[1].sha256 != cal.file.sha256:
            raise CalibrationSaveError(
                f"{path}: changed on disk since it was loaded; not replaced with the copy in memory "
                "(load it again to see the change, or save under another name)")
        data = _encode(cal.to_json())
        atomic_write_bytes(path, data, backup=True)
        cal.file = _written(path, data)
        return path
    only = tuple(only)
    bad = [f for f in only if f not in KNOWN_FIELDS or f in ("format", "version")]
    if bad:
        raise ValueError(f"save_calibration: cannot save only {bad}")
    mine = cal.to_json()
    if current is None:
        d = mine
    else:
        d = _parse(path, current[0])
        calibration_from_json(d, path)         # a file that is not a valid calibration is not merged into
        for f in only:
            d[f] = mine[f]
        calibration_from_json(d, path)
    data = _encode(d)
    atomic_write_bytes(path, data, backup=True)
    if current is None or (ours and current[1].sha256 == cal.file.sha256):
        # the file is now ``cal`` itself (written in full, or unchanged since loaded but
        # for these fields). After a merge of an edit made on disk it is not, and
        # ``cal.file`` is left as it was: a later full save of this copy is refused.
        cal.file = _written(path, data)
    return path
