"""The preview MP4 of a job: input video | framed silhouettes | result from the front | result from the side.

The result panels are silhouettes rendered with the shared renderer: the front panel overlays the
result (blue) on the video's silhouette (red; both = white), so a reader sees at a glance where the
animation follows the video; the side panel shows depth motion the video cannot show.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from model.camera import fit_camera
from model.silhouette import FRAME_MARGIN, Framed, crop_and_resize, render_framed_silhouettes, render_silhouettes
from worker.video_out import Mp4Writer, write_mp4

#: Camera on the subject's left (+X) for the side panel.
SIDE_ROT = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])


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
    side = render_framed_silhouettes((seq_view - centre) @ SIDE_ROT.T + centre, faces, panel, oversample=2).masks
    overlay = np.stack([video_sil, np.minimum(video_sil, front), front], axis=-1)
    grey = lambda m: np.repeat(m[..., None], 3, axis=-1)  # noqa: E731
    frames = np.concatenate([video_crop, grey(video_sil), overlay, grey(side)], axis=2)
    return write_mp4(path, frames, fps)


def _resize(masks: np.ndarray, panel: int) -> np.ndarray:
    if masks.shape[-1] == panel:
        return masks
    s = masks.shape[-1]
    return crop_and_resize(masks, (0.0, 0.0, float(s)), panel)


def square_box(bounds: tuple[float, float, float, float], margin: float = FRAME_MARGIN) -> tuple[float, float, float]:
    """The framing box (x0, y0, side) of DESIGN.md §3 around pixel-edge ``bounds`` (y_lo, y_hi, x_lo, x_hi)."""
    y_lo, y_hi, x_lo, x_hi = bounds
    side = max(x_hi - x_lo, y_hi - y_lo, 1e-6) * float(margin)
    return 0.5 * (x_lo + x_hi) - 0.5 * side, 0.5 * (y_lo + y_hi) - 0.5 * side, side


def mask_bounds(masks: np.ndarray, threshold: float = 0.5) -> tuple[float, float, float, float] | None:
    """Pixel-edge bounds (y_lo, y_hi, x_lo, x_hi) of ``masks`` (T, H, W) > threshold over all frames, or None."""
    fg = np.asarray(masks) > threshold
    rows = np.flatnonzero(fg.any(axis=(0, 2)))
    cols = np.flatnonzero(fg.any(axis=(0, 1)))
    if rows.size == 0:
        return None
    return float(rows[0]), float(rows[-1] + 1), float(cols[0]), float(cols[-1] + 1)


def union_bounds(a: tuple | None, b: tuple | None) -> tuple | None:
    """The union of two :func:`mask_bounds` (either may be None)."""
    if a is None or b is None:
        return a if b is None else b
    return min(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), max(a[3], b[3])


class PreviewStream:
    """The preview of a long (chained-window) job, written chunk by chunk with the panels of
    :func:`write_preview`: one video box and one camera per result panel for the whole animation, so the
    panels do not jump between windows, and only one chunk of frames in memory.

    ``seq_view`` (n, M, 3) is the whole result in the camera's frame (the job keeps it anyway);
    ``video_box`` (x0, y0, side) frames the input video (the union of every window's subject).
    """

    def __init__(self, path: str | Path, seq_view: np.ndarray, faces: np.ndarray,
                 video_box: tuple[float, float, float], *, fps: float, panel: int = 256) -> None:
        self.seq, self.faces, self.video_box, self.panel = seq_view, np.asarray(faces), video_box, panel
        n = seq_view.shape[0]
        r = 2 * panel  # render above the panel size and area-average down (anti-aliased edges)
        sub = np.asarray(seq_view[:: max(1, n // 256)], dtype=np.float64)  # camera fit on <= ~256 frames
        self.centre = sub.reshape(-1, 3).mean(axis=0)
        self.cams = [fit_camera(sub, size=(r, r)), fit_camera(self._side(sub), size=(r, r))]
        bounds: list[tuple | None] = [None, None]
        for i in range(0, n, 64):  # projected vertex bounds = rendered bounds (pixel edges)
            chunk = np.asarray(seq_view[i : i + 64], dtype=np.float64)
            for j, x in enumerate((chunk, self._side(chunk))):
                uv = self.cams[j].project(x).reshape(-1, 2)
                b = (float(np.floor(uv[:, 1].min())), float(np.ceil(uv[:, 1].max())),
                     float(np.floor(uv[:, 0].min())), float(np.ceil(uv[:, 0].max())))
                bounds[j] = union_bounds(bounds[j], b)
        self.boxes = [square_box(b) for b in bounds]  # type: ignore[arg-type]
        self.writer = Mp4Writer(path, fps)
        self.written = 0

    def _side(self, x: np.ndarray) -> np.ndarray:
        return (x - self.centre) @ SIDE_ROT.T + self.centre

    def add(self, rgb: np.ndarray, masks: np.ndarray) -> None:
        """The next frames: input rgb (k, H, W, 3) uint8 and the video's full-resolution masks (k, H, W)."""
        k, p = rgb.shape[0], self.panel
        x = np.asarray(self.seq[self.written : self.written + k], dtype=np.float64)
        if x.shape[0] != k:
            raise ValueError(f"{k} frames given, {x.shape[0]} left in the result")
        video = np.stack([crop_and_resize(rgb[..., c].astype(np.float32) / 255.0, self.video_box, p)
                          for c in range(3)], axis=-1)
        sil = crop_and_resize(masks, self.video_box, p)
        front, side = (crop_and_resize(render_silhouettes(y, self.faces, cam), box, p)
                       for y, cam, box in zip((x, self._side(x)), self.cams, self.boxes, strict=True))
        overlay = np.stack([sil, np.minimum(sil, front), front], axis=-1)
        grey = lambda m: np.repeat(m[..., None], 3, axis=-1)  # noqa: E731
        frames = np.concatenate([video, grey(sil), overlay, grey(side)], axis=2)
        self.writer.write((np.clip(frames, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8))
        self.written += k

    def close(self, ok: bool = True) -> None:
        """Finish the file (``ok=False``: discard it)."""
        self.writer.__exit__(None if ok else RuntimeError, None, None)
