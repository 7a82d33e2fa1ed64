"""Still images as the job's input (issue 11): reading, segmentation, the posed GLB, pose retargeting end to end.

The retargeting runs here use an untrained model of the small architecture (the plumbing, not the
pose quality: ``rdmesh eval --image`` measures that); one CLI run uses the bundled model.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from tests.worker.media_cases import EXAMPLE, first_frame, save_image
from worker.cli import app
from worker.errors import InvalidVideo, NoForeground, RDMeshError, UnsupportedMediaType, VideoTooLong
from worker.image import probe_image, read_image, segment_image, sniff_image
from worker.media import media_kind, probe_media
from worker.meshio import load_mesh, sample_animation
from worker.params import AnimateParams
from worker.pipeline import OutputPaths, animate
from worker.posed import export_posed_glb, posed_normals
from worker.retarget import IMAGE_REFINE_RESTARTS, transition_weights
from worker.runner import ModelRunner
from worker.video import VideoLimits


@pytest.fixture(scope="module")
def runner() -> ModelRunner:
    return ModelRunner.untrained("small", seed=0)


@pytest.fixture(scope="module")
def frame0() -> np.ndarray:
    return first_frame()  # (384, 384, 3): white robot on black


def _disc(h: int = 96, w: int = 128, r: float = 20.0) -> np.ndarray:
    yy, xx = np.mgrid[:h, :w]
    return ((yy - h / 2) ** 2 + (xx - w / 2) ** 2 <= r * r)


# ---------------------------------------------------------------------- reading
def test_sniffing_is_by_content(tmp_path, frame0) -> None:
    png = save_image(tmp_path / "a.mp4", frame0, format="PNG")  # a PNG named .mp4 is a PNG
    jpg = save_image(tmp_path / "b.png", frame0, format="JPEG")
    webp = save_image(tmp_path / "c.bin", frame0, format="WEBP")
    avif = save_image(tmp_path / "d.jpg", frame0, format="AVIF")
    assert [media_kind(p) for p in (png, jpg, webp, avif)] == ["image"] * 4
    assert [probe_media(p).container for p in (png, jpg, webp, avif)] == ["png", "jpeg", "webp", "avif"]
    # an ISO-BMFF file of another brand is not an image: an MP4 stays a video, a HEIC is refused as a still
    assert sniff_image(b"\0\0\0\x18ftypisom\0\0\0\0isomavc1") is None
    heic = tmp_path / "e.heic"
    heic.write_bytes(b"\0\0\0\x18ftypheic\0\0\0\0mif1heic" + b"\0" * 64)
    with pytest.raises(UnsupportedMediaType) as e:
        probe_media(heic)
    assert e.value.reason == "still_image" and "HEIC" in e.value.message
    assert media_kind(EXAMPLE / "video.mp4") == "video" and probe_media(EXAMPLE / "video.mp4").container == "mov"
    assert sniff_image(b"GIF89a......") is None and sniff_image(b"RIFF\0\0\0\0WAVEfmt ") is None
    (tmp_path / "t.txt").write_bytes(b"neither a video nor an image" * 10)
    with pytest.raises(UnsupportedMediaType) as e:
        probe_media(tmp_path / "t.txt")
    assert e.value.reason == "unrecognized_format" and "image" in e.value.message


@pytest.mark.parametrize("fmt", ["PNG", "JPEG", "WEBP", "AVIF"])
def test_read_image_gives_one_frame(tmp_path, frame0, fmt: str) -> None:
    extra = {"WEBP": {"lossless": True}, "AVIF": {"quality": 100}}.get(fmt, {})
    path = save_image(tmp_path / f"f.{fmt.lower()}", frame0, format=fmt, **extra)
    clip = read_image(path)
    assert clip.rgb.shape == (1, 384, 384, 3) and clip.alpha is None and clip.times.tolist() == [0.0]
    tol = {"JPEG": 12, "AVIF": 12}.get(fmt, 0)
    assert np.abs(clip.rgb[0].astype(int) - frame0.astype(int)).mean() <= tol
    small = read_image(path, max_output_side=96)
    assert small.rgb.shape == (1, 96, 96, 3) and small.scale == pytest.approx(0.25)


def test_alpha_png_segments_by_alpha(tmp_path) -> None:
    disc = _disc()
    rgb = np.full((*disc.shape, 3), 120, np.uint8)  # the colour says nothing: only alpha separates
    path = save_image(tmp_path / "a.png", rgb, (disc * 255).astype(np.uint8))
    info = probe_image(path)
    assert info.has_alpha and (info.width, info.height) == (128, 96)
    seg = segment_image(read_image(path))
    assert seg.method == "alpha"
    np.testing.assert_array_equal(seg.masks[0] > 0.5, disc)


@pytest.mark.parametrize(("bg", "method"), [((0, 0, 0), "threshold"), ((30, 160, 60), "uniform_background")])
def test_uniform_backgrounds_segment_like_video_frames(tmp_path, bg, method: str) -> None:
    disc = _disc()
    rgb = np.where(disc[..., None], np.uint8(230), np.array(bg, np.uint8)).astype(np.uint8)
    seg = segment_image(read_image(save_image(tmp_path / "u.png", rgb)))
    assert seg.method == method
    iou = ((seg.masks[0] > 0.5) & disc).sum() / ((seg.masks[0] > 0.5) | disc).sum()
    assert iou > 0.97


def test_cluttered_image_needs_alpha_or_a_plain_backdrop(tmp_path) -> None:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (96, 128, 3), dtype=np.uint8)
    clip = read_image(save_image(tmp_path / "c.png", rgb))
    with pytest.raises(NoForeground) as e:
        segment_image(clip)
    assert e.value.reason == "cluttered_background"
    with pytest.raises(NoForeground) as e:  # an explicit mode is applied as asked: here nothing is black
        segment_image(clip, "chroma", chroma_rgb=(0, 0, 0))
    assert e.value.reason == "fills_frame"


def test_exif_orientation_is_applied(tmp_path) -> None:
    from PIL import Image

    rgb = np.zeros((40, 80, 3), np.uint8)
    rgb[:, :20] = 255  # a white band on the left
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90° clockwise to display
    path = tmp_path / "o.jpg"
    Image.fromarray(rgb).save(path, exif=exif, quality=95)
    assert (probe_image(path).width, probe_image(path).height) == (40, 80)
    clip = read_image(path)
    assert clip.rgb.shape == (1, 80, 40, 3)
    assert clip.rgb[0, :20].mean() > 200 and clip.rgb[0, -20:].mean() < 50  # the band is now on top


def test_animated_webp_gives_its_first_frame(tmp_path) -> None:
    from PIL import Image

    frames = [Image.fromarray(np.full((32, 32, 3), v, np.uint8)) for v in (200, 10)]
    path = tmp_path / "anim.webp"
    frames[0].save(path, save_all=True, append_images=frames[1:], lossless=True, duration=100)
    clip = read_image(path)
    assert probe_image(path).frames == 2 and clip.rgb.mean() > 190
    assert any("animated" in w for w in clip.warnings)


def test_bad_images_have_typed_errors(tmp_path, frame0) -> None:
    good = save_image(tmp_path / "g.png", frame0).read_bytes()
    (tmp_path / "trunc.png").write_bytes(good[: len(good) // 3])
    (tmp_path / "junk.jpg").write_bytes(b"\xff\xd8\xff" + b"\x00" * 200)
    for name in ("trunc.png", "junk.jpg"):
        with pytest.raises(InvalidVideo) as e:
            read_image(tmp_path / name)
        assert e.value.reason == "corrupt_image", name
    big = save_image(tmp_path / "big.png", np.zeros((64, 300, 3), np.uint8))
    with pytest.raises(VideoTooLong) as e:
        probe_image(big, VideoLimits(max_side=256))
    assert e.value.reason == "side_too_large"
    with pytest.raises(VideoTooLong) as e:
        read_image(big, VideoLimits(max_pixels=64 * 64))
    assert e.value.reason == "too_many_pixels"


# ---------------------------------------------------------------------- the posed GLB
def test_posed_glb_holds_the_new_pose_and_is_valid(tmp_path, gltf_validator) -> None:
    mesh = load_mesh(EXAMPLE / "mesh.glb")
    rng = np.random.default_rng(0)
    centre = mesh.vertices.mean(axis=0)
    c, s = np.cos(0.4), np.sin(0.4)
    rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    posed = (mesh.vertices - centre) @ rot.T + centre + 0.01 * rng.normal(size=(1, 3))
    out = tmp_path / "posed.glb"
    size = export_posed_glb(mesh, posed, out)
    assert size == out.stat().st_size
    (rep,) = gltf_validator.validate(out)
    assert rep["errors"] == 0, rep["messages"]
    back = load_mesh(out)
    np.testing.assert_allclose(back.vertices, posed, atol=1e-5 * mesh.bbox_diagonal)
    doc = back.document.json
    assert "animations" not in doc and all("targets" not in p for m in doc["meshes"] for p in m["primitives"])
    n = posed_normals(mesh, posed)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-9)
    # A rigid rotation rotates the normals with it.
    np.testing.assert_allclose(n, posed_normals(mesh, mesh.vertices) @ rot.T, atol=1e-6)


def test_transition_weights() -> None:
    t, w = transition_weights(1.0)
    assert len(t) == 31 and t[0] == 0.0 and t[-1] == 1.0 and w[0] == 0.0 and w[-1] == pytest.approx(1.0)
    assert np.all(np.diff(w) > 0) and np.all(np.diff(t) > 0)
    t0, w0 = transition_weights(0.0)
    assert t0.tolist() == [0.0] and w0.tolist() == [1.0]


# ---------------------------------------------------------------------- pose retargeting end to end
def test_image_job_writes_transition_posed_glb_and_report(runner, tmp_path, frame0, gltf_validator) -> None:
    png = save_image(tmp_path / "robot.png", frame0)
    seen: list[tuple[str, float]] = []
    windows: list[tuple[int, int]] = []
    p = AnimateParams(steps=2, transition=0.5)
    res = animate(EXAMPLE / "mesh.glb", png, p, OutputPaths.in_dir(tmp_path / "out"), runner=runner,
                  progress=lambda s, f: seen.append((s, f)), on_window=lambda k, n: windows.append((k, n)))
    out = tmp_path / "out"
    assert sorted(x.name for x in out.iterdir()) == ["animation.glb", "posed.glb", "preview.mp4", "report.json"]
    for glb in ("animation.glb", "posed.glb"):
        (rep,) = gltf_validator.validate(out / glb)
        assert rep["errors"] == 0, (glb, rep["messages"])
    mesh = load_mesh(EXAMPLE / "mesh.glb")
    tol = 1e-5 * mesh.bbox_diagonal
    # The animation starts at the mesh's own pose and ends at the posed mesh, which posed.glb holds.
    np.testing.assert_allclose(sample_animation(out / "animation.glb", 0.0), mesh.vertices, atol=tol)
    np.testing.assert_allclose(sample_animation(out / "animation.glb", 0.5), res.posed, atol=tol)
    np.testing.assert_allclose(load_mesh(out / "posed.glb").vertices, res.posed, atol=tol)
    assert res.times.tolist() == pytest.approx(np.linspace(0, 0.5, 16).tolist())
    report = json.loads((out / "report.json").read_text())
    assert report["input"]["video"]["kind"] == "image" and report["input"]["video"]["segmentation"] == "threshold"
    assert report["output"]["frames"] == 16 and report["output"]["posed"]["file"] == "posed.glb"
    assert 0.0 <= report["silhouette_iou"]["mean"] <= 1.0 and len(report["silhouette_iou"]["per_frame"]) == 1
    assert report["windows"] is None and report["retarget"]["transition_s"] == 0.5
    fractions = [f for _, f in seen]
    assert fractions == sorted(fractions) and fractions[-1] == pytest.approx(1.0) and windows == [(1, 1)]


def test_image_job_with_refinement_keeps_the_better_pose(runner, tmp_path, frame0) -> None:
    png = save_image(tmp_path / "robot.png", frame0)
    p = AnimateParams(steps=2, refine="fast", preview=False, transition=0.0)
    res = animate(EXAMPLE / "mesh.glb", png, p, OutputPaths.in_dir(tmp_path / "r"), runner=runner)
    rf = res.report["refine"]
    assert rf["used"] == (rf["silhouette_iou_after"]["mean"] >= rf["silhouette_iou_before"]["mean"])
    kept = rf["silhouette_iou_after"]["mean"] if rf["used"] else rf["silhouette_iou_before"]["mean"]
    assert res.report["silhouette_iou"]["mean"] == pytest.approx(kept, abs=1e-9)
    assert rf["restarts"] == IMAGE_REFINE_RESTARTS and len(rf["restart_iou"]) == IMAGE_REFINE_RESTARTS
    art = rf["articulate"]  # the part search ran first, from both starts
    assert set(art["start_iou"]) == {"model", "static"} and art["parts"] > 0
    seen = (rf["restart_iou"] + [art["iou"][k] for k in ("search", "fast", "search_2", "unsearched")]
            + art["iou"]["polish"])
    assert rf["silhouette_iou_after"]["mean"] == pytest.approx(max(seen), abs=1e-4)  # the best kept
    print(f"untrained model on the robot's first frame: posed IoU {rf['silhouette_iou_before']['mean']:.3f} -> "
          f"refined ({rf['start']}) {rf['silhouette_iou_after']['mean']:.3f}")
    assert res.frames.shape == (1, load_mesh(EXAMPLE / "mesh.glb").n_vertices, 3)  # transition 0: one keyframe


def test_image_without_a_subject_fails_before_the_model(tmp_path) -> None:
    png = save_image(tmp_path / "grey.png", np.full((64, 64, 3), 128, np.uint8))
    with pytest.raises(RDMeshError) as e:
        animate(EXAMPLE / "mesh.glb", png, AnimateParams(), tmp_path / "x.glb", runner=None)
    assert (e.value.code, e.value.reason) == ("no_foreground", "empty")


def test_cli_animate_an_image(tmp_path, frame0) -> None:
    """``rdmesh animate MESH IMAGE`` with the bundled model: the transition, the posed GLB, the report."""
    png = save_image(tmp_path / "robot.png", frame0)
    out = tmp_path / "cli" / "robot.glb"
    result = CliRunner().invoke(app, ["animate", str(EXAMPLE / "mesh.glb"), str(png), "-o", str(out),
                                      "--steps", "2", "--no-preview", "--no-progress", "--transition", "0.4"])
    assert result.exit_code == 0, result.output
    assert "posed 7,214 vertices like the image" in result.output
    assert (tmp_path / "cli" / "robot_posed.glb").is_file() and out.is_file()
    report = json.loads((tmp_path / "cli" / "robot_report.json").read_text())
    assert report["output"]["frames"] == 13 and report["input"]["video"]["format"] == "png"


def test_eval_image_reports_each_clip(tmp_path) -> None:
    """``rdmesh eval --image`` on a folder of clips (the bundled example): the first frame as the image."""
    import shutil

    clips = tmp_path / "clips"
    shutil.copytree(EXAMPLE, clips / "robot_dance")
    out = tmp_path / "eval"
    result = CliRunner().invoke(app, ["eval", str(clips), "--image", "--refine", "off", "--steps", "2", "-o", str(out)])
    assert result.exit_code == 0, result.output
    (row,) = json.loads((out / "image.json").read_text())["clips"]
    assert row["clip"] == "robot_dance" and 0.0 <= row["model_iou"] <= 1.0 and row["model_eucd"] >= 0.0
    assert (out / "robot_dance" / "image.png").is_file() and (out / "image.md").is_file()


def test_eval_reports_each_clip_against_its_ground_truth(tmp_path) -> None:
    """``rdmesh eval`` on a folder of clips (the bundled example, refinement off): the table and the JSON hold
    every figure of issue 6's table, the result's jitter among them, and the per-clip strip."""
    import shutil

    clips = tmp_path / "clips"
    shutil.copytree(EXAMPLE, clips / "robot_dance")
    out = tmp_path / "eval"
    result = CliRunner().invoke(app, ["eval", str(clips), "--refine", "off", "--steps", "2", "-o", str(out)])
    assert result.exit_code == 0, result.output
    doc = json.loads((out / "eval.json").read_text())
    (row,) = doc["clips"]
    assert row["clip"] == "robot_dance" and 0.0 <= row["iou"] <= 1.0
    for key in ("eucd", "eucd_frame1", "static_eucd", "no_rect_eucd", "edge", "jitter", "parts"):
        assert np.isfinite(row[key]) and row[key] >= 0.0, key
    assert row["static_eucd"] == pytest.approx(0.1747, abs=1e-3)  # the dev robot's (meta.json EucD_static)
    assert row["jitter"] > 0.0 and doc["ratio_to_static"] == pytest.approx(row["eucd"] / row["static_eucd"])
    assert "| jitter |" in (out / "eval.md").read_text().splitlines()[0]
    assert "| part separation |" in (out / "eval.md").read_text().splitlines()[0]  # the robot has 63 parts
    assert (out / "robot_dance.png").is_file()
