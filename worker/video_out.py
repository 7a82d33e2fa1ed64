"""Encoding frames to H.264 MP4 with PyAV (silhouette videos, previews)."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import av
import numpy as np


def write_mp4(path: str | Path, frames: np.ndarray, fps: float, *, crf: int = 20) -> Path:
    """Write frames to an H.264 MP4 (yuv420p, plays everywhere).

    frames: (T, H, W) float in [0, 1] or uint8 greyscale, or (T, H, W, 3) uint8 RGB. Odd sizes are
    padded by one black row/column (yuv420p needs even sizes). Written to a temporary name first.
    """
    arr = np.asarray(frames)
    if arr.dtype != np.uint8:
        arr = (np.clip(arr, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    if arr.ndim == 3:
        arr = np.repeat(arr[..., None], 3, axis=-1)
    if arr.ndim != 4 or arr.shape[-1] != 3 or arr.shape[0] == 0:
        raise ValueError(f"frames must be (T, H, W) or (T, H, W, 3), got {arr.shape}")
    T, H, W, _ = arr.shape
    if H % 2 or W % 2:
        arr = np.pad(arr, ((0, 0), (0, H % 2), (0, W % 2), (0, 0)))
        T, H, W, _ = arr.shape
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.stem + ".tmp" + out.suffix)
    rate = Fraction(fps).limit_denominator(1001)
    with av.open(str(tmp), mode="w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=rate)
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        stream.options = {"crf": str(crf), "preset": "veryfast"}
        for frame in arr:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    tmp.replace(out)
    return out


class Mp4Writer:
    """An H.264 MP4 written frame chunk by frame chunk (for previews of long videos), like :func:`write_mp4`.

    ``with Mp4Writer(path, fps) as w: w.write(chunk)`` where a chunk is (k, H, W, 3) uint8 RGB with the
    same H, W every time; the file appears at ``path`` (renamed from a temporary name) when the block ends
    without an error.
    """

    def __init__(self, path: str | Path, fps: float, *, crf: int = 20) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = self.path.with_name(self.path.stem + ".tmp" + self.path.suffix)
        self.rate = Fraction(fps).limit_denominator(1001)
        self.crf = crf
        self.container = av.open(str(self.tmp), mode="w", format="mp4")
        self.stream = None
        self.frames = 0

    def write(self, chunk: np.ndarray) -> None:
        arr = np.asarray(chunk)
        if arr.dtype != np.uint8 or arr.ndim != 4 or arr.shape[-1] != 3:
            raise ValueError(f"chunks must be (k, H, W, 3) uint8, got {arr.shape} {arr.dtype}")
        H, W = arr.shape[1:3]
        if H % 2 or W % 2:
            arr = np.pad(arr, ((0, 0), (0, H % 2), (0, W % 2), (0, 0)))
        if self.stream is None:
            self.stream = self.container.add_stream("libx264", rate=self.rate)
            self.stream.width, self.stream.height, self.stream.pix_fmt = arr.shape[2], arr.shape[1], "yuv420p"
            self.stream.options = {"crf": str(self.crf), "preset": "veryfast"}
        for frame in arr:
            for packet in self.stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                self.container.mux(packet)
        self.frames += arr.shape[0]

    def __enter__(self) -> Mp4Writer:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        try:
            if exc_type is None and self.stream is not None:
                for packet in self.stream.encode():
                    self.container.mux(packet)
        finally:
            self.container.close()
        if exc_type is None and self.frames:
            self.tmp.replace(self.path)
        else:
            self.tmp.unlink(missing_ok=True)
