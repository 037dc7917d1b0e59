"""The calibration checkerboard (paper: 7x8 squares of 2 mm): its geometry.

Board frame (mm): x along the 7-square side, y along the 8-square side, z = x × y out of the
printed face, origin at the board centre. Square (i, j) (i = 0..6 along x, j = 0..7 along y) is
black when i + j is even. Inner corner (a, b) (a = 0..5, b = 0..6) lies at
``((a - 2.5) s, (b - 3) s, 0)``; corner arrays are ordered b-major (row b, then a), as OpenCV
returns them for ``pattern_size = (6, 7)``. The twin's scene renders it
(:mod:`metatwin.twin.models.scene`), the vision code detects it (:mod:`metatwin.control.vision.board`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from metatwin.core.errors import ConfigError

__all__ = ["BoardSpec"]


@dataclass(frozen=True)
class BoardSpec:
    """Checkerboard: ``squares_x`` x ``squares_y`` squares of ``square_mm``; white margin (mm)."""

    squares_x: int = 7
    squares_y: int = 8
    square_mm: float = 2.0
    margin_mm: float = 2.0

    def __post_init__(self) -> None:
        if self.squares_x < 3 or self.squares_y < 3:
            raise ConfigError(
                f"board: need at least 3x3 squares, got {self.squares_x}x{self.squares_y}"
            )
        if not self.square_mm > 0:
            raise ConfigError(f"board.square_mm must be > 0, got {self.square_mm!r}")

    @property
    def pattern_size(self) -> tuple[int, int]:
        """Inner corners (per row, per column), OpenCV's ``patternSize``."""
        return (self.squares_x - 1, self.squares_y - 1)

    @property
    def n_corners(self) -> int:
        return (self.squares_x - 1) * (self.squares_y - 1)

    def object_points(self) -> NDArray[np.float32]:
        """(C, 3) inner-corner positions in the board frame (mm), b-major order."""
        nx, ny = self.pattern_size
        a, b = np.meshgrid(np.arange(nx), np.arange(ny))
        x = (a.ravel() - (nx - 1) / 2.0) * self.square_mm
        y = (b.ravel() - (ny - 1) / 2.0) * self.square_mm
        return np.column_stack([x, y, np.zeros_like(x)]).astype(np.float32)

    def is_black(self, i: int, j: int) -> bool:
        """Colour of square (i, j) on the printed face."""
        return (i + j) % 2 == 0
