"""Calibration board descriptions: ``chess:COLSxROWS:SQUARE_MM`` (inner corners)
and ``charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT`` (squares)."""

from __future__ import annotations

import re
from dataclasses import dataclass

_CHESS = re.compile(r"^chess:(\d+)x(\d+):([0-9.]+)$")
_CHARUCO = re.compile(r"^charuco:(\d+)x(\d+):([0-9.]+):([0-9.]+):(DICT_\w+)$")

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
            b = cls("chess", int(m[1]), int(m[2]), float(m[3]))
        else:
            m = _CHARUCO.match(spec.strip())
            if not m:
                raise ValueError(
                    f"bad board spec {spec!r}: use chess:COLSxROWS:SQUARE_MM (inner corners, e.g. chess:9x6:25) "
                    "or charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT (squares, e.g. charuco:5x7:40:20:DICT_6X6_250)")
            b = cls("charuco", int(m[1]), int(m[2]), float(m[3]), float(m[4]), m[5])
            if not 0 < b.marker_mm < b.square_mm:
                raise ValueError(f"bad board spec {spec!r}: the marker must be smaller than the square")
        if b.cols < 2 or b.rows < 2 or not b.square_mm > 0:
            raise ValueError(f"bad board spec {spec!r}: need at least 2x2 and a positive square size")
        return b

    def __str__(self) -> str:
        if self.kind == "chess":
            return f"chess:{self.cols}x{self.rows}:{self.square_mm:g}"
        return f"charuco:{self.cols}x{self.rows}:{self.square_mm:g}:{self.marker_mm:g}:{self.dictionary}"
