"""The pinhole camera of DESIGN.md §3 and the rule that frames a vertex sequence.

Conventions (the dev clips in ``shared/data/dev/*/meta.json`` were rendered with exactly these):

- World: glTF coordinates, right-handed, +Y up, the subject faces +Z.
- Camera: OpenGL style, it looks down its own -Z axis with +Y up; the default training camera sits
  on the world +Z side of the subject looking toward -Z.
- Image: pixel (0, 0) is the top-left corner, ``u`` grows to the right and ``v`` downward; pixel
  (i, j) (row i, column j) covers ``[j, j+1) x [i, i+1)`` and its centre is ``(j + 0.5, i + 0.5)``.
- Intrinsics: square pixels, ``fy = (H / 2) / tan(yfov / 2)``, ``fx = fy``, principal point at the
  image centre ``(W / 2, H / 2)``.

Framing rule (:func:`fit_camera`), recovered from the dev clips' meta.json to ~1e-8 relative: aim at
the centre ``c`` of the union bounding box of all frames and choose the smallest distance ``d``
(camera at ``c + d·ẑ``) at which every vertex of every frame projects inside ``fill`` of the image's
half-width and half-height, i.e. ``d = max_i [dz_i + max(|dx_i| / (fill·tan_x), |dy_i| / (fill·tan_y))]``
with ``(dx, dy, dz) = p_i − c``, ``tan_y = tan(yfov / 2)``, ``tan_x = tan_y · W / H``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

Vec3 = tuple[float, float, float]

#: Default near plane, relative to the camera's distance to its look-at point (only used to clip
#: triangles that reach behind the camera; silhouettes need no depth range).
NEAR_FRACTION = 1e-4


def _vec3(v: Any) -> Vec3:
    a = np.asarray(v, dtype=np.float64).reshape(3)
    return (float(a[0]), float(a[1]), float(a[2]))


@dataclass(frozen=True)
class Camera:
    """A perspective pinhole camera (OpenGL-style view, top-left-origin pixel coordinates)."""

    position: Vec3
    look_at: Vec3
    up: Vec3 = (0.0, 1.0, 0.0)
    yfov_deg: float = 40.0
    width: int = 256
    height: int = 256
    znear: float | None = None  # None: NEAR_FRACTION x distance

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _vec3(self.position))
        object.__setattr__(self, "look_at", _vec3(self.look_at))
        object.__setattr__(self, "up", _vec3(self.up))
        if not 0.0 < self.yfov_deg < 180.0:
            raise ValueError(f"yfov_deg must be in (0, 180), got {self.yfov_deg}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        if self.distance <= 0.0:
            raise ValueError("camera position and look_at coincide")
        f = np.subtract(self.look_at, self.position)
        if np.linalg.norm(np.cross(f, self.up)) <= 1e-12 * np.linalg.norm(f) * np.linalg.norm(self.up):
            raise ValueError("camera up vector is parallel to the viewing direction")

    # ---- construction ---------------------------------------------------------------------
    @classmethod
    def from_dict(cls, d: Mapping[str, Any], size: tuple[int, int] | None = None) -> Camera:
        """A camera from a meta.json ``camera`` block (``resolution`` is ``[width, height]``).

        ``size=(H, W)`` overrides the resolution (intrinsics scale with it, the FOV is kept).
        """
        if size is None:
            w, h = d.get("resolution", (256, 256))
        else:
            h, w = size
        return cls(
            position=d["position"], look_at=d["look_at"], up=d.get("up", (0.0, 1.0, 0.0)),
            yfov_deg=float(d.get("yfov_deg", 40.0)), width=int(w), height=int(h),
        )

    def to_dict(self) -> dict[str, Any]:
        """The meta.json-style description of this camera."""
        fx, fy = self.focal
        cx, cy = self.principal_point
        return {
            "convention": "glTF world frame (+Y up); OpenGL-style camera looking down its -Z axis",
            "position": list(self.position), "look_at": list(self.look_at), "up": list(self.up),
            "yfov_deg": self.yfov_deg, "distance": self.distance, "resolution": [self.width, self.height],
            "intrinsics": {"fx": fx, "fy": fy, "cx": cx, "cy": cy,
                           "note": "pinhole; pixel (0,0) = top-left corner; image y grows downward"},
        }

    def with_size(self, height: int, width: int) -> Camera:
        """The same view at another resolution (same vertical FOV)."""
        return replace(self, width=int(width), height=int(height))

    # ---- derived quantities ---------------------------------------------------------------
    @property
    def size(self) -> tuple[int, int]:
        """``(H, W)``."""
        return (self.height, self.width)

    @property
    def distance(self) -> float:
        return float(np.linalg.norm(np.subtract(self.look_at, self.position)))

    @property
    def near(self) -> float:
        return float(self.znear) if self.znear else NEAR_FRACTION * self.distance

    @property
    def focal(self) -> tuple[float, float]:
        """``(fx, fy)`` in pixels."""
        fy = 0.5 * self.height / math.tan(math.radians(self.yfov_deg) / 2.0)
        return (fy, fy)

    @property
    def principal_point(self) -> tuple[float, float]:
        """``(cx, cy)`` in pixels (the image centre)."""
        return (0.5 * self.width, 0.5 * self.height)

    def intrinsics(self) -> np.ndarray:
        """K [3,3] for the (x right, y down, z forward) pixel convention."""
        fx, fy = self.focal
        cx, cy = self.principal_point
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    def rotation(self) -> np.ndarray:
        """R [3,3], rows = camera right, up and backward (+Z_cam) axes in world coordinates."""
        f = np.subtract(self.look_at, self.position)
        f = f / np.linalg.norm(f)
        r = np.cross(f, self.up)
        r = r / np.linalg.norm(r)
        u = np.cross(r, f)
        return np.stack([r, u, -f])

    def view_matrix(self) -> np.ndarray:
        """World -> camera [4,4] (OpenGL lookAt)."""
        R = self.rotation()
        M = np.eye(4)
        M[:3, :3] = R
        M[:3, 3] = -R @ np.asarray(self.position)
        return M

    def projection_matrix(self, znear: float | None = None, zfar: float | None = None) -> np.ndarray:
        """OpenGL perspective projection [4,4] (camera -> clip space, NDC y up)."""
        n = self.near if znear is None else znear
        f = 1e3 * self.distance if zfar is None else zfar
        t = math.tan(math.radians(self.yfov_deg) / 2.0)
        a = self.width / self.height
        return np.array([
            [1.0 / (a * t), 0.0, 0.0, 0.0],
            [0.0, 1.0 / t, 0.0, 0.0],
            [0.0, 0.0, (f + n) / (n - f), 2.0 * f * n / (n - f)],
            [0.0, 0.0, -1.0, 0.0],
        ])

    # ---- mapping points -------------------------------------------------------------------
    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points [..., 3] -> camera coordinates [..., 3] (visible points have z < 0)."""
        p = np.asarray(points, dtype=np.float64)
        return (p - np.asarray(self.position)) @ self.rotation().T

    def depth(self, points: np.ndarray) -> np.ndarray:
        """Distance in front of the camera along its axis [...] (negative behind it)."""
        return -self.to_camera(points)[..., 2]

    def project(self, points: np.ndarray) -> np.ndarray:
        """World points [..., 3] -> pixel coordinates [..., 2] as (u, v) = (column, row) axis values.

        Points at or behind the camera plane give inf/nan or mirrored values; check :meth:`depth`.
        """
        pc = self.to_camera(points)
        fx, fy = self.focal
        cx, cy = self.principal_point
        with np.errstate(divide="ignore", invalid="ignore"):
            z = -pc[..., 2]
            return np.stack([cx + fx * pc[..., 0] / z, cy - fy * pc[..., 1] / z], axis=-1)


