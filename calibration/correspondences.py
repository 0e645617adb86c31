"""One board pose's camera-projector correspondences: the board corners found in
the white frame of a Gray code capture, and their projector coordinates by local
homographies over the decoded code (:func:`calibration.graycode.corners_to_projector`),
with the per-pose figures (decode coverage, corners kept, homography residuals).

The same step serves every flow: ``omnisurface calibrate procam`` (captured
folders), the virtual rig's simulated calibration and the GUI's Gray code job.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.detect import Detection
from calibration.graycode import CornerProjection, Decoded, corners_to_projector
from calibration.procam import ProcamPose

#: local homography window: half its side is this fraction of the corner spacing (px) ...
WINDOW_SQUARES = 0.6
#: ... and at least this many camera px
MIN_HALF_WINDOW_PX = 6


def corner_spacing_px(det: Detection) -> float:
    """Median image distance (px) between corners that are neighbours along a board
    row (same board y, the next corner in x). Works for a full checkerboard and for a
    partial ChArUco view; falls back to the median nearest-neighbour distance when no
    two detected corners are row neighbours."""
    obj, px = det.object_mm, det.image_px
    if len(px) < 2:
        return float("nan")
    d_obj = np.diff(obj, axis=0)
    step = d_obj[:, 0]
    same_row = np.abs(d_obj[:, 1]) < 1e-9
    positive = same_row & (step > 0)
    if positive.any():
        square = step[positive].min()
        pairs = positive & np.isclose(step, square)
        return float(np.median(np.linalg.norm(np.diff(px, axis=0)[pairs], axis=1)))
    dist = np.linalg.norm(px[:, None, :] - px[None, :, :], axis=2)
    np.fill_diagonal(dist, np.inf)
    return float(np.median(dist.min(axis=1)))


def homography_window(spacing_px: float) -> tuple[int, int]:
    """``(half_window, min_points)`` of the local homographies for a corner spacing (px):
    a window of about 0.6 board squares, at least 6 px, and a quarter of its half-side
    squared decoded pixels (at least 20). An unknown spacing (NaN) gives the smallest window."""
    hw = MIN_HALF_WINDOW_PX
    if np.isfinite(spacing_px):
        hw = max(MIN_HALF_WINDOW_PX, int(round(WINDOW_SQUARES * spacing_px)))
    return hw, max(20, hw * hw // 4)


@dataclass
class PoseCorrespondences:
    """One pose's correspondences and figures.

    Attributes:
        name: the pose's name.
        detection: the board corners found in the white frame (camera px, board mm).
        decoded: the decoded Gray code.
        corners: projector coordinates of every detected corner (NaN where dropped).
        half_window_px: half side of the local homography windows (camera px).
    """

    name: str
    detection: Detection
    decoded: Decoded
    corners: CornerProjection
    half_window_px: int

    @property
    def kept(self) -> np.ndarray:
        """(N,) bool: the detected corners that have projector coordinates."""
        return self.corners.kept

    @property
    def dropped_px(self) -> np.ndarray:
        """(M, 2) camera px of the detected corners without projector coordinates."""
        return self.detection.image_px[~self.kept].reshape(-1, 2)

    @property
    def residual_median_px(self) -> float | None:
        """Median RMS residual of the kept corners' local homographies (projector px); None if none kept."""
        return float(np.nanmedian(self.corners.residual_px)) if self.kept.any() else None

    @property
    def residual_max_px(self) -> float | None:
        """Largest RMS residual of the kept corners' local homographies (projector px); None if none kept."""
        return float(np.nanmax(self.corners.residual_px)) if self.kept.any() else None

    def info(self, full_decode: bool = False) -> dict:
        """The pose's figures as stored with it (``ProcamPose.info``; the solver's
        ``per_pose`` report copies all but ``decode``): corners found and dropped, the
        median homography residual (projector px), and either the decode coverage of
        the lit pixels and the resolved bits (compact, the default), or the largest
        residual and the whole decode report (``full_decode``: captured image folders,
        where the per-bit reliabilities help to judge the captures)."""
        keep = self.kept
        out = {"corners_found": int(len(keep)), "corners_dropped": int((~keep).sum()),
               "homography_residual_px_median": self.residual_median_px}
        rep = self.decoded.report
        if full_decode:
            out.update({"homography_residual_px_max": self.residual_max_px, "decode": rep})
        else:
            out.update({"decode_valid_of_lit": round(rep["valid_of_lit"], 4), "resolved_bits": rep["resolved_bits"]})
        return out

    def pose(self, full_decode: bool = False) -> ProcamPose:
        """The kept corners as a :class:`ProcamPose` (board mm, camera px, projector px),
        with :meth:`info`."""
        det, keep = self.detection, self.kept
        return ProcamPose(self.name, det.object_mm[keep], det.image_px[keep], self.corners.proj_px[keep],
                          info=self.info(full_decode))

    def summary(self) -> str:
        """One line: decode coverage (% of lit pixels, % of the image), corners with
        projector coordinates, median homography residual (px)."""
        rep, keep = self.decoded.report, self.kept
        res = self.residual_median_px
        return (f"{self.name}: decoded {100 * rep['valid_of_lit']:.0f} % of lit pixels "
                f"({100 * rep['valid_fraction']:.0f} % of the image), "
                f"{int(keep.sum())}/{len(keep)} corners with projector coordinates, homography residual "
                f"median {res or float('nan'):.3f} px")


def pose_correspondences(name: str, det: Detection, dec: Decoded) -> PoseCorrespondences:
    """The board corners of ``det`` (found in the white frame) with their projector
    coordinates from the decoded Gray code ``dec``, by local homographies over windows
    of about 0.6 board squares (:func:`homography_window`)."""
    hw, min_points = homography_window(corner_spacing_px(det))
    cp = corners_to_projector(dec, det.image_px, half_window=hw, min_points=min_points)
    return PoseCorrespondences(name, det, dec, cp, hw)
