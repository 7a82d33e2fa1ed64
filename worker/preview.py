"""The preview MP4 of a job: input video | framed silhouettes | result from the front | result from the side.

The result panels are silhouettes rendered with the shared renderer: the front panel overlays the
result (blue) on the video's silhouette (red; both = white), so a reader sees at a glance where the
animation follows the video; the side panel shows depth motion the video cannot show.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from model.silhouette import Framed, crop_and_resize, render_framed_silhouettes
from worker.video_out import write_mp4


def write_preview(
    path: str | Path,
    rgb: np.ndarray,
    framed: Framed,
    seq_view: np.ndarray,
    faces: np.ndarray,
    size: int,
    *,
    fps: float,
    panel: int = 256,
) -> Path:
    """rgb (T, H, W, 3) uint8 input frames, framed video masks, seq_view (T, N, 3) result in the camera's frame."""
    T = seq_view.shape[0]
    video_crop = np.stack(
        [crop_and_resize(rgb[..., c].astype(np.float32) / 255.0, framed.box, panel) for c in range(3)], axis=-1
    )[:T]
    video_sil = _resize(framed.masks[:T], panel)
    front = render_framed_silhouettes(seq_view, faces, panel, oversample=2).masks
    centre = seq_view.reshape(-1, 3).mean(axis=0)
    side_rot = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])  # camera on the subject's left (+X)
    side = render_framed_silhouettes((seq_view - centre) @ side_rot.T + centre, faces, panel, oversample=2).masks
    overlay = np.stack([video_sil, np.minimum(video_sil, front), front], axis=-1)
    grey = lambda m: np.repeat(m[..., None], 3, axis=-1)  # noqa: E731
    frames = np.concatenate([video_crop, grey(video_sil), overlay, grey(side)], axis=2)
    return write_mp4(path, frames, fps)


def _resize(masks: np.ndarray, panel: int) -> np.ndarray:
    if masks.shape[-1] == panel:
        return masks
    s = masks.shape[-1]
    return crop_and_resize(masks, (0.0, 0.0, float(s)), panel)
