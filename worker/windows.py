"""Chained windows for videos longer than the model's T frames: the plan, the cross-fade and the seams.

A video of ``n`` frames (n > T) is cut into windows of T frames that start every ``T - overlap``
frames, so consecutive windows share ``overlap`` frames and no frame lies in more than two windows
(``overlap <= T / 2``). The last window starts on the same grid and holds the frames that are left
(more than ``overlap`` of them); the model still sees T frames, its last real frame held.

Window ``k + 1`` is conditioned on the result of window ``k`` at the first shared frame, so where
the two meet they start from the same pose; over the shared frames the result fades from window ``k``
to window ``k + 1`` with a raised-cosine weight (:func:`crossfade_weights`), which leaves the pure
frames on either side untouched and has zero slope at both ends.

:class:`Stitcher` writes each window's frames into one preallocated (n, M, 3) float32 sequence as the
windows arrive, so a job holds one window's working data plus the output positions it must export.
:func:`seam_velocity` measures what a seam does to the motion (the acceptance figure of issue 11).
Nothing here imports torch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_CHUNK = 64  # frames per chunk of the seam measurement

__all__ = ["Stitcher", "Window", "blend_into", "crossfade_weights", "plan_windows", "seam_velocity", "window_count"]


@dataclass(frozen=True)
class Window:
    """One window of a plan: frames ``start .. stop-1`` of the chosen span (``stop - start <= size``)."""

    index: int
    start: int  # first frame (index into the animated span, 0 = the first frame used)
    stop: int  # one past the last real frame
    size: int  # T: frames the model sees (real frames, then the last one held)
    overlap: int  # frames shared with the previous window (0 for the first)

    @property
    def frames(self) -> int:
        """Real frames in the window."""
        return self.stop - self.start


def window_count(n: int, T: int, overlap: int) -> int:
    """Windows needed for ``n`` frames: 1 when n <= T, else 1 + ceil((n - T) / (T - overlap))."""
    _check(T, overlap)
    if n <= T:
        return 1
    stride = T - overlap
    return 1 + -(-(n - T) // stride)


def plan_windows(n: int, T: int, overlap: int) -> list[Window]:
    """The windows covering frames 0..n-1 (see the module docstring)."""
    if n < 1:
        raise ValueError("n must be >= 1")
    L = window_count(n, T, overlap)
    stride = T - overlap
    return [
        Window(index=k, start=k * stride, stop=min(k * stride + T, n), size=T, overlap=0 if k == 0 else overlap)
        for k in range(L)
    ]


def crossfade_weights(overlap: int) -> np.ndarray:
    """Weights (overlap,) of the next window on the shared frames: 0.5 (1 - cos(pi (j + 1) / (overlap + 1))).

    They rise from 0 (the frame before the overlap, all previous window) to 1 (the frame after it, all
    next window), symmetric about one half, with zero slope at both ends.
    """
    j = np.arange(1, overlap + 1, dtype=np.float64)
    return 0.5 * (1.0 - np.cos(np.pi * j / (overlap + 1)))


def blend_into(shared: np.ndarray, frames: np.ndarray) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """The next window's ``frames`` (t, M, 3) made to start from ``shared`` (o, M, 3), the previous window's
    frames on the o shared frames (o < t), before it is refined.

    Returns ``(start, (shared, weights))``: ``start`` is ``frames`` translated so its shared frames' mean
    position is ``shared``'s (as :meth:`Stitcher.add` aligns) and cross-faded from ``shared`` over the shared
    frames, so it meets the previous window as the stitched result will; ``weights`` (o,) are the previous
    window's share of each shared frame in that cross-fade (1 - :func:`crossfade_weights`), the anchor
    weights of the refinement that follows.
    """
    shared = np.asarray(shared, dtype=np.float64)
    o = shared.shape[0]
    if not 0 < o < frames.shape[0] or shared.shape[1:] != frames.shape[1:]:
        raise ValueError(f"shared {shared.shape} and frames {frames.shape}")
    x, _ = _fade_in(shared, np.asarray(frames, dtype=np.float64), align=True)
    return x, (shared, 1.0 - crossfade_weights(o))


def _fade_in(prev: np.ndarray, frames: np.ndarray, align: bool) -> tuple[np.ndarray, np.ndarray]:
    """``frames`` (t, M, 3) cross-faded from ``prev`` (o, M, 3) over their first o frames, after translating
    them so their first o frames' mean position is ``prev``'s when ``align`` -> (new frames, shift (3,)),
    in the dtype of ``frames`` (float32 at least)."""
    o = prev.shape[0]
    dt = np.result_type(frames.dtype, np.float32)
    shift = np.zeros(3, dtype=dt)
    if align:
        shift = (prev.mean(axis=(0, 1)) - frames[:o].mean(axis=(0, 1))).astype(dt)
    x = frames.astype(dt) + shift
    w = crossfade_weights(o).astype(dt)[:, None, None]
    x[:o] = (1.0 - w) * prev + w * x[:o]
    return x, shift


def _check(T: int, overlap: int) -> None:
    if T < 2:
        raise ValueError("T must be >= 2")
    if not 1 <= overlap <= T // 2:
        raise ValueError(f"overlap must be in [1, {T // 2}] for T = {T}, got {overlap}")


class Stitcher:
    """The output sequence (n, M, 3) float32, written window by window with cross-faded overlaps."""

    def __init__(self, n: int, m: int) -> None:
        self.seq = np.zeros((n, m, 3), dtype=np.float32)
        self.written = 0  # frames 0..written-1 hold values

    def add(self, window: Window, frames: np.ndarray, align: bool = False) -> np.ndarray:
        """Write ``frames`` (window.frames, M, 3) of ``window``; its first ``window.overlap`` frames are
        blended with what the previous window wrote there. Returns the translation (3,) applied.

        ``align``: first translate the whole window so that its shared frames' mean position is the
        previous window's there. The framing rule fixes a video's subject only up to translation and
        scale, so two windows animated (or refined) independently may place the subject differently;
        a cross-fade between two placements drags every frame of the earlier window's union box (and
        the motion) sideways. One translation for the window leaves its own silhouettes unchanged.
        """
        if frames.shape[0] != window.frames or frames.shape[1:] != self.seq.shape[1:]:
            raise ValueError(f"window {window.index}: frames {frames.shape}, expected ({window.frames}, ...)")
        o = window.overlap
        if window.start + o != self.written and not (window.index == 0 and self.written == 0):
            raise ValueError(f"window {window.index} starts at {window.start}; {self.written} frames written")
        shift = np.zeros(3, dtype=np.float32)
        if o:
            frames, shift = _fade_in(self.seq[window.start : window.start + o], frames, align)
        self.seq[window.start : window.stop] = frames
        self.written = window.stop
        return shift


def seam_velocity(seq: np.ndarray, windows: list[Window]) -> tuple[float, list[dict[str, float]]]:
    """How much each seam changes the motion of ``seq`` (n, M, 3).

    Velocity ``v_t = x_{t+1} - x_t`` per vertex. Inside the windows means the frame steps that touch no
    shared frame. At a seam whose shared frames are ``a .. b-1`` the velocity jump is ``|v_t - v_{t-1}|``
    per vertex for every ``t`` in ``a-1 .. b`` (every velocity change the blend can cause); the seam
    reports its largest mean over vertices (``jump``) and, over the vertices' 95th percentile
    (``jump_p95``), each divided by the mean ``|v_t|`` inside the two windows that meet there
    (``ratio``, ``ratio_p95``; ``reference``) and by the mean over all windows (``ratio_global``);
    ``ratio_inside`` is the largest such jump on the two windows' own frames, away from shared frames,
    over the same reference: the model's motion without a seam.

    Returns ``(mean |v| inside all windows, [one dict per seam])``.
    """
    n = seq.shape[0]
    if n < 3:
        return 0.0, []
    inside = np.ones(n - 1, dtype=bool)
    for w in windows[1:]:
        inside[max(0, w.start - 1) : min(n - 1, w.start + w.overlap)] = False  # steps touching a shared frame
    speed_sum = np.zeros(n - 1)  # per step: sum over vertices of |v_t|
    m = seq.shape[1]
    for i in range(0, n - 1, _CHUNK):  # in chunks: no float64 copy of the whole sequence
        x = np.asarray(seq[i : min(n, i + _CHUNK + 1)], dtype=np.float64)
        speed_sum[i : i + x.shape[0] - 1] = np.linalg.norm(np.diff(x, axis=0), axis=-1).sum(axis=1)

    def mean_speed(lo: int, hi: int) -> float:  # mean |v| over inside steps lo..hi-1
        sel = inside[lo:hi]
        return float(speed_sum[lo:hi][sel].sum() / (m * sel.sum())) if sel.any() else float("nan")

    reference = mean_speed(0, n - 1)
    seams = []
    for k, w in enumerate(windows[1:], start=1):
        a, b = w.start, w.start + w.overlap
        lo, hi = max(1, a - 1), min(n - 2, b)
        x = np.asarray(seq[lo - 1 : hi + 2], dtype=np.float64)
        jump = np.linalg.norm(x[2:] - 2.0 * x[1:-1] + x[:-2], axis=-1)  # (hi - lo + 1, M): |v_t - v_{t-1}|
        worst = float(jump.mean(axis=1).max())
        worst95 = float(np.percentile(jump, 95, axis=1).max())
        local = mean_speed(windows[k - 1].start, min(n - 1, w.stop))
        local = max(local, 1e-30)
        # The same statistic on the two windows' own frames, away from any shared frame: what the model's
        # motion does without a seam (a jittery motion changes its velocity every frame).
        own = [t for t in range(max(1, windows[k - 1].start), min(n - 1, w.stop)) if inside[t] and inside[t - 1]]
        inside_jump = 0.0
        for i in range(0, len(own), _CHUNK):
            ts = np.asarray(own[i : i + _CHUNK])
            xs = [np.asarray(seq[ts + d], dtype=np.float64) for d in (-1, 0, 1)]
            inside_jump = max(inside_jump, float(np.linalg.norm(xs[2] - 2 * xs[1] + xs[0], axis=-1).mean(axis=1).max()))
        seams.append({"start": int(a), "stop": int(b), "jump": worst, "jump_p95": worst95, "reference": local,
                      "ratio": worst / local, "ratio_p95": worst95 / local,
                      "ratio_global": worst / max(reference, 1e-30), "ratio_inside": inside_jump / local})
    return reference, seams
