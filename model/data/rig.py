"""Skeletons, rotations, forward kinematics and linear blend skinning for procedural subjects.

Conventions: glTF world (+Y up, the subject faces +Z, +X is the subject's left). Every joint's rest
frame is aligned with the world axes; its motion is given as three anatomical angles about axes
fixed in that frame (:attr:`Skeleton.axes`), computed from the bone direction ``d`` (joint -> child):

* ``flex``: about ``d x z`` (or ``d x y`` for bones along ±z): positive bends the bone toward the
  front (+Z), or up (+Y) for bones that already point along ±Z (necks, tails, spines of animals);
* ``abduct``: about ``d x flex``, signed so that positive lifts lateral bones (wings, T-pose arms)
  up and swings other bones away from the midline (toward +X on the midline);
* ``twist``: about ``d``.

The local rotation is the rotation vector ``flex·a_flex + abduct·a_abduct + twist·a_twist``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np

__all__ = [
    "Skeleton",
    "SkeletonBuilder",
    "axis_angle_matrix",
    "euler_matrix",
    "forward_kinematics",
    "linear_blend_skinning",
    "rot_x",
    "rot_y",
    "rot_z",
]


#################################################################################
#                                 Rotations                                     #
#################################################################################


def rot_x(a: np.ndarray | float) -> np.ndarray:
    """Rotation matrices about +X: (...,) angles -> (..., 3, 3)."""
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def rot_y(a: np.ndarray | float) -> np.ndarray:
    """Rotation matrices about +Y: (...,) angles -> (..., 3, 3)."""
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def rot_z(a: np.ndarray | float) -> np.ndarray:
    """Rotation matrices about +Z: (...,) angles -> (..., 3, 3)."""
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def euler_matrix(angles: np.ndarray) -> np.ndarray:
    """(..., 3) local angles (pitch x, yaw y, roll z) -> (..., 3, 3) ``Ry @ Rx @ Rz``."""
    a = np.asarray(angles, dtype=np.float64)
    return rot_y(a[..., 1]) @ rot_x(a[..., 0]) @ rot_z(a[..., 2])


def axis_angle_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues: (..., 3) rotation vectors -> (..., 3, 3)."""
    r = np.asarray(rotvec, dtype=np.float64)
    theta = np.linalg.norm(r, axis=-1, keepdims=True)
    k = r / np.where(theta > 1e-12, theta, 1.0)
    kx, ky, kz = k[..., 0], k[..., 1], k[..., 2]
    zero = np.zeros_like(kx)
    K = np.stack([np.stack([zero, -kz, ky], -1), np.stack([kz, zero, -kx], -1),
                  np.stack([-ky, kx, zero], -1)], -2)
    s = np.sin(theta)[..., None]
    c = np.cos(theta)[..., None]
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + s * K + (1.0 - c) * (K @ K)


#################################################################################
#                                 Skeleton                                      #
#################################################################################


@dataclass
class Skeleton:
    """A joint tree in rest pose: parents precede children (``parents[j] < j``; root has -1)."""

    names: list[str]
    parents: np.ndarray  # (J,) int64
    rest: np.ndarray  # (J, 3) rest joint positions (world)
    limits: np.ndarray  # (J, 3, 2) radians: (lo, hi) of (flex, abduct, twist)
    axes: np.ndarray  # (J, 3, 3) rows: flex, abduct and twist axes in the rest frame
    groups: dict[str, list[int]] = field(default_factory=dict)  # semantic chains ("leg_l", "spine", ...)

    @property
    def n_joints(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def clamp(self, angles: np.ndarray) -> np.ndarray:
        """Clip (..., J, 3) local angles to the joint limits."""
        return np.clip(angles, self.limits[..., 0], self.limits[..., 1])

    def children(self, j: int) -> list[int]:
        return [int(c) for c in np.flatnonzero(self.parents == j)]

    def local_rotations(self, angles: np.ndarray) -> np.ndarray:
        """(T, J, 3) anatomical angles (flex, abduct, twist), radians -> (T, J, 3, 3) local rotations."""
        return axis_angle_matrix(np.einsum("tjk,jkc->tjc", angles, self.axes))


class SkeletonBuilder:
    """Incremental construction: ``add(name, parent, position, limits_deg, group)`` -> joint index."""

    def __init__(self) -> None:
        self.names: list[str] = []
        self.parents: list[int] = []
        self.rest: list[np.ndarray] = []
        self.limits: list[np.ndarray] = []
        self.groups: dict[str, list[int]] = {}
        self.directions: list[np.ndarray | None] = []

    def add(
        self,
        name: str,
        parent: int,
        position: np.ndarray | tuple[float, float, float],
        limits_deg: tuple = (45.0, 30.0, 30.0),
        group: str | None = None,
        direction: np.ndarray | tuple[float, float, float] | None = None,
    ) -> int:
        """``limits_deg``: per angle (flex, abduct, twist) a symmetric half-range or a (lo, hi) pair, degrees;
        ``direction``: the bone direction when the joint has no child (else joint -> first child)."""
        if parent >= len(self.names):
            raise ValueError("a parent must be added before its children")
        lim = np.array([(-abs(float(c)), abs(float(c))) if np.ndim(c) == 0 else (float(c[0]), float(c[1]))
                        for c in limits_deg])
        self.names.append(name)
        self.parents.append(int(parent))
        self.rest.append(np.asarray(position, dtype=np.float64).reshape(3))
        self.limits.append(np.radians(lim))
        self.directions.append(None if direction is None else np.asarray(direction, dtype=np.float64))
        j = len(self.names) - 1
        if group is not None:
            self.groups.setdefault(group, []).append(j)
        return j

    def build(self) -> Skeleton:
        rest = np.stack(self.rest)
        axes = np.stack([
            _anatomical_axes(self._direction(j, rest), rest[j]) for j in range(len(self.names))
        ])
        return Skeleton(
            names=list(self.names),
            parents=np.asarray(self.parents, dtype=np.int64),
            rest=rest,
            limits=np.stack(self.limits),
            axes=axes,
            groups={k: list(v) for k, v in self.groups.items()},
        )

    def _direction(self, j: int, rest: np.ndarray) -> np.ndarray:
        if self.directions[j] is not None:
            d = self.directions[j]
        else:
            kids = [c for c, p in enumerate(self.parents) if p == j]
            d = rest[kids[0]] - rest[j] if kids else np.array([0.0, 1.0, 0.0])
        n = float(np.linalg.norm(d))
        return d / n if n > 1e-12 else np.array([0.0, 1.0, 0.0])


def _anatomical_axes(d: np.ndarray, position: np.ndarray) -> np.ndarray:
    """(3, 3) rows (flex, abduct, twist) for a bone of unit direction ``d`` starting at ``position``."""
    z, y = np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])
    flex = np.cross(d, z)
    if np.linalg.norm(flex) < 0.3:  # bone along ±Z: flex lifts it
        flex = np.cross(d, y)
    flex /= np.linalg.norm(flex)
    abd = np.cross(d, flex)
    abd /= np.linalg.norm(abd)
    motion = np.cross(abd, d)  # where a small positive abduction moves the bone's tip
    want = y if abs(d[0]) > 0.5 else np.array([1.0 if position[0] >= 0 else -1.0, 0.0, 0.0])
    if motion @ want < 0:
        abd = -abd
    return np.stack([flex, abd, d])


