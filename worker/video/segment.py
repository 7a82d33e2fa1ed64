"""Segmentation of decoded frames into float silhouettes in [0, 1] (1 = subject)."""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from scipy import ndimage as ndi

from worker.errors import InvalidParameters, NoForeground
from worker.video.types import Segmentation, VideoFrames

#: Rec. 709 luma weights, applied to decoded sRGB values / 255 (the dev clips' mask rule).
REC709 = np.array([0.2126, 0.7152, 0.0722], np.float64)
#: Mean subject area (fraction of the frame) outside [MIN_AREA, MAX_AREA] raises ``no_foreground``.
MIN_AREA = 0.001
MAX_AREA = 0.95
#: Border ring used to estimate a uniform background: this fraction of the shorter side (>= 2 px).
BORDER_FRACTION = 0.02
#: The border is "uniform" when this share of its pixels lies within UNIFORM_TOL of their median.
UNIFORM_SHARE = 0.9
UNIFORM_TOL = 0.08
#: Background subtraction works at most at this resolution (longer side); masks are upsampled.
WORK_SIDE = 512
_CHUNK = 8  # frames per chunk in per-pixel passes, bounding float temporaries

Mode = Literal["auto", "alpha", "threshold", "chroma"]


def _luminance_masks(rgb: np.ndarray, threshold: float) -> np.ndarray:
    out = np.empty(rgb.shape[:3], np.float32)
    for i in range(0, rgb.shape[0], _CHUNK):
        lum = (rgb[i : i + _CHUNK] / 255.0) @ REC709
        out[i : i + _CHUNK] = lum > threshold
    return out


