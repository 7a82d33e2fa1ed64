"""What the model sees of a clip (framed silhouettes through model/silhouette.py) and small shaded
renders of meshes for previews.

Silhouettes: the subject is turned by a small random yaw about the vertical through the centre of
the clip's first frame (the video is an imperfect front view), then rendered and framed by the one
training-data recipe, :func:`model.silhouette.render_framed_silhouettes` (DESIGN.md §3). The mesh
data keep the subject's own frame: the model must answer in the frame of the condition mesh.
Silhouettes are stored as uint8 levels (``round(255·mask)``) compressed with zlib: exact to 1/255
of the area-averaged masks, about 20-40x smaller than raw bytes.
"""

from __future__ import annotations

import zlib

import numpy as np

from model.camera import fit_camera
from model.data.rig import rot_y
from model.silhouette import render_framed_silhouettes

__all__ = ["compress_masks", "decompress_masks", "render_clip_silhouettes", "shaded_render", "yaw_sequence"]


def yaw_sequence(seq: np.ndarray, yaw_deg: float) -> np.ndarray:
    """Rotate (T, N, 3) by ``yaw_deg`` about the vertical axis through the first frame's centroid."""
    c = seq[0].mean(axis=0)
    R = rot_y(np.radians(yaw_deg))
    flat = (seq - c).reshape(-1, 3) @ R.T  # one (T·N, 3) product: stacked 3x3 products are slow in numpy
    return flat.reshape(seq.shape) + c


def render_clip_silhouettes(
    seq: np.ndarray, faces: np.ndarray, size: int, yaw_deg: float = 0.0, oversample: int = 4,
) -> np.ndarray:
    """Framed silhouettes (T, size, size) float32 of ``seq`` seen from the front turned by ``yaw_deg``."""
    s = yaw_sequence(seq, yaw_deg) if yaw_deg else seq
    return render_framed_silhouettes(s, faces, size, oversample=oversample).masks


def compress_masks(masks: np.ndarray, level: int = 1) -> bytes:
    """(T, S, S) float in [0, 1] -> zlib of uint8 levels (deterministic for a given zlib)."""
    q = np.round(np.clip(masks, 0.0, 1.0) * 255.0).astype(np.uint8)
    return zlib.compress(q.tobytes(), level)


def decompress_masks(blob: bytes, shape: tuple[int, int, int]) -> np.ndarray:
    """Inverse of :func:`compress_masks` -> (T, S, S) float32 in [0, 1]."""
    q = np.frombuffer(zlib.decompress(blob), dtype=np.uint8).reshape(shape)
    return q.astype(np.float32) / 255.0


def shaded_render(
    vertices: np.ndarray, faces: np.ndarray, size: int = 160, yaw_deg: float = 30.0, frame_of: np.ndarray | None = None,
) -> np.ndarray:
    """A small flat-shaded grey render (size, size) uint8 of a mesh, seen from the front turned by ``yaw_deg``.

    Painter's algorithm (faces drawn far to near with PIL); ``frame_of`` (T, N, 3) fixes the camera
    on a whole sequence so several frames of one clip share it. For previews only.
    """
    from PIL import Image, ImageDraw

    ref = vertices[None] if frame_of is None else frame_of
    c = ref.reshape(-1, 3).mean(axis=0)
    R = rot_y(np.radians(yaw_deg))
    v = (vertices - c) @ R.T + c
    cam = fit_camera((ref.reshape(-1, 3) - c) @ R.T + c, fill=0.85, size=(size, size))
    uv = cam.project(v)
    depth = cam.depth(v)
    tri = v[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    view = np.asarray(cam.position) - tri.mean(axis=1)
    view /= np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-12)
    light = np.array([0.4, 0.7, 0.6])
    light /= np.linalg.norm(light)
    facing = np.einsum("ij,ij->i", n, view)
    # back faces (seen through holes / from inside) are drawn darker
    lum = np.where(facing > 0, 0.25 + 0.75 * np.abs(n @ light), 0.15)
    order = np.argsort(-depth[faces].mean(axis=1), kind="stable")
    img = Image.new("L", (size, size), 255)
    draw = ImageDraw.Draw(img)
    for f in order:
        pts = [tuple(uv[i]) for i in faces[f]]
        g = int(40 + 200 * lum[f])
        draw.polygon(pts, fill=g)
    return np.asarray(img)
