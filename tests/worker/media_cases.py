"""Inputs built by the tests of issue 11: long videos from the bundled example's frames, still images."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tests.conftest import ROOT

EXAMPLE = ROOT / "examples" / "robot_dance"  # CC0, bundled: 64 frames at 30 fps, white on black


def ping_pong(n_src: int, n: int) -> np.ndarray:
    """Frame indices (n,) playing 0..n_src-1 forward then backward, repeatedly (no jump where it loops)."""
    cycle = np.concatenate([np.arange(n_src), np.arange(n_src - 2, 0, -1)])
    return np.resize(cycle, n)


def looped_video(path: Path, seconds: float = 10.0, fps: float = 30.0, source: Path = EXAMPLE / "video.mp4",
                 size: int | None = None) -> Path:
    """An H.264 MP4 of ``seconds`` × ``fps`` frames: the source clip's frames looped forth and back.

    ``size``: downscale the frames to at most this side (smaller files, faster tests).
    """
    from worker.video import read_frames
    from worker.video_out import write_mp4

    src = read_frames(source, num_frames=3000, max_output_side=size)
    n = int(round(seconds * fps))
    return write_mp4(path, src.rgb[ping_pong(src.num_frames, n)], fps)


def first_frame(source: Path = EXAMPLE / "video.mp4") -> np.ndarray:
    """The first decoded frame (H, W, 3) uint8 of a video."""
    from worker.video import read_frames

    return read_frames(source, num_frames=1).rgb[0]


def save_image(path: Path, rgb: np.ndarray, alpha: np.ndarray | None = None, **kw: object) -> Path:
    """Write rgb (H, W, 3) uint8 (with alpha (H, W) uint8) in the format of ``path``'s suffix."""
    from PIL import Image

    arr = rgb if alpha is None else np.concatenate([rgb, alpha[..., None]], axis=-1)
    Image.fromarray(arr).save(path, **kw)
    return path
