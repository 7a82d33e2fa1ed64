"""Tests of model/camera.py and model/silhouette.py: camera convention, rasteriser, framing."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from model.camera import Camera, fit_camera
from model.silhouette import (
    FRAME_MARGIN,
    crop_and_resize,
    frame,
    render_framed_silhouettes,
    render_silhouettes,
    render_silhouettes_reference,
)

DEV = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "dev"
CLIPS = ["flamingo_fly", "fox_walk", "robot_dance", "soldier_walk"]
needs_dev = pytest.mark.skipif(not DEV.is_dir(), reason=f"shared dev clips not found at {DEV}")


def iou(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a > 0.5, b > 0.5
    return float((a & b).sum() / max((a | b).sum(), 1))


def load_clip(name: str) -> tuple[dict, np.ndarray, np.ndarray]:
    meta = json.loads((DEV / name / "meta.json").read_text())
    gt = np.load(DEV / name / "gt.npz")
    return meta["camera"], gt["seq"], gt["faces"]


def video_masks(name: str) -> np.ndarray:
    """The dev clip's masks by its documented rule: Rec.709 luminance of decoded sRGB > 0.05."""
    import av

    with av.open(str(DEV / name / "video.mp4")) as container:
        rgb = np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])
    lum = (rgb.astype(np.float32) / 255.0) @ np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)
    return lum > 0.05


def front_camera(size: int = 64) -> Camera:
    """Camera at the origin looking toward -Z."""
    return Camera(position=(0, 0, 0), look_at=(0, 0, -1), yfov_deg=40.0, width=size, height=size)


def unproject(cam: Camera, uv: np.ndarray, depth: float) -> np.ndarray:
    """Pixel coordinates [...,2] -> world points at ``depth`` in front of ``front_camera``."""
    fx, fy = cam.focal
    cx, cy = cam.principal_point
    x = (uv[..., 0] - cx) / fx * depth
    y = -(uv[..., 1] - cy) / fy * depth
    return np.stack([x, y, np.full_like(x, -depth)], axis=-1)