def fit_camera(
    seq: np.ndarray, yfov_deg: float = 40.0, fill: float = 0.8, size: tuple[int, int] = (256, 256),
) -> Camera:
    """The training camera for a vertex sequence ``seq`` [T,N,3] (or [N,3]); ``size = (H, W)``.

    On the +Z side looking toward -Z, +Y up, aimed at the centre of the union bounding box of all
    frames, at the smallest distance where every vertex projects within ``fill`` of the
    half-width and half-height (the module docstring gives the formula).
    """
    p = np.asarray(seq, dtype=np.float64).reshape(-1, 3)
    if p.shape[0] == 0 or not np.isfinite(p).all():
        raise ValueError("fit_camera needs a non-empty, finite vertex sequence")
    if not 0.0 < fill <= 1.0:
        raise ValueError(f"fill must be in (0, 1], got {fill}")
    h, w = size
    # Coordinates as rows: numpy reduces the columns of a (M, 3) array about 18x slower than it copies the
    # transpose and reduces its rows (6.6 against 0.36 ms for 320k points; session 27), and the refinement
    # fits a camera 30 times per run.
    rows = np.ascontiguousarray(p.T)  # (3, M)
    centre = 0.5 * (rows.min(axis=1) + rows.max(axis=1))
    q = rows - centre[:, None]
    tan_y = math.tan(math.radians(yfov_deg) / 2.0)
    tan_x = tan_y * w / h
    reach = np.maximum(np.abs(q[0]) / (fill * tan_x), np.abs(q[1]) / (fill * tan_y))
    d = float(np.max(q[2] + reach))
    if not d > float(q[2].max()):
        raise ValueError("fit_camera: the sequence has no extent across the view direction")
    position = centre + np.array([0.0, 0.0, d])
    return Camera(position=position, look_at=centre, up=(0.0, 1.0, 0.0), yfov_deg=yfov_deg,
                  width=int(w), height=int(h))
