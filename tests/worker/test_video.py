"""Tests of worker/video/: the bad-file corpus, decoding and timestamps, segmentation."""

from __future__ import annotations

import json
import random
from pathlib import Path

import numpy as np
import pytest

from worker.errors import InvalidParameters, NoForeground, RDMeshError, VideoTooLong
from worker.video import (
    MAX_AREA,
    MIN_AREA,
    VideoFrames,
    VideoInfo,
    VideoLimits,
    probe_video,
    read_frames,
    segment,
    sniff_container,
)
from worker.video.container import ftyp_brands

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT / "tests" / "data"
BAD = DATA / "bad"
GOOD = DATA / "video"
DEV = ROOT / ".." / "shared" / "data" / "dev"
CASES = json.loads((BAD / "video_cases.json").read_text())


def square_box(i: int, w: int = 64, h: int = 48) -> tuple[slice, slice]:
    """Where tests/data/make_bad_videos.py draws the 16×16 square in frame i."""
    x = 4 + (2 * i) % max(1, w - 24)
    y = (h - 16) // 2
    return slice(y, y + 16), slice(x, x + 16)


def square_mask(i: int, w: int = 64, h: int = 48) -> np.ndarray:
    m = np.zeros((h, w), bool)
    m[square_box(i, w, h)] = True
    return m


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


# ----------------------------------------------------------------------------------------------
# The bad-file corpus
# ----------------------------------------------------------------------------------------------


def test_corpus_is_complete_and_small() -> None:
    files = {p.name for p in BAD.glob("video_*") if p.name != "video_cases.json"}
    assert files == set(CASES)
    for name in files:
        assert (BAD / name).stat().st_size < 200_000
    reasons = {(c["code"], c["reason"]) for c in CASES.values()}
    for needed in [
        ("invalid_video", "no_video_stream"),
        ("invalid_video", "no_frames"),
        ("video_too_long", "too_many_pixels"),
        ("invalid_video", "truncated"),
        ("invalid_video", "decode_error"),
        ("invalid_video", "multiple_video_streams"),
        ("unsupported_media_type", "unrecognized_format"),
    ]:
        assert needed in reasons


@pytest.mark.parametrize("name", sorted(CASES))
def test_bad_video_gives_documented_error(name: str) -> None:
    case = CASES[name]
    path = BAD / name
    if case["stage"] == "probe":
        with pytest.raises(RDMeshError) as e:
            probe_video(path)
        assert (e.value.code, e.value.reason) == (case["code"], case["reason"])
    else:
        probe_video(path)  # the header and the first frame are fine
    with pytest.raises(RDMeshError) as e:
        read_frames(path, num_frames=1000)
    assert (e.value.code, e.value.reason) == (case["code"], case["reason"])
    assert e.value.http_status in (413, 415, 422)


def test_huge_header_is_refused_without_ffmpeg_decoding() -> None:
    # FFmpeg reports this stream as 0×0; the size comes from our own header parse.
    with pytest.raises(VideoTooLong) as e:
        probe_video(BAD / "video_huge_header.mov", decode_first_frame=False)
    assert e.value.details == {"width": 20000, "height": 20000}


