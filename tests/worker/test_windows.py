"""Chained windows, part by part: the plan, the cross-fade, the stitcher, the seam figures, the streaming reader."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import ROOT
from tests.worker.media_cases import EXAMPLE, looped_video, ping_pong
from worker.errors import InvalidParameters
from worker.video import read_frames
from worker.video.stream import count_frames, iter_windows
from worker.windows import (
    Stitcher,
    Window,
    blend_into,
    crossfade_weights,
    plan_windows,
    seam_velocity,
    window_count,
)

VIDEOS = ROOT / "tests" / "data" / "video"


# ---------------------------------------------------------------------- the plan
@pytest.mark.parametrize("n", [1, 63, 64, 65, 112, 113, 300, 301, 900])
@pytest.mark.parametrize(("T", "overlap"), [(64, 16), (64, 32), (64, 1), (16, 4)])
def test_plan_covers_every_frame_once_or_twice(n: int, T: int, overlap: int) -> None:
    plan = plan_windows(n, T, overlap)
    assert len(plan) == window_count(n, T, overlap)
    assert plan[0].start == 0 and plan[0].overlap == 0 and plan[-1].stop == n
    cover = np.zeros(n, int)
    for w in plan:
        assert w.size == T and 0 < w.frames <= T
        cover[w.start : w.stop] += 1
    assert cover.min() >= 1 and cover.max() <= 2  # no frame in three windows
    for a, b in zip(plan, plan[1:], strict=False):
        assert a.frames == T, "only the last window may be short"
        assert a.stop - b.start == overlap == b.overlap
        assert b.frames > overlap, "every window adds frames of its own"
    if n <= T:
        assert len(plan) == 1


def test_plan_rejects_overlaps_past_half_a_window() -> None:
    with pytest.raises(ValueError):
        plan_windows(100, 64, 33)
    with pytest.raises(ValueError):
        plan_windows(100, 64, 0)


def test_ten_seconds_at_30_fps_is_six_windows_of_64() -> None:
    plan = plan_windows(300, 64, 16)
    assert [(w.start, w.stop) for w in plan] == [(0, 64), (48, 112), (96, 160), (144, 208), (192, 256), (240, 300)]


# ---------------------------------------------------------------------- the cross-fade
@pytest.mark.parametrize("overlap", [1, 2, 8, 16, 32])
def test_crossfade_rises_symmetrically_from_zero_to_one(overlap: int) -> None:
    w = crossfade_weights(overlap)
    assert w.shape == (overlap,) and np.all((w > 0) & (w < 1))
    assert np.all(np.diff(w) > 0)
    np.testing.assert_allclose(w + w[::-1], 1.0, atol=1e-12)


def test_stitcher_blends_overlaps_and_keeps_pure_frames() -> None:
    plan = plan_windows(40, 16, 4)
    rng = np.random.default_rng(0)
    parts = [rng.normal(size=(w.frames, 5, 3)).astype(np.float32) for w in plan]
    st = Stitcher(40, 5)
    for w, p in zip(plan, parts, strict=True):
        st.add(w, p)
    for k, w in enumerate(plan):
        own = slice(w.start + w.overlap, plan[k + 1].start if k + 1 < len(plan) else w.stop)
        np.testing.assert_array_equal(st.seq[own], parts[k][own.start - w.start : own.stop - w.start])
        if k:
            wt = crossfade_weights(w.overlap)[:, None, None]
            prev = parts[k - 1][w.start - plan[k - 1].start :]
            np.testing.assert_allclose(st.seq[w.start : w.start + w.overlap],
                                       (1 - wt) * prev + wt * parts[k][: w.overlap], rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError):  # out of order
        Stitcher(40, 5).add(plan[1], parts[1])


def test_stitcher_aligns_a_window_placed_elsewhere() -> None:
    """A window whose subject is the same motion translated as a whole (what refining a window on its own
    framed silhouettes can give) is moved back before the blend: the result is the motion itself, and the
    returned shift is the translation undone. Without ``align`` the cross-fade drags the subject across."""
    plan = plan_windows(40, 16, 4)
    rng = np.random.default_rng(1)
    motion = np.cumsum(rng.normal(scale=0.05, size=(40, 5, 3)), axis=0).astype(np.float32)
    offset = np.array([0.7, -0.3, 0.2], dtype=np.float32)
    aligned, plain = Stitcher(40, 5), Stitcher(40, 5)
    for w in plan:
        part = motion[w.start : w.stop] + (offset * w.index)
        shift = aligned.add(w, part, align=True)
        np.testing.assert_allclose(shift, -offset * w.index if w.index else 0.0, atol=1e-5)
        plain.add(w, part)
    np.testing.assert_allclose(aligned.seq, motion, atol=1e-5)
    assert np.abs(plain.seq - motion).max() > 0.5

def test_blend_into_starts_a_window_where_the_previous_one_left_off() -> None:
    """A refined chained window starts from its model frames translated onto the previous window's shared
    frames and cross-faded into them; the anchor weights are the previous window's share of the fade."""
    rng = np.random.default_rng(2)
    shared = rng.normal(size=(4, 5, 3))
    frames = rng.normal(size=(10, 5, 3)) + [3.0, -1.0, 0.5]  # placed elsewhere
    start, (pinned, weights) = blend_into(shared, frames)
    shift = shared.mean(axis=(0, 1)) - frames[:4].mean(axis=(0, 1))
    w = crossfade_weights(4)[:, None, None]
    np.testing.assert_allclose(start[4:], frames[4:] + shift)  # its own frames: only translated
    np.testing.assert_allclose(start[:4], (1 - w) * shared + w * (frames[:4] + shift))
    np.testing.assert_array_equal(pinned, shared)
    np.testing.assert_allclose(weights, 1 - crossfade_weights(4))
    assert weights[0] > 0.9 and weights[-1] < 0.1
    with pytest.raises(ValueError):
        blend_into(shared, frames[:4])  # no frame of its own left
    with pytest.raises(ValueError):
        blend_into(shared[:, :3], frames)


