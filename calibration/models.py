"""Camera model containers shared by every device and solver.

A :class:`CameraModel` is data only (intrinsic matrix, OpenCV distortion
vector, image size). Devices report their factory or simulated intrinsics as a
``CameraModel``; solvers return one. Conventions (``../shared/DESIGN.md``):
pixel coordinates are OpenCV's, integer coordinates at pixel centres; the
distortion vector is OpenCV's ``(k1, k2, p1, p2[, k3[, k4, k5, k6]])``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Distortion vector lengths OpenCV understands (Brown-Conrady and rational).
DIST_LENGTHS = (4, 5, 8, 12, 14)


@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera with OpenCV (Brown-Conrady) lens distortion.

    Attributes:
        K: (3, 3) float64 intrinsic matrix ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` in px.
        dist: (N,) float64 OpenCV distortion vector, N in ``DIST_LENGTHS``.
        size: image size ``(width, height)`` in px.
    """

    K: np.ndarray
    dist: np.ndarray
    size: tuple[int, int]
    name: str = field(default="camera")

    def __post_init__(self) -> None:
        K = np.array(self.K, dtype=np.float64)
        dist = np.array(self.dist, dtype=np.float64).reshape(-1)
        if K.shape != (3, 3):
            raise ValueError(f"{self.name}: K must be 3x3, got shape {K.shape}")
        if not np.all(np.isfinite(K)) or not np.all(np.isfinite(dist)):
            raise ValueError(f"{self.name}: K and dist must be finite")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"{self.name}: focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
        if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0:
            raise ValueError(f"{self.name}: K must be upper triangular with K[2] = (0, 0, 1)")
        if dist.size not in DIST_LENGTHS:
            raise ValueError(f"{self.name}: dist must have one of {DIST_LENGTHS} coefficients, got {dist.size}")
        w, h = (int(v) for v in self.size)
        if w <= 0 or h <= 0:
            raise ValueError(f"{self.name}: size must be positive (width, height), got {self.size}")
        K.setflags(write=False)
        dist.setflags(write=False)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "size", (w, h))

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    def to_json(self) -> dict:
        return {"name": self.name, "K": self.K.tolist(), "dist": self.dist.tolist(), "size": list(self.size)}

    @classmethod
    def from_json(cls, d: dict) -> "CameraModel":
        return cls(K=np.asarray(d["K"]), dist=np.asarray(d["dist"]), size=tuple(d["size"]), name=d.get("name", "camera"))
