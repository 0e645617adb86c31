"""librealsense's own post-processing chain, run offline on depth frames in mm.

The frames are fed through a ``pyrealsense2.software_device`` (a virtual depth
sensor), so the filters see real ``depth_frame`` objects with their units and
intrinsics, exactly as they would from a camera. The chain is the one
librealsense's post-processing documentation recommends for the D400 series:
depth -> disparity, spatial (edge-preserving), temporal, disparity -> depth, hole
filling. The filter objects persist across :meth:`LibrealsenseChain.refine`
calls, so the temporal filter really accumulates (recreating it every frame is
the common mistake that makes it do nothing); :meth:`reset` recreates them.

pyrealsense2 is imported lazily via :func:`app.devices.realsense.load_pyrealsense2`.
"""

from __future__ import annotations

import numpy as np

from app.devices.realsense._loader import load_pyrealsense2


class LibrealsenseChain:
    """Same interface as :class:`app.surface.refine.DepthRefiner`:
    ``refine((h, w) float mm, 0 = invalid) -> (h, w) float32 mm`` and ``reset()``.

    ``K`` is the 3x3 intrinsic matrix of the depth frames (the spatial and hole
    filters do not use it, but the frames carry it); ``depth_unit_mm`` the z16
    unit the frames are quantized to (1 mm, the D400 default); ``options`` maps
    filter name (``spatial``, ``temporal``, ``hole_filling``) to
    ``{rs.option name: value}`` overrides of librealsense's defaults.
    """

    def __init__(self, size: tuple[int, int], K: np.ndarray | None = None, depth_unit_mm: float = 1.0,
                 baseline_mm: float = 50.0, fps: int = 30, options: dict[str, dict[str, float]] | None = None) -> None:
        rs = load_pyrealsense2()
        self._rs = rs
        w, h = (int(size[0]), int(size[1]))
        if w < 2 or h < 2:
            raise ValueError(f"frame size must be at least 2x2, got {size}")
        if K is None:
            K = np.array([[w, 0, (w - 1) / 2], [0, w, (h - 1) / 2], [0, 0, 1]], float)
        self.size = (w, h)
        self.depth_unit_mm = float(depth_unit_mm)
        self.options = options or {}
        self._dev = rs.software_device()
        self._sensor = self._dev.add_sensor("Depth")
        intr = rs.intrinsics()
        intr.width, intr.height = w, h
        intr.fx, intr.fy, intr.ppx, intr.ppy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
        intr.model = rs.distortion.none
        intr.coeffs = [0.0] * 5
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid = rs.stream.depth, 0, 0
        vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = w, h, int(fps), 2, rs.format.z16
        vs.intrinsics = intr
        self._profile = self._sensor.add_video_stream(vs)
        self._sensor.add_read_only_option(rs.option.depth_units, self.depth_unit_mm / 1000.0)
        # without a stereo baseline the disparity transform silently passes depth through
        self._sensor.add_read_only_option(rs.option.stereo_baseline, float(baseline_mm))
        self._queue = rs.frame_queue(2, True)
        self._sensor.open(self._profile)
        self._sensor.start(self._queue)
        self._n = 0
        self._fps = int(fps)
        self._make_filters()

    def _make_filters(self) -> None:
        rs = self._rs
        self._to_disp = rs.disparity_transform(True)
        self._to_depth = rs.disparity_transform(False)
        self._spatial = rs.spatial_filter()
        self._temporal = rs.temporal_filter()
        self._holes = rs.hole_filling_filter()
        for name, filt in (("spatial", self._spatial), ("temporal", self._temporal),
                           ("hole_filling", self._holes)):
            for opt, val in self.options.get(name, {}).items():
                try:
                    filt.set_option(getattr(rs.option, opt), float(val))
                except (AttributeError, RuntimeError) as exc:
                    raise ValueError(f"cannot set {name} option {opt}={val}: {exc}") from None

    def reset(self) -> None:
        """Recreate the filters (the temporal filter forgets its history)."""
        self._make_filters()

    def refine(self, depth_mm: np.ndarray) -> np.ndarray:
        rs = self._rs
        z = np.asarray(depth_mm, dtype=np.float64)
        w, h = self.size
        if z.shape != (h, w):
            raise ValueError(f"depth frame must have shape {(h, w)}, got {z.shape}")
        z = np.where(np.isfinite(z) & (z > 0), z, 0.0)
        raw = np.ascontiguousarray(np.clip(np.round(z / self.depth_unit_mm), 0, 65535).astype(np.uint16))
        f = rs.software_video_frame()
        f.pixels = raw
        f.bpp, f.stride = 2, 2 * w
        f.timestamp = self._n * 1000.0 / self._fps
        f.domain = rs.timestamp_domain.hardware_clock
        f.frame_number = self._n
        f.profile = self._profile.as_video_stream_profile()
        self._n += 1
        self._sensor.on_video_frame(f)
        fr = self._queue.wait_for_frame(2000)
        x = self._to_disp.process(fr)
        x = self._spatial.process(x)
        x = self._temporal.process(x)
        x = self._to_depth.process(x)
        x = self._holes.process(x)
        d = x.as_depth_frame()
        out = np.asanyarray(d.get_data()).astype(np.float32) * np.float32(d.get_units() * 1000.0)
        return out

    def close(self) -> None:
        try:
            self._sensor.stop()
            self._sensor.close()
        except RuntimeError:
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