# ---------------------------------------------------------------------- seam figures
def _windows_of(seq_parts: list[np.ndarray], plan: list[Window]) -> np.ndarray:
    st = Stitcher(plan[-1].stop, seq_parts[0].shape[1])
    for w, p in zip(plan, seq_parts, strict=True):
        st.add(w, p.astype(np.float32))
    return st.seq


def test_seam_figures_see_a_hard_cut_and_not_a_cross_faded_one() -> None:
    """Two windows of a steady motion that disagree on the position by 20 frames' worth of motion: cut
    without blending the velocity jumps ~20×; with the 16-frame cross-fade it stays within 2×."""
    n, T, o = 112, 64, 16
    plan = plan_windows(n, T, o)
    t = np.arange(n, dtype=np.float64)
    base = np.stack([np.stack([0.01 * t + 0.1 * i, 0.02 * np.sin(t / 9 + i), np.zeros(n)], -1) for i in range(4)], 1)
    a = base[plan[0].start : plan[0].stop]
    b = base[plan[1].start : plan[1].stop] + np.array([0.2, 0.0, 0.0])  # offset: 20 frames of motion
    blended = _windows_of([a, b], plan)
    ref, seams = seam_velocity(blended, plan)
    assert ref == pytest.approx(np.linalg.norm(np.diff(base, axis=0), axis=-1).mean(), rel=0.2)
    assert seams[0]["ratio"] < 2.0, seams
    cut = base.copy()
    cut[plan[1].start :] += np.array([0.2, 0.0, 0.0])  # the same disagreement, no blend
    _, cut_seams = seam_velocity(cut, plan)
    print(f"seam velocity ratio: cross-faded {seams[0]['ratio']:.2f}, hard cut {cut_seams[0]['ratio']:.2f}")
    assert cut_seams[0]["ratio"] > 10.0


def test_seam_figures_of_a_smooth_sequence_are_its_own_acceleration() -> None:
    t = np.arange(200, dtype=np.float64)
    seq = np.stack([np.cos(t / 20), np.sin(t / 20), 0 * t], -1)[:, None] + np.zeros((1, 3, 3))
    ref, seams = seam_velocity(seq, plan_windows(200, 64, 16))
    assert len(seams) == 3
    assert all(s["ratio"] < 0.1 for s in seams)  # |a| / |v| = 1/20 for this circle
    assert ref == pytest.approx(2 * np.sin(1 / 40), rel=1e-6)


# ---------------------------------------------------------------------- streaming the video
@pytest.mark.parametrize("name", ["square_24fps.mp4", "square.gif", "square_vfr.mp4", "square_alpha_vp9.webm"])
def test_windows_stream_the_same_frames_as_one_read(name: str) -> None:
    path = VIDEOS / name
    full = read_frames(path, num_frames=3000)
    n = count_frames(path)
    assert n == full.num_frames
    plan = plan_windows(n, 6, 2)
    got = list(iter_windows(path, plan))
    assert [w for w, _ in got] == plan
    for w, clip in got:
        np.testing.assert_array_equal(clip.rgb, full.rgb[w.start : w.stop])
        np.testing.assert_allclose(clip.times, full.times[w.start : w.stop])
        if full.alpha is not None:
            assert clip.alpha is not None
            np.testing.assert_allclose(clip.alpha, full.alpha[w.start : w.stop])


def test_windows_from_a_start_time_and_counts() -> None:
    path = VIDEOS / "square_24fps.mp4"
    for start in (0.0, 0.3, 0.5):
        full = read_frames(path, num_frames=3000, start_s=start)
        assert count_frames(path, start_s=start) == full.num_frames
        plan = plan_windows(full.num_frames, 8, 3)
        for w, clip in iter_windows(path, plan, start_s=start):
            np.testing.assert_allclose(clip.times, full.times[w.start : w.stop])
    with pytest.raises(InvalidParameters) as e:
        count_frames(path, start_s=5.0)
    assert e.value.reason == "start_past_end"


def test_a_plan_longer_than_the_video_ends_with_a_short_window(tmp_path) -> None:
    path = VIDEOS / "square_24fps.mp4"  # 24 frames
    plan = plan_windows(40, 10, 3)  # as if the header had promised 40
    got = list(iter_windows(path, plan))
    assert got[-1][0].stop == 24 and got[-1][1].num_frames == got[-1][0].frames
    assert all(w.stop <= 24 for w, _ in got)


def test_ten_second_loop_of_the_example(tmp_path) -> None:
    path = looped_video(tmp_path / "ten.mp4", size=96)
    assert count_frames(path) == 300
    src = read_frames(EXAMPLE / "video.mp4", num_frames=64, max_output_side=96)
    clip = read_frames(path, num_frames=300)
    np.testing.assert_allclose(clip.times, np.arange(300) / 30.0, atol=1e-6)
    idx = ping_pong(64, 300)
    err = np.abs(clip.rgb.astype(float) - src.rgb[idx].astype(float)).mean()
    assert err < 3.0  # H.264 round trip of the same frames
