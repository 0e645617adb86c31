"""librealsense's align against our :class:`~app.devices.realsense.registration.DepthRegistration`:
time per frame and agreement, on a recording of the virtual rig (``python -m app.bench.registration``)."""

from __future__ import annotations

import numpy as np

from app.devices.realsense.registration import DepthRegistration


def run_bench(frames: int = 15) -> dict:
    """Median ms per frame of librealsense's align and of DepthRegistration, 848x480 -> 1280x720,
    on a recording of the virtual rig (written to a temporary folder)."""
    import statistics
    import tempfile
    import time
    from pathlib import Path

    from app.devices.realsense._loader import load_pyrealsense2
    from app.devices.realsense.record import export_rig_recording
    from app.devices.realsense.source import RealSenseSource
    from app.sim import make_rig

    rs = load_pyrealsense2()
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / "align.db3"
        rig = make_rig("wavy")
        export_rig_recording(rig, bag, frames)
        src = RealSenseSource(bag=bag, real_time=False)
        reg = DepthRegistration(src.depth_model, src.color_model, src.T_color_depth)
        align = rs.align(rs.stream.color)
        t_rs, t_own, agree = [], [], []
        for _ in range(frames):
            fs = src.raw_frameset(2.0)
            if fs is None:
                break
            fs.keep()
            t0 = time.perf_counter()
            out = align.process(fs)
            a = np.asanyarray(out.get_depth_frame().get_data())
            t_rs.append(time.perf_counter() - t0)
            depth = np.asanyarray(fs.get_depth_frame().get_data()).astype(np.float32) * np.float32(src.depth_unit_mm)
            t0 = time.perf_counter()
            b = reg(depth)
            t_own.append(time.perf_counter() - t0)
            both = (a > 0) & (b > 0)
            agree.append(float(np.median(np.abs(a[both] * src.depth_unit_mm - b[both]))))
        src.close()
    return {"frames": len(t_rs), "librealsense_align_ms": 1000 * statistics.median(t_rs),
            "own_registration_ms": 1000 * statistics.median(t_own),
            "median_abs_difference_mm": statistics.median(agree)}


if __name__ == "__main__":
    import json

    print(json.dumps(run_bench(), indent=1))