def _distance(rgb: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Euclidean RGB distance to ``ref`` ([3] or [H,W,3], 0..255), normalised to [0, 1]."""
    out = np.empty(rgb.shape[:3], np.float32)
    ref = np.asarray(ref, np.float32)
    for i in range(0, rgb.shape[0], _CHUNK):
        d = rgb[i : i + _CHUNK].astype(np.float32) - ref
        out[i : i + _CHUNK] = np.sqrt(np.einsum("...c,...c->...", d, d))
    out *= np.float32(1.0 / (255.0 * math.sqrt(3.0)))
    return out


def _ramp(d: np.ndarray, tol: float) -> np.ndarray:
    """Soft mask: 0 below tol/2, 1 above 3·tol/2, linear between (so mask >= 0.5 <=> d >= tol)."""
    return np.clip((d - 0.5 * tol) / tol, 0.0, 1.0, out=np.empty_like(d)).astype(np.float32, copy=False)


def _border_pixels(rgb: np.ndarray) -> np.ndarray:
    """Pixels [N,3] of the border ring of (up to 16 evenly spaced) frames."""
    T, H, W, _ = rgb.shape
    b = max(2, round(BORDER_FRACTION * min(H, W)))
    sel = rgb[np.unique(np.linspace(0, T - 1, min(T, 16)).round().astype(int))]
    parts = [sel[:, :b], sel[:, -b:], sel[:, b:-b, :b], sel[:, b:-b, -b:]]
    return np.concatenate([p.reshape(-1, 3) for p in parts])


def uniform_background(rgb: np.ndarray) -> np.ndarray | None:
    """The median border colour [3] (0..255) when the border is uniform, else None."""
    px = _border_pixels(rgb).astype(np.float32)
    key = np.median(px, axis=0)
    d = np.linalg.norm(px - key, axis=1) / (255.0 * math.sqrt(3.0))
    return key if np.mean(d <= UNIFORM_TOL) >= UNIFORM_SHARE else None


def _push_pull(img: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Fill unknown pixels of img [H,W,C] smoothly from known ones (pyramid push-pull)."""
    levels = [(img * known[..., None], known.astype(np.float64))]
    while max(levels[-1][1].shape) > 1:
        a, w = levels[-1]
        H, W = w.shape
        H2, W2 = (H + 1) // 2, (W + 1) // 2
        pa = np.zeros((H2 * 2, W2 * 2, a.shape[2]))
        pw = np.zeros((H2 * 2, W2 * 2))
        pa[:H, :W], pw[:H, :W] = a, w
        levels.append((pa.reshape(H2, 2, W2, 2, -1).sum((1, 3)), pw.reshape(H2, 2, W2, 2).sum((1, 3))))
    cur = None
    for a, w in reversed(levels):
        col = a / np.maximum(w, 1e-12)[..., None]
        if cur is not None:
            H, W = w.shape
            zoom = (H / cur.shape[0], W / cur.shape[1], 1)
            up = ndi.zoom(cur, zoom, order=1, mode="nearest", grid_mode=True)
            conf = np.clip(w, 0.0, 1.0)[..., None]
            col = conf * col + (1.0 - conf) * up[:H, :W]
        cur = col
    return cur


def _block_mean(rgb: np.ndarray, f: int) -> np.ndarray:
    T, H, W, C = rgb.shape
    H2, W2 = H // f, W // f
    x = rgb[:, : H2 * f, : W2 * f].reshape(T, H2, f, W2, f, C).mean((2, 4), dtype=np.float32)
    return np.clip(x + 0.5, 0, 255).astype(np.uint8)


def _background_subtraction(rgb: np.ndarray, tol: float, warnings: list[str]) -> np.ndarray:
    """Masks for a static camera: temporal median background, repaired where the subject stays.

    The median of each pixel over time is the background wherever the subject is absent most of
    the time. Where the subject stays put (a walk in place), the median shows the subject; such
    pixels lie inside the envelope of everything that moved (closed, holes filled). Inside it the
    background is re-estimated by push-pull interpolation from outside, and used wherever the
    median disagrees with that estimate.
    """
    T, H, W, _ = rgb.shape
    f = max(1, math.ceil(max(H, W) / WORK_SIDE))
    work = _block_mean(rgb, f) if f > 1 else rgb
    Tw, h, w, _ = work.shape
    sel = work[np.unique(np.linspace(0, Tw - 1, min(Tw, 64)).round().astype(int))]
    med = np.median(sel, axis=0).astype(np.float32)
    r = max(1, round(min(h, w) / 80))
    # 3×3 openings frame by frame (separable min/max filters) drop isolated noisy pixels
    moving = (_distance(work, med) > tol).view(np.uint8)
    ever = ndi.maximum_filter(ndi.minimum_filter(moving, size=(1, 3, 3)), size=(1, 3, 3)).any(0)
    if not ever.any():
        warnings.append("nothing moves: background subtraction needs a moving subject or a plain backdrop")
    envelope = ndi.binary_fill_holes(ndi.binary_closing(ever, iterations=r * 4, border_value=0))
    envelope = ndi.binary_dilation(envelope, iterations=r)
    bg = med
    if envelope.any() and not envelope.all():
        fill = _push_pull(med.astype(np.float64), ~envelope).astype(np.float32)
        off = np.linalg.norm(med - fill, axis=-1) / (255.0 * math.sqrt(3.0)) > tol
        bg = np.where((envelope & off)[..., None], fill, med)
    elif envelope.all():
        warnings.append("the moving region covers the whole frame (moving camera?)")
    masks = _ramp(_distance(work, bg), tol)
    # keep soft values only near a 3×3-opened core: the opening, then a 3×3 dilation (= one 5×5 max)
    core = ndi.minimum_filter((masks >= 0.5).view(np.uint8), size=(1, 3, 3))
    masks *= ndi.maximum_filter(core, size=(1, 5, 5))
    if f > 1:
        up = np.empty((T, H, W), np.float32)
        for i in range(T):
            z = ndi.zoom(masks[i], (H / h, W / w), order=1, grid_mode=True, mode="nearest")
            up[i] = np.clip(z, 0.0, 1.0)
        masks = up
    return masks


def segment(
    frames: VideoFrames,
    mode: Mode = "auto",
    *,
    chroma_rgb: tuple[int, int, int] | None = None,
    threshold: float = 0.05,
    tolerance: float = 0.1,
    check: bool = True,
) -> Segmentation:
    """Segment the subject of every frame into a float mask in [0, 1] (1 = subject).

    Modes:
    - ``alpha``: the decoded alpha channel.
    - ``threshold``: Rec. 709 luminance of the decoded sRGB values / 255 > ``threshold`` (black
      background, the official code's rule and the dev clips' ground truth); masks are 0 or 1.
    - ``chroma``: distance to ``chroma_rgb`` (0..255), as Euclidean RGB distance / (255·√3), soft
      ramp around ``tolerance`` (mask >= 0.5 where the distance >= ``tolerance``).
    - ``auto``: ``alpha`` when the frames carry non-opaque alpha; else, when the border ring is
      uniform (≥ 90 % of its pixels within 0.08 of its median colour): ``threshold`` if that colour
      is black (luminance ≤ 0.02), else ``uniform_background`` (chroma keyed on it); else
      ``background_subtraction`` for a static camera (temporal median, repaired where the subject
      stays; needs motion), with the same ramp at ``tolerance / 2``.

    ``check``: raise ``no_foreground`` (empty / tiny / fills_frame) when the mean area is outside
    [MIN_AREA, MAX_AREA] or no pixel reaches 0.5 in any frame.
    """
    rgb = frames.rgb
    if not 0.0 < threshold < 1.0:
        raise InvalidParameters("threshold", "threshold must be in (0, 1)")
    if not 0.0 < tolerance < 1.0:
        raise InvalidParameters("threshold", "tolerance must be in (0, 1)")
    warnings: list[str] = []
    key: tuple[int, int, int] | None = None
    if mode == "alpha":
        if frames.alpha is None:
            raise InvalidParameters("no_alpha_channel", "mode 'alpha' needs a video with an alpha channel")
        masks, method = np.clip(frames.alpha, 0.0, 1.0).astype(np.float32), "alpha"
    elif mode == "threshold":
        masks, method = _luminance_masks(rgb, threshold), "threshold"
    elif mode == "chroma":
        if chroma_rgb is None or len(chroma_rgb) != 3 or not all(0 <= int(c) <= 255 for c in chroma_rgb):
            raise InvalidParameters("chroma_rgb", "mode 'chroma' needs chroma_rgb = (r, g, b) in 0..255")
        key = tuple(int(c) for c in chroma_rgb)
        masks, method = _ramp(_distance(rgb, np.array(key)), tolerance), "chroma"
    elif mode == "auto":
        if frames.alpha is not None and float(frames.alpha.min()) < 1.0:
            masks, method = np.clip(frames.alpha, 0.0, 1.0).astype(np.float32), "alpha"
        else:
            bg = uniform_background(rgb)
            if bg is not None and float(bg @ REC709) / 255.0 <= 0.02:
                masks, method = _luminance_masks(rgb, threshold), "threshold"
            elif bg is not None:
                key = tuple(int(round(c)) for c in bg)
                masks, method = _ramp(_distance(rgb, bg), tolerance), "uniform_background"
            else:
                masks = _background_subtraction(rgb, tolerance / 2, warnings)
                method = "background_subtraction"
    else:
        raise InvalidParameters("mode", f"unknown segmentation mode {mode!r}")

    seg = _assess(masks, method, key, warnings)
    if check:
        _check_foreground(seg)
    return seg


def _assess(masks: np.ndarray, method: str, key, warnings: list[str]) -> Segmentation:
    T = masks.shape[0]
    area = masks.reshape(T, -1).mean(1, dtype=np.float64)
    binary = masks >= 0.5
    edge = binary[:, 0].any(1) | binary[:, -1].any(1) | binary[:, :, 0].any(1) | binary[:, :, -1].any(1)
    ious = []
    for i in range(T - 1):
        union = np.count_nonzero(binary[i] | binary[i + 1])
        ious.append(np.count_nonzero(binary[i] & binary[i + 1]) / union if union else 1.0)
    seg = Segmentation(
        masks=masks,
        method=method,
        area=area,
        edge_contact=float(edge.mean()),
        temporal_iou=float(np.mean(ious)) if ious else 1.0,
        background_rgb=key,
        warnings=warnings,
    )
    empty = int(np.count_nonzero(~binary.reshape(T, -1).any(1)))
    if empty and empty < T:
        warnings.append(f"{empty} of {T} frames have no subject")
    if seg.edge_contact > 0:
        warnings.append(f"the subject touches the frame border in {int(edge.sum())} of {T} frames")
    return seg


def _check_foreground(seg: Segmentation) -> None:
    mean_area = float(seg.area.mean())
    details = {"mean_area": mean_area, "method": seg.method}
    if not (seg.masks >= 0.5).any():
        raise NoForeground("empty", f"no subject found ({seg.method})", **details)
    if mean_area < MIN_AREA:
        msg = f"the subject covers {mean_area:.4%} of the frame (< {MIN_AREA:.1%})"
        raise NoForeground("tiny", msg, **details)
    if mean_area > MAX_AREA:
        raise NoForeground(
            "fills_frame",
            f"the subject covers {mean_area:.1%} of the frame (> {MAX_AREA:.0%}): no background found",
            **details,
        )