def _mutants(data: bytes, seed: int, n: int) -> list[bytes]:
    rng = random.Random(seed)
    out = [data[: len(data) * k // 10] for k in range(1, 10)]
    for k in range(n):
        b = bytearray(data)
        at = rng.randrange(len(b))
        size = rng.randrange(1, 64)
        # even k: overwrite in place (same length); odd k: replace by a run of another length
        b[at : at + size] = rng.randbytes(size if k % 2 == 0 else rng.randrange(1, 64))
        out.append(bytes(b))
    return out


@pytest.mark.parametrize("name", ["square_24fps.mp4", "square_alpha_vp9.webm", "square.gif", "square.mov"])
def test_mangled_files_raise_only_typed_errors(name: str, tmp_path: Path) -> None:
    data = (GOOD / name).read_bytes()
    typed = 0
    for i, blob in enumerate(_mutants(data, seed=i_seed(name), n=25)):
        p = tmp_path / f"m{i}{Path(name).suffix}"
        p.write_bytes(blob)
        try:
            read_frames(p, num_frames=100)
        except RDMeshError:
            typed += 1
    assert typed >= (9 if name != "square.gif" else 5)  # the truncations (GIF: most) are refused


def i_seed(name: str) -> int:
    return sum(map(ord, name))


def test_ftyp_brands_reads_the_major_and_compatible_brands_inside_the_box() -> None:
    """The ISO-BMFF brand list both sniffers read (the image's AVIF test, the container's still-image test)."""
    head = b"\0\0\0\x1cftypmif1\0\0\0\0mif1avifmiaf" + b"\0\0\0\x08free"
    assert ftyp_brands(head) == [b"mif1", b"mif1", b"avif", b"miaf"]  # stops at the box's end (28 bytes)
    assert ftyp_brands(head[:22]) == [b"mif1", b"mif1"]  # only whole brands inside the bytes given
    assert ftyp_brands(b"\0\0\0\x10ftypisom\0\0\0\0") == [b"isom"]
    assert ftyp_brands(b"\0\0\0\x08moov") == [] and ftyp_brands(b"ftyp") == []


def test_sniff_container() -> None:
    assert sniff_container(b"\x00\x00\x00\x18ftypisom") == "mov"
    assert sniff_container(b"\x1a\x45\xdf\xa3\x9f") == "matroska"
    assert sniff_container(b"GIF89a\x10\x00") == "gif"
    assert sniff_container(b"hello world, not a video") is None
    assert sniff_container(b"\x89PNG\r\n\x1a\n") is None


# ----------------------------------------------------------------------------------------------
# Probing and decoding good files
# ----------------------------------------------------------------------------------------------


def test_probe_mp4_24fps() -> None:
    info = probe_video(GOOD / "square_24fps.mp4")
    assert isinstance(info, VideoInfo)
    assert (info.container, info.codec, info.width, info.height) == ("mov", "h264", 64, 48)
    assert info.fps == 24.0 and info.frame_count == 24
    assert info.duration_s == pytest.approx(1.0, abs=1e-6)
    assert not info.has_alpha and info.pix_fmt == "yuv420p"


@pytest.mark.parametrize(
    ("name", "fps", "n"),
    [
        ("square_24fps.mp4", 24, 24),
        ("square_60fps.mp4", 60, 30),
        ("square.mov", 25, 20),
        ("square.gif", 10, 10),
    ],
)
def test_timestamps_and_presentation_order(name: str, fps: int, n: int) -> None:
    fr = read_frames(GOOD / name, num_frames=64)
    assert fr.rgb.shape == (n, 48, 64, 3) and fr.rgb.dtype == np.uint8
    assert fr.short and fr.requested == 64 and fr.fps == pytest.approx(fps)
    np.testing.assert_allclose(fr.times, np.arange(n) / fps, atol=1e-9)
    np.testing.assert_array_equal(fr.indices, np.arange(n))
    assert fr.alpha is None  # no alpha, or (GIF) alpha that is fully opaque
    masks = segment(fr, "threshold").masks >= 0.5
    for i in range(n):  # the square moves 2 px per frame: frame order is presentation order
        assert iou(masks[i], square_mask(i)) > 0.85, i


def test_variable_frame_rate_timestamps() -> None:
    fr = read_frames(GOOD / "square_vfr.mp4", num_frames=8)
    assert not fr.short
    np.testing.assert_allclose(fr.times, [0, 0.04, 0.12, 0.16, 0.3, 0.333, 0.5, 0.7], atol=1e-9)


def test_vp9_alpha_is_decoded() -> None:
    info = probe_video(GOOD / "square_alpha_vp9.webm")
    assert info.codec == "vp9" and info.decoder == "libvpx-vp9" and info.has_alpha
    fr = read_frames(GOOD / "square_alpha_vp9.webm", num_frames=12)
    assert fr.alpha is not None and fr.alpha.shape == (12, 48, 64) and fr.alpha.dtype == np.float32
    np.testing.assert_allclose(fr.times, np.arange(12) / 12, atol=2e-3)  # WebM: 1 ms ticks
    seg = segment(fr)
    assert seg.method == "alpha"
    for i in range(12):
        np.testing.assert_array_equal(seg.masks[i] >= 0.5, square_mask(i))


def test_first_frames_from_start() -> None:
    fr = read_frames(GOOD / "square_24fps.mp4", num_frames=5, start_s=0.5)
    assert not fr.short and fr.target_times is None
    np.testing.assert_array_equal(fr.indices, [12, 13, 14, 15, 16])
    np.testing.assert_allclose(fr.times, np.arange(12, 17) / 24, atol=1e-9)


def test_span_resampling_exact_subsampling() -> None:
    fr = read_frames(GOOD / "square_24fps.mp4", num_frames=12, span_s=1.0)
    np.testing.assert_array_equal(fr.indices, np.arange(0, 24, 2))
    np.testing.assert_allclose(fr.target_times, np.arange(12) / 12)
    np.testing.assert_allclose(fr.times, fr.target_times, atol=1e-9)


def test_span_resampling_oversampled_uses_nearest_frames() -> None:
    fr = read_frames(GOOD / "square_24fps.mp4", num_frames=12, start_s=0.25, span_s=0.25)
    assert len(fr.times) == 12 and not fr.short
    assert np.all(np.diff(fr.times) >= 0)
    assert np.all(np.abs(fr.times - fr.target_times) <= 1 / 48 + 1e-9)
    assert set(fr.indices) == set(range(6, 12))  # each frame of the span is used
    np.testing.assert_array_equal(fr.rgb[0], fr.rgb[1])  # a repeated frame is the same image


def test_span_past_the_end_is_short() -> None:
    fr = read_frames(GOOD / "square_24fps.mp4", num_frames=10, start_s=0.5, span_s=1.0)
    assert fr.short and len(fr.times) == 5  # targets 0.5 .. 0.9; the video ends at 1.0 s
    np.testing.assert_allclose(fr.target_times, 0.5 + np.arange(10) / 10)


def test_start_past_end() -> None:
    with pytest.raises(InvalidParameters) as e:
        read_frames(GOOD / "square_24fps.mp4", start_s=5.0)
    assert e.value.reason == "start_past_end"


@pytest.mark.parametrize(
    ("kwargs", "reason"),
    [
        ({"num_frames": 0}, "num_frames"),
        ({"num_frames": 5000}, "num_frames"),
        ({"start_s": -1.0}, "start_s"),
        ({"start_s": float("nan")}, "start_s"),
        ({"span_s": 0.0}, "span_s"),
        ({"span_s": float("inf")}, "span_s"),
    ],
)
def test_bad_parameters(kwargs: dict, reason: str) -> None:
    with pytest.raises(InvalidParameters) as e:
        read_frames(GOOD / "square_24fps.mp4", **kwargs)
    assert e.value.reason == reason


@pytest.mark.parametrize(
    ("limits", "reason"),
    [
        (VideoLimits(max_frames=20), "too_many_frames"),
        (VideoLimits(max_duration_s=0.5), "too_long"),
        (VideoLimits(max_pixels=64 * 47), "too_many_pixels"),
        (VideoLimits(max_side=63), "side_too_large"),
    ],
)
def test_limits(limits: VideoLimits, reason: str) -> None:
    with pytest.raises(VideoTooLong) as e:
        probe_video(GOOD / "square_24fps.mp4", limits)
    assert e.value.reason == reason
    with pytest.raises(VideoTooLong):
        read_frames(GOOD / "square_24fps.mp4", num_frames=4, limits=limits)


def _live_webm(path: Path, n: int) -> None:
    """A WebM written in live mode: no duration and no frame count in its header."""
    import av

    c = av.open(str(path), "w", format="webm", options={"live": "1"})
    s = c.add_stream("libvpx-vp9", rate=10)
    s.width, s.height, s.pix_fmt = 32, 32, "yuv420p"
    for i in range(n):
        img = np.full((32, 32, 3), 10 * i, np.uint8)
        for p in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
            c.mux(p)
    for p in s.encode():
        c.mux(p)
    c.close()


def test_limits_enforced_while_decoding_when_header_has_none(tmp_path: Path) -> None:
    path = tmp_path / "live.webm"
    _live_webm(path, 20)  # 2 s at 10 fps
    info = probe_video(path, VideoLimits(max_duration_s=1.0, max_frames=10))
    assert info.duration_s is None and info.frame_count is None
    assert len(read_frames(path, num_frames=5, limits=VideoLimits(max_frames=10)).times) == 5
    with pytest.raises(VideoTooLong) as e:
        read_frames(path, num_frames=5, start_s=1.2, limits=VideoLimits(max_frames=10))
    assert e.value.reason == "too_many_frames"
    with pytest.raises(VideoTooLong) as e:
        read_frames(path, num_frames=5, start_s=1.5, limits=VideoLimits(max_duration_s=1.0))
    assert e.value.reason == "too_long"


def test_downscale() -> None:
    fr = read_frames(GOOD / "square_24fps.mp4", num_frames=3, max_output_side=32)
    assert fr.rgb.shape == (3, 24, 32, 3) and fr.scale == 0.5
    m = segment(fr, "threshold").masks[0] >= 0.5
    assert iou(m, square_mask(0)[::2, ::2]) > 0.8


# ----------------------------------------------------------------------------------------------
# Display orientation (phones: landscape pixels plus a display matrix)
# ----------------------------------------------------------------------------------------------


def _coded_frame() -> np.ndarray:
    """64 x 48 coded pixels with no symmetry: a bright block at the top left, a dimmer one at the right."""
    img = np.zeros((48, 64, 3), np.uint8)
    img[4:20, 4:28] = 250
    img[30:44, 50:60] = 120
    return img


def _oriented_mp4(path: Path, degrees: int, hflip: bool = False, vflip: bool = False, n: int = 4) -> None:
    import av

    c = av.open(str(path), "w")
    s = c.add_stream("libx264", rate=24)
    s.width, s.height, s.pix_fmt = 64, 48, "yuv444p"
    s.set_display_rotation(degrees, hflip=hflip, vflip=vflip)  # PyAV: counter-clockwise, then the mirrors
    for _ in range(n):
        for p in s.encode(av.VideoFrame.from_ndarray(_coded_frame(), format="rgb24")):
            c.mux(p)
    for p in s.encode():
        c.mux(p)
    c.close()


@pytest.mark.parametrize("degrees", [0, 90, 180, -90])
@pytest.mark.parametrize("flip", ["none", "hflip", "vflip"])
def test_frames_are_turned_to_their_display_orientation(degrees: int, flip: str, tmp_path: Path) -> None:
    """Frames come out as a player shows them: the writer's rotation (counter-clockwise), then its mirror."""
    from worker.video.stream import iter_windows
    from worker.windows import plan_windows

    path = tmp_path / "turned.mp4"
    _oriented_mp4(path, degrees, hflip=flip == "hflip", vflip=flip == "vflip")
    want = np.rot90(_coded_frame(), degrees // 90)
    want = want[:, ::-1] if flip == "hflip" else want[::-1] if flip == "vflip" else want
    fr = read_frames(path, num_frames=4)
    assert fr.rgb.shape[1:3] == want.shape[:2]
    assert np.abs(fr.rgb[0].astype(int) - want).mean() < 3  # codec noise only; a wrong turn differs by ~60
    info = probe_video(path)
    assert (info.width, info.height) == (want.shape[1], want.shape[0])
    (_, streamed), = list(iter_windows(path, plan_windows(4, 4, 1)))  # the long-video path: one window
    assert np.array_equal(streamed.rgb, fr.rgb)
    small = read_frames(path, num_frames=1, max_output_side=32)  # downscaled: the displayed long side is 32
    assert small.rgb.shape[1:3] == (want.shape[0] // 2, want.shape[1] // 2)


# ----------------------------------------------------------------------------------------------
# Segmentation on synthetic frames
# ----------------------------------------------------------------------------------------------


def disk_frames(bg: tuple[int, int, int], fg: tuple[int, int, int], T: int = 6, size: int = 96):
    yy, xx = np.mgrid[:size, :size]
    rgb = np.empty((T, size, size, 3), np.uint8)
    masks = np.zeros((T, size, size), bool)
    for t in range(T):
        m = (yy - 48) ** 2 + (xx - 30 - 6 * t) ** 2 < 15**2
        rgb[t] = bg
        rgb[t][m] = fg
        masks[t] = m
    return rgb, masks


def test_chroma_and_auto_uniform_background() -> None:
    rgb, gt = disk_frames(bg=(0, 177, 64), fg=(200, 40, 40))
    noise = np.random.default_rng(0).integers(-6, 7, rgb.shape)
    rgb = np.clip(rgb.astype(int) + noise, 0, 255).astype(np.uint8)
    fr = VideoFrames.from_arrays(rgb)
    chroma = segment(fr, "chroma", chroma_rgb=(0, 177, 64))
    assert chroma.method == "chroma" and iou(chroma.masks >= 0.5, gt) > 0.98
    auto = segment(fr)
    assert auto.method == "uniform_background" and iou(auto.masks >= 0.5, gt) > 0.98
    assert auto.background_rgb is not None
    assert np.abs(np.array(auto.background_rgb) - (0, 177, 64)).max() <= 2
    assert auto.masks.dtype == np.float32 and auto.masks.min() >= 0 and auto.masks.max() <= 1
    np.testing.assert_allclose(auto.area, gt.reshape(6, -1).mean(1), atol=0.01)


def test_auto_black_background_is_threshold() -> None:
    rgb, gt = disk_frames(bg=(0, 0, 0), fg=(255, 255, 255))
    seg = segment(VideoFrames.from_arrays(rgb))
    assert seg.method == "threshold"
    np.testing.assert_array_equal(seg.masks, gt.astype(np.float32))


def test_auto_background_subtraction_static_camera() -> None:
    size = 96
    yy, xx = np.mgrid[:size, :size]
    bg = np.stack([60 + yy, 80 + xx, 120 + 0 * yy], -1).astype(np.uint8)  # a gradient backdrop
    rgb, gt = disk_frames(bg=(0, 0, 0), fg=(230, 200, 30))
    rgb = np.where(gt[..., None], rgb, bg[None])
    seg = segment(VideoFrames.from_arrays(rgb))
    assert seg.method == "background_subtraction"
    assert iou(seg.masks >= 0.5, gt) > 0.9


def test_threshold_rule() -> None:
    rgb = np.zeros((1, 4, 4, 3), np.uint8)
    rgb[0, 0, 0] = (13, 13, 13)  # luminance 13/255 = 0.051 > 0.05
    rgb[0, 0, 1] = (12, 12, 12)  # 0.047
    rgb[0, 0, 2] = (0, 0, 255)  # 0.0722
    rgb[0, 0, 3] = (40, 0, 0)  # 0.2126 * 40/255 = 0.033
    m = segment(VideoFrames.from_arrays(rgb), "threshold", check=False).masks[0, 0]
    np.testing.assert_array_equal(m, [1, 0, 1, 0])


@pytest.mark.parametrize(
    ("mode", "value", "reason"),
    [("threshold", 0, "empty"), ("threshold", None, "tiny"), ("threshold", 255, "fills_frame")],
)
def test_no_foreground(mode: str, value: int | None, reason: str) -> None:
    rgb = np.zeros((4, 100, 100, 3), np.uint8)
    if value is None:
        rgb[:, 50:53, 50:53] = 255  # 9 px of 10 000 = 0.09 % < MIN_AREA
    else:
        rgb[:] = value
    fr = VideoFrames.from_arrays(rgb)
    with pytest.raises(NoForeground) as e:
        segment(fr, mode)
    assert e.value.reason == reason
    seg = segment(fr, mode, check=False)  # check=False returns the figures instead
    assert seg.area.mean() < MIN_AREA or seg.area.mean() > MAX_AREA


def test_segment_parameter_errors() -> None:
    fr = VideoFrames.from_arrays(np.zeros((1, 8, 8, 3), np.uint8))
    for kwargs, reason in [
        ({"mode": "alpha"}, "no_alpha_channel"),
        ({"mode": "chroma"}, "chroma_rgb"),
        ({"mode": "chroma", "chroma_rgb": (0, 300, 0)}, "chroma_rgb"),
        ({"mode": "nope"}, "mode"),
        ({"mode": "threshold", "threshold": 1.5}, "threshold"),
    ]:
        with pytest.raises(InvalidParameters) as e:
            segment(fr, **kwargs)
        assert e.value.reason == reason


# ----------------------------------------------------------------------------------------------
# The real dev clips (../shared/data/dev)
# ----------------------------------------------------------------------------------------------

DEV_CLIPS = sorted(p.name for p in DEV.iterdir() if (p / "video.mp4").exists()) if DEV.is_dir() else []
#: Measured IoU of auto on video_bg.mp4 vs threshold on video.mp4 (2026-12, PyAV 18.1 / FFmpeg 8):
#: fox_walk 0.935, robot_dance 0.915, flamingo_fly 0.939, soldier_walk 0.977.
DEV_IOU_FLOOR = 0.90


@pytest.mark.skipif(not DEV_CLIPS, reason="../shared/data/dev is absent")
@pytest.mark.parametrize("clip", DEV_CLIPS)
def test_dev_clip_threshold_and_auto_background(clip: str) -> None:
    black = read_frames(DEV / clip / "video.mp4", num_frames=64)
    assert black.rgb.shape == (64, 384, 384, 3) and not black.short
    np.testing.assert_allclose(black.times, np.arange(64) / 30, atol=1e-9)
    thr = segment(black, "threshold")
    # luminance > 0.05 in exact integer arithmetic: 2126 R + 7152 G + 722 B > 0.05 · 255 · 10⁴
    lum = black.rgb.astype(np.int64) @ np.array([2126, 7152, 722])
    np.testing.assert_array_equal(thr.masks, (lum > 127_500).astype(np.float32))
    assert segment(black).method == "threshold"

    coloured = read_frames(DEV / clip / "video_bg.mp4", num_frames=64)
    auto = segment(coloured)
    gt, pred = thr.masks >= 0.5, auto.masks >= 0.5
    value = iou(gt, pred)
    print(f"{clip}: auto ({auto.method}) on video_bg.mp4 vs threshold on video.mp4: IoU {value:.4f}")
    assert auto.method == "background_subtraction"
    assert value >= DEV_IOU_FLOOR