def torus_poses(poses: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A 10,000-face torus in random rigid poses with a random smooth warp: [P,5000,3], [10000,3]."""
    mesh = trimesh.creation.torus(major_radius=1.0, minor_radius=0.35, major_sections=100,
                                  minor_sections=50)
    rng = np.random.default_rng(seed)
    v = np.asarray(mesh.vertices)
    seq = []
    for _ in range(poses):
        rot = trimesh.transformations.random_rotation_matrix(rng.random(3))[:3, :3]
        k = rng.normal(size=3)
        warped = v + 0.15 * np.sin(v @ k)[:, None] * rng.normal(size=3)
        seq.append(warped @ rot.T + rng.normal(scale=0.3, size=3))
    return np.stack(seq).astype(np.float32), np.asarray(mesh.faces)


# ---- camera -------------------------------------------------------------------------------------
def test_intrinsics_and_axes() -> None:
    cam = Camera(position=(1, 2, 10), look_at=(1, 2, 0), width=384, height=384)
    fx, fy = cam.focal
    assert fx == pytest.approx(192 / np.tan(np.radians(20)), rel=1e-12) == fy
    assert cam.principal_point == (192.0, 192.0)
    assert np.allclose(cam.project(np.array([1.0, 2.0, 0.0])), [192, 192])
    right, up = cam.project(np.array([[2.0, 2.0, 0.0], [1.0, 3.0, 0.0]]))
    assert right[0] > 192 and right[1] == pytest.approx(192)  # +X is to the right
    assert up[1] < 192 and up[0] == pytest.approx(192)  # +Y is up, image rows grow downward
    assert cam.depth(np.array([1.0, 2.0, 0.0])) == pytest.approx(10.0)


def test_projection_matrix_agrees_with_project() -> None:
    cam = Camera(position=(0.3, 1.5, 4.0), look_at=(-0.2, 0.4, 0.1), up=(0.1, 1, 0), width=320,
                 height=240, yfov_deg=35.0)
    pts = np.random.default_rng(1).normal(size=(50, 3))
    clip = (cam.projection_matrix() @ cam.view_matrix() @ np.c_[pts, np.ones(50)].T).T
    ndc = clip[:, :3] / clip[:, 3:]
    uv = np.stack([(ndc[:, 0] + 1) / 2 * cam.width, (1 - ndc[:, 1]) / 2 * cam.height], axis=-1)
    assert np.allclose(uv, cam.project(pts), atol=1e-9)
    K = cam.intrinsics()
    pc = cam.to_camera(pts) * np.array([1, -1, -1])  # to the x-right, y-down, z-forward frame
    hom = pc @ K.T
    assert np.allclose(hom[:, :2] / hom[:, 2:], cam.project(pts), atol=1e-9)


def test_camera_dict_round_trip() -> None:
    cam = Camera(position=(0, 1, 5), look_at=(0, 1, 0), width=200, height=100)
    again = Camera.from_dict(cam.to_dict())
    assert again == cam
    assert Camera.from_dict(cam.to_dict(), size=(50, 60)).size == (50, 60)


def test_fit_camera_fills_the_frame() -> None:
    seq, _ = torus_poses(4)
    cam = fit_camera(seq, size=(256, 256))
    uv = cam.project(seq.reshape(-1, 3))
    reach = np.abs(uv - 128.0).max() / 128.0  # the farthest vertex from the image centre
    assert reach == pytest.approx(0.8, abs=1e-9)
    lo, hi = seq.reshape(-1, 3).min(0), seq.reshape(-1, 3).max(0)
    assert np.allclose(cam.look_at, (lo + hi) / 2)
    assert np.allclose(np.subtract(cam.position, cam.look_at)[:2], 0.0)
    with pytest.raises(ValueError):
        fit_camera(np.zeros((2, 5, 3)))


@needs_dev
@pytest.mark.parametrize("clip", CLIPS)
def test_fit_camera_reproduces_dev_clips(clip: str) -> None:
    meta, seq, _ = load_clip(clip)
    w, h = meta["resolution"]
    cam = fit_camera(seq, yfov_deg=meta["yfov_deg"], fill=meta["fill"], size=(h, w))
    assert cam.distance == pytest.approx(meta["distance"], rel=1e-6)
    scale = meta["distance"]
    assert np.abs(np.subtract(cam.position, meta["position"])).max() < 1e-6 * scale
    assert np.abs(np.subtract(cam.look_at, meta["look_at"])).max() < 1e-6 * scale
    fx, fy = cam.focal
    cx, cy = cam.principal_point
    k = meta["intrinsics"]
    assert (fx, fy, cx, cy) == pytest.approx((k["fx"], k["fy"], k["cx"], k["cy"]), rel=1e-12)


# ---- rasteriser ---------------------------------------------------------------------------------
def test_pixel_centre_rule() -> None:
    cam = front_camera(64)
    u0, u1, v0, v1 = 10.2, 20.7, 5.3, 9.4
    corners = unproject(cam, np.array([[u0, v0], [u1, v0], [u1, v1], [u0, v1]]), depth=3.0)
    mask = render_silhouettes(corners, np.array([[0, 1, 2], [0, 2, 3]]), cam)[0]
    expected = np.zeros((64, 64), np.float32)
    expected[5:9, 10:21] = 1.0  # centres j + 0.5 in [10.2, 20.7], i + 0.5 in [5.3, 9.4]
    assert mask.dtype == np.float32
    assert np.array_equal(mask, expected)


def test_matches_reference_renderer_on_many_poses() -> None:
    seq, faces = torus_poses(12)
    cam = fit_camera(seq, size=(256, 256))
    ours = render_silhouettes(seq, faces, cam)
    ref = render_silhouettes_reference(seq, faces, cam)
    assert faces.shape[0] == 10_000
    per_pose = [iou(ours[t], ref[t]) for t in range(len(seq))]
    assert min(per_pose) >= 0.999
    assert set(np.unique(ours)) == {0.0, 1.0}
    assert 0.05 < ours.mean() < 0.5  # a real silhouette, neither empty nor full
    # the same vertices from another size reach the same coverage (resolution-independent camera)
    half = render_silhouettes(seq[:2], faces, cam, size=(128, 128))
    assert half.shape == (2, 128, 128)
    assert iou(half, ours[:2].reshape(2, 128, 2, 128, 2).mean(axis=(2, 4))) > 0.97


def test_back_and_front_faces_both_count() -> None:
    cam = front_camera(32)
    tri = unproject(cam, np.array([[4.0, 4.0], [28.0, 4.0], [4.0, 28.0]]), depth=2.0)
    a = render_silhouettes(tri, np.array([[0, 1, 2]]), cam)
    b = render_silhouettes(tri, np.array([[0, 2, 1]]), cam)
    assert a.sum() > 200 and np.array_equal(a, b)


def test_triangles_crossing_the_near_plane_are_clipped() -> None:
    # a huge floor at y = -1 from far in front of the camera to far behind it: what is in front
    # covers exactly the lower half of the image (its far edge sits 0.35 px below the horizon)
    cam = front_camera(256)
    L = 1000.0
    floor = np.array([[-L, -1, -L], [L, -1, -L], [L, -1, L], [-L, -1, L]])
    mask = render_silhouettes(floor, np.array([[0, 1, 2], [0, 2, 3]]), cam)[0]
    expected = np.zeros((256, 256), np.float32)
    expected[128:] = 1.0
    assert np.array_equal(mask, expected)
    # the same floor entirely behind the camera, and a triangle behind it, draw nothing
    behind = floor + np.array([0.0, 0.0, 2 * L + 1])
    assert render_silhouettes(behind, np.array([[0, 1, 2], [0, 2, 3]]), cam).sum() == 0
    tri = np.array([[-1.0, -1, 1], [1, -1, 1], [0, 1, 1]])
    assert render_silhouettes(tri, np.array([[0, 1, 2]]), cam).sum() == 0


def test_off_screen_and_degenerate_triangles() -> None:
    cam = front_camera(32)
    off = unproject(cam, np.array([[40.0, 4.0], [60.0, 4.0], [50.0, 20.0]]), depth=2.0)
    big = unproject(cam, np.array([[-1e4, -1e4], [1e4, -1e4], [0.0, 1e4]]), depth=2.0)
    line = unproject(cam, np.array([[2.0, 2.0], [10.0, 10.0], [20.0, 20.0]]), depth=2.0)
    assert render_silhouettes(off, np.array([[0, 1, 2]]), cam).sum() == 0
    assert render_silhouettes(big, np.array([[0, 1, 2]]), cam).min() == 1.0
    assert render_silhouettes(line, np.array([[0, 1, 2]]), cam).sum() == 0
    empty = render_silhouettes(off, np.zeros((0, 3), np.int64), cam)
    assert empty.shape == (1, 32, 32) and empty.sum() == 0


def test_input_validation() -> None:
    cam = front_camera(16)
    tri = np.array([[0.0, 0, -1], [1, 0, -1], [0, 1, -1]])
    with pytest.raises(ValueError):
        render_silhouettes(tri, np.array([[0, 1, 3]]), cam)
    with pytest.raises(ValueError):
        render_silhouettes(tri[:, :2], np.array([[0, 1, 2]]), cam)
    with pytest.raises(ValueError):
        render_silhouettes(np.where(tri == 1, np.nan, tri), np.array([[0, 1, 2]]), cam)


@needs_dev
@pytest.mark.parametrize(
    ("clip", "floor_sharp", "floor_aa"),
    # measured mean IoU: 0.898/0.962 (thin wings), 0.961/0.987, 0.964/0.987, 0.961/0.986
    [("flamingo_fly", 0.89, 0.955), ("fox_walk", 0.955, 0.98), ("robot_dance", 0.955, 0.98),
     ("soldier_walk", 0.955, 0.98)],
)
def test_matches_dev_videos(clip: str, floor_sharp: float, floor_aa: float) -> None:
    meta, seq, faces = load_clip(clip)
    video = video_masks(clip)
    assert video.shape == (64, 384, 384)
    cam = Camera.from_dict(meta)
    ours = render_silhouettes(seq, faces, cam) > 0.5
    ious = [iou(ours[t], video[t]) for t in range(64)]
    assert np.mean(ious) > floor_sharp
    # The video's anti-aliased edges (any coverage above ~5 % counts) grow its masks; a 4x
    # supersampled render thresholded at the same coverage matches it far closer, and loses a
    # lot when shifted by one pixel, so this pins the pixel convention.
    sel = slice(None, None, 8)
    cov = crop_and_resize(render_silhouettes(seq[sel], faces, cam, size=(1536, 1536)), (0, 0, 1536), 384)
    ious = [iou(c > 0.05, v) for c, v in zip(cov, video[sel], strict=True)]
    assert np.mean(ious) > floor_aa
    shifted = [iou(np.roll(c > 0.05, 1, axis=1), v) for c, v in zip(cov, video[sel], strict=True)]
    assert np.mean(shifted) < np.mean(ious) - 0.02


# ---- framing ------------------------------------------------------------------------------------
def brute_force_crop(img: np.ndarray, box: tuple[float, float, float], size: int) -> np.ndarray:
    """Exact area average by explicit rectangle overlaps (one output pixel at a time)."""
    x0, y0, side = box
    step = side / size
    out = np.zeros((size, size))
    H, W = img.shape
    for p in range(size):
        for q in range(size):
            ya, yb = y0 + p * step, y0 + (p + 1) * step
            xa, xb = x0 + q * step, x0 + (q + 1) * step
            acc = 0.0
            for i in range(H):
                oy = min(yb, i + 1) - max(ya, i)
                if oy <= 0:
                    continue
                for j in range(W):
                    ox = min(xb, j + 1) - max(xa, j)
                    if ox > 0:
                        acc += img[i, j] * ox * oy
            out[p, q] = acc / step**2
    return out


def test_frame_box_and_output() -> None:
    masks = np.zeros((3, 64, 64), np.float32)
    masks[0, 10:20, 30:40] = 1.0
    masks[2, 12:18, 40:50] = 1.0  # union: rows 10..19, columns 30..49
    masks[1, 0, 0] = 0.5  # not foreground: only values above 0.5 count
    out = frame(masks, 24)
    side = 20 * FRAME_MARGIN
    assert out.box == pytest.approx((40 - side / 2, 15 - side / 2, side))
    assert out.masks.shape == (3, 24, 24) and out.masks.dtype == np.float32
    # side 24 source px -> 24 output px: the crop is a pure shift by (x0, y0) = (28, 3)
    assert np.array_equal(out.masks[0], masks[0, 3:27, 28:52])
    # area is conserved (the box holds all the foreground)
    for t in range(3):
        assert out.masks[t].sum() * (side / 24) ** 2 == pytest.approx(masks[t, 3:27, 28:52].sum())


def test_frame_matches_brute_force_area_average() -> None:
    rng = np.random.default_rng(3)
    for _ in range(4):
        m = (rng.random((2, 13, 17)) > 0.6).astype(np.float32) * rng.random((2, 13, 17)).astype(np.float32)
        m[0, rng.integers(13), rng.integers(17)] = 1.0
        S = int(rng.integers(3, 9))
        out = frame(m, S)
        for t in range(2):
            assert np.allclose(out.masks[t], brute_force_crop(m[t], out.box, S), atol=1e-5)


def test_frame_pads_with_zero_outside_the_image() -> None:
    masks = np.zeros((1, 40, 40), np.float32)
    masks[0, :10, :10] = 1.0  # touches the top-left corner: the box reaches outside the image
    out = frame(masks, 12)
    x0, y0, side = out.box
    assert x0 == pytest.approx(-1.0) and y0 == pytest.approx(-1.0) and side == pytest.approx(12.0)
    assert np.all(out.masks[0, 0, :] == 0) and np.all(out.masks[0, :, 0] == 0)
    assert np.all(out.masks[0, 1:11, 1:11] == 1) and out.masks.sum() == pytest.approx(100.0)
    assert crop_and_resize(masks, (100.0, 100.0, 10.0), 4).sum() == 0


def test_frame_without_foreground_raises() -> None:
    with pytest.raises(ValueError, match="no foreground"):
        frame(np.zeros((4, 16, 16)), 8)
    with pytest.raises(ValueError, match="no foreground"):
        frame(np.full((4, 16, 16), 0.5), 8)


def test_render_framed_silhouettes() -> None:
    seq, faces = torus_poses(6, seed=5)
    out = render_framed_silhouettes(seq, faces, 64)
    assert out.masks.shape == (6, 64, 64) and out.masks.dtype == np.float32
    assert out.masks.min() >= 0.0 and out.masks.max() <= 1.0
    # anti-aliased edges: fractional coverage appears along the outline
    assert np.any((out.masks > 0.05) & (out.masks < 0.95))
    # the union's bounding box spans 1 / 1.2 of the framed side along its larger dimension
    fg = out.masks.max(axis=0) > 0.5
    rows, cols = np.flatnonzero(fg.any(1)), np.flatnonzero(fg.any(0))
    extent = max(rows[-1] - rows[0] + 1, cols[-1] - cols[0] + 1)
    assert abs(extent - 64 / FRAME_MARGIN) <= 1.5
    # and it is centred
    assert abs((rows[0] + rows[-1] + 1) / 2 - 32) <= 1.5 and abs((cols[0] + cols[-1] + 1) / 2 - 32) <= 1.5