#################################################################################
#                        Forward kinematics and skinning                         #
#################################################################################


def forward_kinematics(
    skeleton: Skeleton, local_rot: np.ndarray, root_rot: np.ndarray | None = None,
    root_trans: np.ndarray | None = None,
) -> np.ndarray:
    """Skinning transforms ``G`` (T, J, 3, 4): a rest point ``v`` bound to joint j goes to ``G[:, j] @ [v, 1]``.

    local_rot: (T, J, 3, 3) rotation of each joint in its (world-aligned) rest frame;
    root_rot: (T, 3, 3) and root_trans: (T, 3) move the whole skeleton about the root joint's rest position.
    """
    T, J = local_rot.shape[:2]
    rest = skeleton.rest
    world_rot = np.empty((T, J, 3, 3))
    world_pos = np.empty((T, J, 3))
    for j in range(J):
        p = skeleton.parents[j]
        if p < 0:
            rr = local_rot[:, j] if root_rot is None else root_rot @ local_rot[:, j]
            world_rot[:, j] = rr
            world_pos[:, j] = rest[j] if root_trans is None else rest[j] + root_trans
        else:
            world_rot[:, j] = world_rot[:, p] @ local_rot[:, j]
            world_pos[:, j] = world_pos[:, p] + world_rot[:, p] @ (rest[j] - rest[p])
    G = np.empty((T, J, 3, 4))
    G[..., :3] = world_rot
    G[..., 3] = world_pos - np.einsum("tjab,jb->tja", world_rot, rest)
    return G


@numba.njit(cache=True, parallel=False)
def _lbs(out, verts, jidx, wts, G):
    T = G.shape[0]
    N, K = jidx.shape
    for t in range(T):
        for n in range(N):
            x, y, z = verts[n, 0], verts[n, 1], verts[n, 2]
            ax = 0.0
            ay = 0.0
            az = 0.0
            for k in range(K):
                w = wts[n, k]
                if w == 0.0:
                    continue
                m = G[t, jidx[n, k]]
                ax += w * (m[0, 0] * x + m[0, 1] * y + m[0, 2] * z + m[0, 3])
                ay += w * (m[1, 0] * x + m[1, 1] * y + m[1, 2] * z + m[1, 3])
                az += w * (m[2, 0] * x + m[2, 1] * y + m[2, 2] * z + m[2, 3])
            out[t, n, 0] = ax
            out[t, n, 1] = ay
            out[t, n, 2] = az


def linear_blend_skinning(
    vertices: np.ndarray, joint_idx: np.ndarray, weights: np.ndarray, G: np.ndarray
) -> np.ndarray:
    """vertices (N, 3) rest; joint_idx / weights (N, K) (weights sum to 1); G (T, J, 3, 4) -> (T, N, 3)."""
    out = np.empty((G.shape[0], vertices.shape[0], 3))
    _lbs(out, np.ascontiguousarray(vertices, dtype=np.float64), np.ascontiguousarray(joint_idx, dtype=np.int64),
         np.ascontiguousarray(weights, dtype=np.float64), np.ascontiguousarray(G, dtype=np.float64))
    return out
