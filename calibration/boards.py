"""Calibration board descriptions: ``chess:COLSxROWS:SQUARE_MM`` (inner corners)
and ``charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT`` (squares)."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import cv2

_CHESS = re.compile(r"^chess:(\d{1,6})x(\d{1,6}):([0-9.]+)$")
_CHARUCO = re.compile(r"^charuco:(\d{1,6})x(\d{1,6}):([0-9.]+):([0-9.]+):(DICT_\w+)$")

#: the corners (chess) or squares (ChArUco) a board may have per side: a real board has a
#: handful to a few dozen; beyond this its model alone would fill the memory
MIN_SIDE, MAX_SIDE = 2, 100
#: the square sizes (mm) a board spec may give
MIN_SQUARE_MM, MAX_SQUARE_MM = 0.1, 1000.0


def _aruco_dictionaries() -> list[str]:
    return sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and isinstance(getattr(cv2.aruco, n), int))


def _listed(names: list[str]) -> str:
    """The dictionaries once each (OpenCV spells the AprilTag ones in two cases)."""
    return ", ".join(n for n in names if n == n.upper() or n.upper() not in names)


def _mm(text: str, spec: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"bad board spec {spec!r}: {text!r} is not a number of mm") from None
    if not (math.isfinite(v) and MIN_SQUARE_MM <= v <= MAX_SQUARE_MM):
        raise ValueError(f"bad board spec {spec!r}: sizes must lie between {MIN_SQUARE_MM:g} and "
                         f"{MAX_SQUARE_MM:g} mm, got {text}")
    return v

#: the board the GUI offers and the virtual rig holds unless told otherwise (9 x 6 inner corners, 18 mm)
DEFAULT_BOARD = "chess:9x6:18"


@dataclass(frozen=True)
class BoardSpec:
    """A planar calibration board.

    ``kind`` is ``chess`` (``cols`` x ``rows`` inner corners) or ``charuco``
    (``cols`` x ``rows`` squares, ArUco markers of ``marker_mm`` from ``dictionary``).
    """

    kind: str
    cols: int
    rows: int
    square_mm: float
    marker_mm: float = 0.0
    dictionary: str = ""

    @classmethod
    def parse(cls, spec: str) -> "BoardSpec":
        m = _CHESS.match(spec.strip())
        if m:
            b = cls("chess", int(m[1]), int(m[2]), _mm(m[3], spec))
        else:
            m = _CHARUCO.match(spec.strip())
            if not m:
                raise ValueError(
                    f"bad board spec {spec!r}: use chess:COLSxROWS:SQUARE_MM (inner corners, e.g. chess:9x6:25) "
                    "or charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT (squares, e.g. charuco:5x7:40:20:DICT_6X6_250)")
            b = cls("charuco", int(m[1]), int(m[2]), _mm(m[3], spec), _mm(m[4], spec), m[5])
            if not 0 < b.marker_mm < b.square_mm:
                raise ValueError(f"bad board spec {spec!r}: the marker must be smaller than the square")
        what = "inner corners" if b.kind == "chess" else "squares"
        if not (MIN_SIDE <= b.cols <= MAX_SIDE and MIN_SIDE <= b.rows <= MAX_SIDE):
            raise ValueError(f"bad board spec {spec!r}: a board has {MIN_SIDE} to {MAX_SIDE} {what} per side, "
                             f"got {b.cols}x{b.rows}")
        if b.kind == "charuco":
            known = _aruco_dictionaries()
            if b.dictionary not in known:
                raise ValueError(f"bad board spec {spec!r}: unknown ArUco dictionary {b.dictionary}; OpenCV has "
                                 + _listed(known))
            n_markers = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, b.dictionary)).bytesList.shape[0]
            if b.cols * b.rows // 2 > n_markers:
                raise ValueError(f"bad board spec {spec!r}: a {b.cols}x{b.rows} ChArUco board needs "
                                 f"{b.cols * b.rows // 2} markers, {b.dictionary} has {n_markers}")
        return b

    def __str__(self) -> str:
        if self.kind == "chess":
            return f"chess:{self.cols}x{self.rows}:{self.square_mm:g}"
        return f"charuco:{self.cols}x{self.rows}:{self.square_mm:g}:{self.marker_mm:g}:{self.dictionary}"
