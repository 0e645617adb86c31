"""A printed calibration board for the virtual rig: texture and ground truth.

Board frame (OpenCV's object-point convention): the board lies in its z = 0
plane, z pointing into the board (away from a camera that sees its printed
face). Checkerboard: origin at the first inner corner, x along the ``cols``
inner corners, y along the ``rows``. ChArUco: origin at the outer corner of the
square grid, chessboard corners at multiples of the square size from (1, 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from calibration.boards import BoardSpec

WHITE = 0.82  # matte paper reflectance
BLACK = 0.04  # matte black toner


@dataclass
class SimBoard:
    spec: BoardSpec
    T_world_board: np.ndarray
    texels_per_mm: float = 8.0
    margin_squares: float = 0.75

    def __post_init__(self) -> None:
        s = self.spec
        sq = s.square_mm
        m = self.margin_squares * sq
        if s.kind == "chess":
            # squares span [-sq, cols*sq] x [-sq, rows*sq] around the inner corners
            self.xlim = (-sq - m, s.cols * sq + m)
            self.ylim = (-sq - m, s.rows * sq + m)
        else:
            self.xlim = (-m, s.cols * sq + m)
            self.ylim = (-m, s.rows * sq + m)
        self._tex: np.ndarray | None = None

    @property
    def texture(self) -> np.ndarray:
        """The albedo texture, built on first use (a pose search makes hundreds of boards
        it never renders)."""
        if self._tex is None:
            self._tex = self._texture()
        return self._tex

    # --- geometry -------------------------------------------------------------------
    def corners_board(self) -> np.ndarray:
        """(N, 3) chessboard corner positions in the board frame (mm), OpenCV order."""
        s = self.spec
        sq = s.square_mm
        if s.kind == "chess":
            i, j = np.meshgrid(np.arange(s.cols), np.arange(s.rows))
            return np.stack([i.ravel() * sq, j.ravel() * sq, np.zeros(i.size)], axis=1)
        i, j = np.meshgrid(np.arange(1, s.cols), np.arange(1, s.rows))
        return np.stack([i.ravel() * sq, j.ravel() * sq, np.zeros(i.size)], axis=1)

    def corners_world(self) -> np.ndarray:
        c = self.corners_board()
        return c @ self.T_world_board[:3, :3].T + self.T_world_board[:3, 3]

    # --- appearance -----------------------------------------------------------------
    def _texture(self) -> np.ndarray:
        s = self.spec
        ppm = self.texels_per_mm
        w = int(round((self.xlim[1] - self.xlim[0]) * ppm))
        h = int(round((self.ylim[1] - self.ylim[0]) * ppm))
        if s.kind == "chess":
            # texel centre -> board coordinates, then the square index
            x = self.xlim[0] + (np.arange(w) + 0.5) / ppm
            y = self.ylim[0] + (np.arange(h) + 0.5) / ppm
            ix = np.floor(x / s.square_mm).astype(int) + 1
            iy = np.floor(y / s.square_mm).astype(int) + 1
            inx = (ix >= 0) & (ix <= s.cols)
            iny = (iy >= 0) & (iy <= s.rows)
            black = ((ix[None, :] + iy[:, None]) % 2 == 0) & inx[None, :] & iny[:, None]
            tex = np.where(black, BLACK, WHITE).astype(np.float32)
        else:
            dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, s.dictionary))
            board = cv2.aruco.CharucoBoard((s.cols, s.rows), s.square_mm, s.marker_mm, dictionary)
            margin_px = int(round(self.margin_squares * s.square_mm * ppm))
            img = board.generateImage((w, h), marginSize=margin_px, borderBits=1)
            tex = (BLACK + (WHITE - BLACK) * (img.astype(np.float32) / 255.0)).astype(np.float32)
        return tex

    def texture_coords(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Texel coordinates (for cv2.remap) of board-frame points (mm)."""
        ppm = self.texels_per_mm
        return ((x - self.xlim[0]) * ppm - 0.5).astype(np.float32), ((y - self.ylim[0]) * ppm - 0.5).astype(np.float32)
