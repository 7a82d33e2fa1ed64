"""A video's display orientation: the quarter turn and mirror its display matrix asks for.

Phones record portrait video as landscape pixels plus a display matrix (the MP4 ``tkhd`` matrix,
FFmpeg's ``DISPLAYMATRIX`` side data) that players apply; FFmpeg's command-line tool applies it by
default (autorotate), but frames decoded through PyAV come unrotated. Segmenting them as they are
would hand the model a subject lying on its side, so every decoded frame is turned to its display
orientation first (:meth:`Orientation.apply`).

The matrix's 2×2 part (16.16 fixed point) is matched against the eight quarter-turn / mirror
layouts FFmpeg builds (``av_display_rotation_set`` with θ counter-clockwise, then
``av_display_matrix_flip`` for a horizontal mirror, which negates the first column). Anything else
(a rotation by an odd angle, a scaled matrix) is applied as the nearest quarter turn of
``VideoFrame.rotation`` and reported as a warning.
"""

from __future__ import annotations

from dataclasses import dataclass

import av
import numpy as np

_ONE = 1 << 16  # 1.0 in the matrix's 16.16 fixed point


@dataclass(frozen=True)
class Orientation:
    """Display transform of decoded pixels: ``np.rot90(img, turns)`` then, if ``mirror``, ``np.fliplr``."""

    turns: int = 0  # counter-clockwise quarter turns, 0-3
    mirror: bool = False
    exact: bool = True  # False: the matrix was not a quarter turn / mirror; ``turns`` is the nearest

    @property
    def degrees(self) -> int:
        """Counter-clockwise rotation applied, in degrees (0, 90, 180, 270)."""
        return 90 * self.turns

    @property
    def swaps_sides(self) -> bool:
        """Whether the displayed frame's width is the coded height."""
        return self.turns % 2 == 1

    def display_size(self, width: int, height: int) -> tuple[int, int]:
        """(width, height) as displayed, from the coded size; also the coded size from the displayed one
        (a quarter turn swaps both ways)."""
        return (height, width) if self.swaps_sides else (width, height)

    def apply(self, img: np.ndarray) -> np.ndarray:
        """An [H, W, ...] array (coded) as displayed."""
        if self.turns:
            img = np.rot90(img, self.turns)
        if self.mirror:
            img = img[:, ::-1]
        return np.ascontiguousarray(img)


def _layouts() -> dict[tuple[int, int, int, int], Orientation]:
    out = {}
    for turns in range(4):
        c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][turns]  # cos θ, sin θ for θ = 90° · turns
        a, b, cc, d = c, -s, s, c  # av_display_rotation_set: [[cos, -sin], [sin, cos]] (m[0], m[1], m[3], m[4])
        out[(a, b, cc, d)] = Orientation(turns, False)
        out[(-a, b, -cc, d)] = Orientation(turns, True)  # horizontal flip: the first column negated
    return out


_LAYOUTS = _layouts()


def display_matrix(frame: av.VideoFrame) -> np.ndarray | None:
    """The frame's 3×3 display matrix (int32, row-major), or None when it has none."""
    side = getattr(frame, "side_data", None)
    if side is None:
        return None
    for key, data in side.items():
        if str(key).endswith("DISPLAYMATRIX"):
            m = np.frombuffer(bytes(data), dtype="=i4")
            return m.reshape(3, 3) if m.size == 9 else None
    return None


def orientation_of(frame: av.VideoFrame) -> Orientation:
    """How to turn this decoded frame to its display orientation (identity when it has no matrix)."""
    m = display_matrix(frame)
    if m is None:
        return Orientation()
    key = tuple(int(v) for v in np.rint(np.array([m[0, 0], m[0, 1], m[1, 0], m[1, 1]]) / _ONE))
    exact = np.allclose([m[0, 0], m[0, 1], m[1, 0], m[1, 1]], np.array(key) * _ONE, atol=_ONE // 64)
    if exact and key in _LAYOUTS:
        return _LAYOUTS[key]
    turns = int(round(float(getattr(frame, "rotation", 0) or 0) / 90.0)) % 4
    return Orientation(turns, False, exact=False)
