"""Procedural subjects: random skeletons dressed in SDF primitives, meshed and skinned.

Seven families (:data:`FAMILIES`), each with several kinds and random proportions, limb counts and
thicknesses. Every subject faces +Z with +Y up and stands on (or floats just above) y = 0. Rigged
families get smooth linear-blend-skinning weights from their primitives (:mod:`model.data.shapes`);
articulated objects get near-rigid weights (small blend); non-rigid objects keep a one-joint
skeleton for root motion and are deformed analytically (:mod:`model.data.motions`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from model.data.rig import Skeleton, SkeletonBuilder, rot_x, rot_y, rot_z
from model.data.shapes import Primitive, capsule, ellipsoid, mesh_primitives, round_box, skin_weights

__all__ = ["FAMILIES", "KINDS", "Subject", "build_subject"]

FAMILIES = ("biped", "quadruped", "flyer", "long_body", "many_limbed", "articulated", "nonrigid")
KINDS: dict[str, tuple[str, ...]] = {
    "biped": ("humanoid", "robot", "stylised"),
    "quadruped": ("horse", "dog", "heavy", "lizard"),
    "flyer": ("bird", "bat", "insect"),
    "long_body": ("snake", "fish", "eel"),
    "many_limbed": ("spider", "octopus", "centipede"),
    "articulated": ("lamp", "door", "clamp", "lid"),
    "nonrigid": ("flag", "jelly", "plant"),
}


@dataclass
class Subject:
    """A meshed, skinned subject in its rest pose."""

    family: str
    kind: str
    vertices: np.ndarray  # (N, 3) rest pose
    faces: np.ndarray  # (F, 3) int64, outward winding
    skeleton: Skeleton
    joint_idx: np.ndarray  # (N, K) int64
    weights: np.ndarray  # (N, K) float64, rows sum to 1
    params: dict[str, Any] = field(default_factory=dict)  # what the motions need (sizes, gait layout, ...)

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def height(self) -> float:
        return float(np.ptp(self.vertices[:, 1]))

    @property
    def extent(self) -> float:
        return float(np.ptp(self.vertices, axis=0).max())


class _Body:
    """Skeleton + primitives under construction."""

    def __init__(self) -> None:
        self.sk = SkeletonBuilder()
        self.prims: list[Primitive] = []
        self.params: dict[str, Any] = {}

    def joint(self, name: str, parent: int, pos, limits=(30.0, 20.0, 20.0), group: str | None = None,
              direction=None) -> int:
        return self.sk.add(name, parent, np.asarray(pos, float), limits, group, direction)

    def limb(
        self, name: str, parent: int, start, direction, lengths: list[float], radii: list[float],
        limits: list, group: str, flat: tuple[float, float] | None = None, boxy: bool = False,
    ) -> list[int]:
        """A chain of segments from ``start`` along ``direction`` (unit (3,) or one per segment (S, 3)).

        ``radii`` has one more entry than ``lengths`` (tapering); ``flat = (sx, sz)`` squashes the
        segments into ellipsoids (wings, fins); ``boxy`` makes rounded boxes (robots).
        """
        dirs = np.asarray(direction, float)
        dirs = np.broadcast_to(dirs, (len(lengths), 3)) if dirs.ndim == 1 else dirs
        p = np.asarray(start, float)
        joints = []
        for i, length in enumerate(lengths):
            d = dirs[i] / np.linalg.norm(dirs[i])
            q = p + d * length
            j = self.joint(f"{name}{i}", parent if i == 0 else joints[-1], p, limits[min(i, len(limits) - 1)],
                           group, direction=d)
            joints.append(j)
            ra, rb = radii[i], radii[i + 1]
            if flat is not None:
                self._flat_segment(j, p, q, ra, rb, flat)
            elif boxy:
                self.box_segment(j, p, q, ra, rb)
            else:
                self.prims.append(capsule(j, p, q, ra, rb))
            p = q
        self.params.setdefault("chains", {})[name] = joints
        return joints

    def _flat_segment(self, j: int, a: np.ndarray, b: np.ndarray, ra: float, rb: float, flat) -> None:
        """An ellipsoid spanning a -> b whose cross-section is scaled by ``flat`` (wing / fin panels)."""
        d = b - a
        length = float(np.linalg.norm(d))
        rot = _frame_from_axis(d / length)
        r = 0.5 * (ra + rb)
        self.prims.append(ellipsoid(j, 0.5 * (a + b), [r * flat[0], r * flat[1], 0.5 * length + 0.5 * r], rot))

    def box_segment(self, j: int, a: np.ndarray, b: np.ndarray, ra: float, rb: float) -> None:
        d = b - a
        length = float(np.linalg.norm(d))
        rot = _frame_from_axis(d / length)
        r = 0.5 * (ra + rb)
        self.prims.append(round_box(j, 0.5 * (a + b), [r, r, 0.5 * length + 0.3 * r], 0.35 * r, rot))

    def add(self, prim: Primitive) -> None:
        self.prims.append(prim)


def _frame_from_axis(z: np.ndarray) -> np.ndarray:
    """A rotation whose third column is ``z`` (local z axis -> world ``z``)."""
    helper = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def _unit(*v: float) -> np.ndarray:
    a = np.asarray(v, float)
    return a / np.linalg.norm(a)


#################################################################################
#                                   Bipeds                                      #
#################################################################################


def _biped(rng: np.random.Generator, kind: str) -> tuple[_Body, float, float]:
    u = rng.uniform
    b = _Body()
    boxy = kind == "robot"
    s_head = u(1.4, 2.2) if kind == "stylised" else u(0.85, 1.2)
    thick = u(0.75, 1.45)
    leg_up, leg_lo = u(0.36, 0.5), u(0.34, 0.48)
    if kind == "stylised":
        leg_up, leg_lo = leg_up * u(0.5, 0.8), leg_lo * u(0.5, 0.8)
    foot_h = 0.06 * thick
    hip_y = leg_up + leg_lo + foot_h
    torso = u(0.42, 0.62)
    hip_w = u(0.08, 0.13) * thick
    sh_w = u(0.15, 0.24) * thick
    pelvis = b.joint("pelvis", -1, (0, hip_y, 0), (20, 15, 30), "spine")
    spine = b.joint("spine", pelvis, (0, hip_y + 0.45 * torso, 0), (35, 25, 35), "spine")
    chest = b.joint("chest", spine, (0, hip_y + torso, 0), (20, 15, 25), "spine")
    neck_len = u(0.06, 0.14)
    neck = b.joint("neck", chest, (0, hip_y + torso + 0.05, 0), (35, 30, 60), "head")
    head_r = 0.11 * s_head
    head_c = np.array([0, hip_y + torso + 0.05 + neck_len + head_r, 0.01])
    head = b.joint("head", neck, head_c - [0, 0.6 * head_r, 0], (30, 25, 50), "head", direction=(0, 1, 0))
    r_w = 0.11 * thick
    if boxy:
        b.box_segment(pelvis, np.array([0, hip_y - 0.05, 0]), np.array([0, hip_y + 0.45 * torso, 0]), r_w * 1.2, r_w)
        b.add(round_box(chest, [0, hip_y + 0.75 * torso, 0], [sh_w * 0.95, 0.3 * torso, r_w * 1.05], 0.03))
        b.add(round_box(head, head_c, [head_r * 0.9, head_r, head_r * 0.9], 0.3 * head_r))
    else:
        b.add(ellipsoid(pelvis, [0, hip_y, 0], [hip_w + 0.07 * thick, 0.1 * thick, 0.09 * thick]))
        b.add(capsule(spine, [0, hip_y + 0.1, 0], [0, hip_y + 0.6 * torso, 0], r_w, r_w * u(0.9, 1.15)))
        b.add(ellipsoid(chest, [0, hip_y + 0.78 * torso, 0.0], [sh_w * 0.9, 0.25 * torso, r_w * 1.1]))
        b.add(ellipsoid(head, head_c, [head_r * u(0.85, 1.0), head_r * u(1.0, 1.2), head_r]))
        if rng.random() < 0.4:  # snout / nose
            b.add(ellipsoid(head, head_c + [0, -0.2 * head_r, 0.8 * head_r], [0.4 * head_r] * 3))
    b.add(capsule(neck, [0, hip_y + torso, 0], head_c, 0.045 * thick, 0.04 * thick))
    # arms: rest angle below horizontal (0 = T-pose)
    arm_down = float(rng.choice([0.0, u(25, 50), u(60, 80)]))
    arm_len = [u(0.25, 0.34), u(0.22, 0.3), 0.08]
    r_arm = 0.045 * thick
    for side, sgn in (("l", 1.0), ("r", -1.0)):
        sh = np.array([sgn * sh_w, hip_y + 0.92 * torso, 0])
        clav = b.joint(f"clavicle_{side}", chest, [sgn * 0.03, hip_y + 0.92 * torso, 0], (10, 15, 10), f"arm_{side}",
                       direction=(sgn, 0, 0))
        b.add(capsule(clav, [sgn * 0.03, hip_y + 0.92 * torso, 0], sh, r_arm * 1.2))
        d = _unit(sgn * np.cos(np.radians(arm_down)), -np.sin(np.radians(arm_down)), 0)
        b.limb(f"arm_{side}", clav, sh, d, arm_len, [r_arm * 1.1, r_arm, r_arm * 0.8, r_arm * 0.9],
               [(70, 80, 60), ((0, 140), 20, 60), (40, 30, 40)], f"arm_{side}", boxy=boxy)
        hip = np.array([sgn * hip_w, hip_y, 0])
        leg = b.limb(f"leg_{side}", pelvis, hip, (0, -1, 0), [leg_up, leg_lo],
                     [0.07 * thick, 0.055 * thick, 0.045 * thick],
                     [((-30, 100), (-15, 45), 30), ((-130, 0), 5, 10)], f"leg_{side}", boxy=boxy)
        ankle = hip + [0, -(leg_up + leg_lo), 0]
        foot = b.joint(f"foot_{side}", leg[-1], ankle, (35, 15, 15), f"leg_{side}", direction=(0, 0, 1))
        b.add(capsule(foot, ankle, ankle + [0, -foot_h * 0.6, u(0.12, 0.18)], 0.045 * thick, 0.035 * thick))
    if kind != "robot" and rng.random() < 0.25:  # a tail
        b.limb("tail", pelvis, [0, hip_y, -0.06], _unit(0, -0.5, -1), [0.15, 0.15, 0.12],
               [0.04, 0.03, 0.02, 0.01], [(30, 40, 20)], "tail")
    b.params.update(legs=[("leg_l", 0.0), ("leg_r", 0.5)], arms=["arm_l", "arm_r"], arm_down=arm_down,
                    stride=leg_up + leg_lo, hip_height=hip_y)
    return b, (0.025 if boxy else 0.04), (0.03 if boxy else 0.05)


#################################################################################
#                                 Quadrupeds                                    #
#################################################################################


def _quadruped(rng: np.random.Generator, kind: str) -> tuple[_Body, float, float]:
    u = rng.uniform
    b = _Body()
    thick = {"horse": u(0.8, 1.1), "dog": u(0.8, 1.2), "heavy": u(1.4, 1.9), "lizard": u(0.8, 1.2)}[kind]
    leg = {"horse": u(0.55, 0.75), "dog": u(0.35, 0.5), "heavy": u(0.35, 0.5), "lizard": u(0.14, 0.22)}[kind]
    body = {"horse": u(0.7, 0.95), "dog": u(0.55, 0.8), "heavy": u(0.8, 1.1), "lizard": u(0.6, 0.9)}[kind]
    sprawl = u(0.6, 1.0) if kind == "lizard" else u(0.0, 0.1)
    r_body = 0.14 * thick * (1.2 if kind == "heavy" else 1.0)
    y = leg + r_body * 0.5
    zh, zs = -0.5 * body, 0.5 * body
    pelvis = b.joint("pelvis", -1, (0, y, zh), (15, 15, 20), "spine", direction=(0, 0, 1))
    spine = b.joint("spine", pelvis, (0, y + 0.02, 0), (25, 25, 25), "spine")
    chest = b.joint("chest", spine, (0, y + 0.03, zs), (15, 15, 20), "spine", direction=(0, 0, 1))
    b.add(ellipsoid(pelvis, [0, y, zh * 0.6], [r_body * 0.95, r_body, 0.35 * body]))
    b.add(ellipsoid(spine, [0, y + 0.02, 0.05 * body], [r_body, r_body * 1.05, 0.3 * body]))
    b.add(ellipsoid(chest, [0, y + 0.03, zs * 0.7], [r_body * 1.0, r_body * 1.1, 0.3 * body]))
    neck_up = {"horse": u(0.8, 1.4), "dog": u(0.4, 0.8), "heavy": u(0.1, 0.4), "lizard": u(0.0, 0.3)}[kind]
    neck_len = {"horse": u(0.35, 0.5), "dog": u(0.15, 0.25), "heavy": u(0.1, 0.2), "lizard": u(0.12, 0.2)}[kind]
    nd = _unit(0, neck_up, 1)
    neck = b.limb("neck", chest, [0, y + 0.05, zs], nd, [neck_len * 0.5, neck_len * 0.5],
                  [r_body * 0.55, r_body * 0.45, r_body * 0.4], [(30, 30, 30)], "head")
    head_base = np.array([0, y + 0.05, zs]) + nd * neck_len
    head_len = u(0.18, 0.3) * (1.2 if kind == "horse" else 1.0)
    head_dir = _unit(0, -0.4 if kind == "horse" else -0.1, 1)
    head = b.joint("head", neck[-1], head_base, (35, 30, 40), "head", direction=head_dir)
    b.add(capsule(head, head_base, head_base + head_dir * head_len, r_body * 0.45, r_body * u(0.2, 0.35)))
    if rng.random() < 0.6:  # ears / horns
        for sgn in (1.0, -1.0):
            b.add(capsule(head, head_base + [sgn * 0.04, 0.02, 0], head_base + [sgn * 0.07, 0.1, -0.02], 0.02, 0.008))
    tail_len = {"horse": u(0.3, 0.5), "dog": u(0.2, 0.4), "heavy": u(0.1, 0.2), "lizard": u(0.5, 0.9)}[kind]
    n_tail = int(rng.integers(3, 6))
    b.limb("tail", pelvis, [0, y + 0.02, zh - 0.2 * body], _unit(0, -0.3 if kind != "lizard" else -0.05, -1),
           [tail_len / n_tail] * n_tail, list(np.linspace(r_body * 0.35, r_body * 0.05, n_tail + 1)),
           [(25, 35, 15)], "tail")
    r_leg = 0.05 * thick * (1.3 if kind == "heavy" else 1.0)
    legs = []
    for front, z in ((True, zs * 0.75), (False, zh * 0.75)):
        for side, sgn in (("l", 1.0), ("r", -1.0)):
            name = f"leg_{'f' if front else 'h'}{side}"
            top = np.array([sgn * r_body * 0.6, y - 0.02, z])
            out = _unit(sgn * sprawl, -1.0 + 0.7 * sprawl, 0)
            if front:  # the carpus folds the lower leg backward, the hock folds it forward
                lim = [((-60, 60), (-10, 30), 15), ((-110, 5), 5, 5), ((-40, 60), 5, 5)]
            else:
                lim = [((-60, 60), (-10, 30), 15), ((-5, 110), 5, 5), ((-40, 60), 5, 5)]
            up, mid, low = leg * u(0.38, 0.45), leg * u(0.33, 0.4), 0.0
            low = leg - up - mid + r_leg * 0.5
            dirs = np.stack([out, (0, -1, 0.15 if not front else -0.05), (0, -1, 0.0)])
            legs.append((b.limb(name, pelvis if not front else chest, top, dirs, [up, mid, low],
                                [r_leg * 1.5, r_leg, r_leg * 0.8, r_leg * 0.9], lim, name), name))
    b.params.update(quad_legs=[n for _, n in legs], stride=leg, hip_height=y)
    return b, 0.04, 0.06


#################################################################################
#                                    Flyers                                     #
#################################################################################


def _flyer(rng: np.random.Generator, kind: str) -> tuple[_Body, float, float]:
    u = rng.uniform
    b = _Body()
    body = u(0.3, 0.5)
    r = body * u(0.22, 0.32)
    y = u(0.2, 0.4)
    root = b.joint("body", -1, (0, y, 0), (20, 20, 20), "spine", direction=(0, 0, 1))
    b.add(ellipsoid(root, [0, y, 0], [r, r * 1.05, 0.5 * body]))
    head_r = r * u(0.55, 0.8)
    neck = b.joint("neck", root, (0, y + 0.3 * r, 0.4 * body), (35, 35, 40), "head", direction=(0, 0.5, 1))
    hc = np.array([0, y + 0.6 * r, 0.5 * body + head_r * 0.8])
    b.add(ellipsoid(neck, hc, [head_r] * 3))
    if kind == "bird":
        b.add(capsule(neck, hc + [0, 0, head_r * 0.7], hc + [0, -0.2 * head_r, head_r * u(1.6, 2.4)],
                      head_r * 0.3, 0.01))
    span = body * {"bird": u(1.0, 1.7), "bat": u(1.0, 1.5), "insect": u(0.8, 1.3)}[kind]
    chord = body * {"bird": u(0.3, 0.45), "bat": u(0.45, 0.65), "insect": u(0.2, 0.3)}[kind]
    pairs = [0.1 * body] if kind != "insect" else [0.15 * body, -0.1 * body]
    wings = []
    for k, zw in enumerate(pairs):
        for side, sgn in (("l", 1.0), ("r", -1.0)):
            name = f"wing{k}_{side}"
            segs = [span * 0.35, span * 0.35, span * 0.3]
            radii = list(np.array([1.0, 0.9, 0.7, 0.35]) * chord)
            lim = [(40, (-70, 80), 40), (20, (-40, 40), 30), (20, (-40, 40), 30)]
            b.limb(name, root, [sgn * r * 0.7, y + 0.3 * r, zw], (sgn, 0.05, -0.05 * k), segs, radii, lim, name,
                   flat=(1.0, 0.14 if kind != "bat" else 0.1))
            wings.append(name)
    b.limb("tail", root, [0, y, -0.45 * body], _unit(0, 0.05, -1), [body * 0.2, body * 0.25],
           [r * 0.5, r * 0.35, r * 0.25], [(30, 30, 20)], "tail", flat=(2.0, 0.2) if kind == "bird" else None)
    for side, sgn in (("l", 1.0), ("r", -1.0)):
        b.limb(f"leg_{side}", root, [sgn * r * 0.35, y - 0.7 * r, 0.0], (0, -1, 0.2), [y * 0.4, y * 0.35],
               [r * 0.18, r * 0.12, r * 0.1], [((-60, 60), 20, 10), ((-90, 10), 5, 5)], f"leg_{side}")
    b.params.update(wings=wings, legs=[("leg_l", 0.0), ("leg_r", 0.5)], stride=y * 0.75, flap_span=span)
    return b, 0.02, 0.04


#################################################################################
#                                  Long bodies                                  #
#################################################################################


def _long_body(rng: np.random.Generator, kind: str) -> tuple[_Body, float, float]:
    u = rng.uniform
    b = _Body()
    n = int(rng.integers(8, 15)) if kind != "fish" else int(rng.integers(4, 7))
    length = {"snake": u(1.2, 2.2), "eel": u(0.9, 1.5), "fish": u(0.5, 0.9)}[kind]
    r0 = length * {"snake": u(0.03, 0.05), "eel": u(0.035, 0.06), "fish": u(0.1, 0.16)}[kind]
    y = r0 if kind == "snake" else u(0.2, 0.5)
    seg = length / n
    z0 = 0.5 * length
    if kind == "fish":
        prof = np.sin(np.pi * (0.15 + 0.8 * np.linspace(0, 1, n + 1))) + 0.08
        radii = list(r0 * prof)
    else:
        radii = list(r0 * np.linspace(1.0, 0.25, n + 1))
    head = b.joint("head", -1, (0, y, z0), (30, 30, 20), "spine", direction=(0, 0, -1))
    flat = (u(0.45, 0.65), 1.0) if kind == "fish" else None
    chain = b.limb("body", head, [0, y, z0], (0, 0, -1), [seg] * n, radii, [(20, 35, 10)], "body", flat=flat)
    if kind == "fish":
        # vertical tail fin, dorsal fin, pectoral fins
        tail = chain[-1]
        zt = z0 - length
        b.add(round_box(tail, [0, y, zt - 0.06 * length], [0.01, r0 * u(0.9, 1.4), 0.08 * length], 0.008))
        b.add(round_box(chain[n // 3], [0, y + r0 * 0.9, z0 - 0.4 * length], [0.008, r0 * 0.5, 0.12 * length], 0.006))
        for sgn in (1.0, -1.0):
            b.add(ellipsoid(chain[1], [sgn * r0 * flat[0], y - 0.2 * r0, z0 - 0.25 * length],
                            [r0 * 0.6, 0.012, r0 * 0.35], rot_z(sgn * 0.4)))
    else:
        hr = r0 * u(1.1, 1.5)
        b.add(ellipsoid(head, [0, y + 0.1 * hr, z0 + 0.6 * hr], [hr, hr * 0.75, hr * 1.5]))
    b.params.update(chain="body", spine_axis="z")
    return b, 0.03 * length, 0.06 * length


#################################################################################
#                                 Many limbs                                    #
#################################################################################


def _many_limbed(rng: np.random.Generator, kind: str) -> tuple[_Body, float, float]:
    u = rng.uniform
    b = _Body()
    if kind == "centipede":
        n = int(rng.integers(5, 9))
        seg = u(0.1, 0.16)
        r = seg * u(0.4, 0.6)
        y = r + u(0.08, 0.15)
        head = b.joint("head", -1, (0, y, 0.5 * n * seg), (25, 30, 10), "spine", direction=(0, 0, -1))
        b.add(ellipsoid(head, [0, y, 0.5 * n * seg + r], [r * 1.1, r * 0.8, r * 1.2]))
        chain = b.limb("body", head, [0, y, 0.5 * n * seg], (0, 0, -1), [seg] * n, [r] * (n + 1), [(10, 25, 8)],
                       "body", flat=(1.2, 0.8))
        legs = []
        for i, j in enumerate(chain):
            z = 0.5 * n * seg - (i + 0.5) * seg
            for side, sgn in (("l", 1.0), ("r", -1.0)):
                name = f"leg{i}_{side}"
                b.limb(name, j, [sgn * r, y, z], np.stack([_unit(sgn, 0.3, 0), _unit(sgn * 0.3, -1, 0)]),
                       [r * 1.4, y * 1.05], [r * 0.3, r * 0.22, r * 0.15], [(35, 30, 10), (20, 30, 5)], name)
                legs.append((name, (i * 0.17 + (0.5 if sgn < 0 else 0.0)) % 1.0))
        b.params.update(legs=legs, chain="body", stride=y, many=True)
        return b, 0.015, 0.03
    if kind == "spider":
        body_r = u(0.1, 0.16)
        y = body_r * u(1.4, 2.2)
        root = b.joint("body", -1, (0, y, 0), (15, 15, 20), "spine", direction=(0, 0, 1))
        b.add(ellipsoid(root, [0, y, 0.2 * body_r], [body_r, body_r * 0.7, body_r * 1.1]))
        b.add(ellipsoid(root, [0, y + 0.2 * body_r, -1.6 * body_r], [body_r * 1.2, body_r, body_r * 1.4]))
        b.add(ellipsoid(root, [0, y, 1.3 * body_r], [0.5 * body_r] * 3))
        n_pairs = int(rng.choice([3, 4]))
        leg_len = body_r * u(2.5, 4.0)
        legs = []
        for i in range(n_pairs):
            ang = np.radians(np.linspace(40, -50, n_pairs)[i])
            for side, sgn in (("l", 1.0), ("r", -1.0)):
                out = np.array([sgn * np.cos(ang), 0.0, np.sin(ang)])
                name = f"leg{i}_{side}"
                start = np.array([0, y, 0.2 * body_r]) + out * body_r * 0.8
                dirs = np.stack([out + [0, 0.9, 0], out + [0, -0.6, 0], out * 0.2 + [0, -1, 0]])
                b.limb(name, root, start, dirs, [leg_len * 0.38, leg_len * 0.35, leg_len * 0.35],
                       [body_r * 0.18, body_r * 0.14, body_r * 0.1, body_r * 0.06],
                       [(35, 35, 15), (40, 20, 5), (30, 15, 5)], name)
                legs.append((name, ((i % 2) * 0.5 + (0.5 if sgn < 0 else 0.0)) % 1.0))
        b.params.update(legs=legs, stride=leg_len * 0.4, many=True)
        return b, 0.02, 0.03
    # octopus
    mantle = u(0.15, 0.25)
    y = u(0.25, 0.45)
    root = b.joint("mantle", -1, (0, y, 0), (20, 20, 25), "spine")
    b.add(ellipsoid(root, [0, y + mantle * 0.8, -0.2 * mantle], [mantle, mantle * u(1.1, 1.6), mantle * 1.05],
                    rot_x(-0.3)))
    b.add(ellipsoid(root, [0, y, 0], [mantle * 0.8, mantle * 0.5, mantle * 0.8]))
    n_arms = int(rng.choice([6, 8]))
    arm_len = mantle * u(2.5, 4.0)
    n_seg = int(rng.integers(4, 7))
    arms = []
    for i in range(n_arms):
        a = 2 * np.pi * (i + 0.5) / n_arms
        out = np.array([np.sin(a), 0.0, np.cos(a)])
        name = f"arm{i}"
        dirs = np.stack([out * np.cos(0.6 + 0.25 * k) + [0, -np.sin(0.6 + 0.25 * k), 0] for k in range(n_seg)])
        b.limb(name, root, [0, y - 0.2 * mantle, 0] + out * mantle * 0.6, dirs, [arm_len / n_seg] * n_seg,
               list(np.linspace(mantle * 0.22, mantle * 0.04, n_seg + 1)), [(35, 35, 20)], name)
        arms.append(name)
    b.params.update(tentacles=arms)
    return b, 0.03, 0.05


#################################################################################
#                             Articulated objects                               #
#################################################################################


def _articulated(rng: np.random.Generator, kind: str) -> tuple[_Body, float, float]:
    u = rng.uniform
    b = _Body()
    if kind == "lamp":
        base_r = u(0.12, 0.2)
        root = b.joint("base", -1, (0, 0.02, 0), (0, 0, 0), "base")
        b.add(round_box(root, [0, 0.025, 0], [base_r, 0.025, base_r], 0.02))
        yaw = b.joint("swivel", root, (0, 0.05, 0), (0, 0, 170), "arm", direction=(0, 1, 0))
        l1, l2 = u(0.3, 0.5), u(0.25, 0.45)
        r = u(0.012, 0.025)
        b.add(ellipsoid(yaw, [0, 0.06, 0], [0.04, 0.03, 0.04]))
        arm = b.limb("arm", yaw, [0, 0.06, 0], np.stack([_unit(0, 1, -0.3), _unit(0, 0.3, 1)]), [l1, l2],
                     [r, r, r], [((-60, 45), 0, 0), ((-80, 80), 0, 0)], "arm")
        tip = np.array([0, 0.06, 0]) + _unit(0, 1, -0.3) * l1 + _unit(0, 0.3, 1) * l2
        for k, j in enumerate(arm):
            p = np.array([0, 0.06, 0]) + (_unit(0, 1, -0.3) * l1 if k else 0)
            b.add(ellipsoid(j, p, [r * 1.8] * 3))
        head = b.joint("shade", arm[-1], tip, ((-70, 70), 0, (-40, 40)), "arm", direction=_unit(0, -1, 0.5))
        b.add(capsule(head, tip, tip + _unit(0, -1, 0.6) * u(0.12, 0.2), r * 1.5, u(0.06, 0.1)))
        b.params.update(hinges=[("swivel", 2, 1.5), ("arm0", 0, 1.0), ("arm1", 0, 1.0), ("shade", 0, 1.0)])
    elif kind == "door":
        w, h, t = u(0.6, 1.0), u(1.6, 2.2), u(0.03, 0.06)
        root = b.joint("frame", -1, (0, h / 2, 0), (0, 0, 0), "frame")
        fr = u(0.03, 0.06)
        for x in (-w / 2 - fr, w / 2 + fr):
            b.add(round_box(root, [x, h / 2, 0], [fr, h / 2 + fr, fr * 1.2], fr * 0.3))
        b.add(round_box(root, [0, h + fr, 0], [w / 2 + 2 * fr, fr, fr * 1.2], fr * 0.3))
        hinge = b.joint("hinge", root, (-w / 2, h / 2, 0), (0, 0, (-100, 100)), "door", direction=(0, 1, 0))
        b.add(round_box(hinge, [0.005, h / 2, 0], [w / 2 - 0.01, h / 2 - 0.01, t], 0.01))
        b.add(ellipsoid(hinge, [w / 2 - 0.1, h / 2, t + 0.02], [0.03, 0.03, 0.03]))
        b.params.update(hinges=[("hinge", 2, 1.0)])
    elif kind == "clamp":  # scissors / pliers in the x-y plane, facing the camera, opening about z
        length = u(0.3, 0.6)
        y = 0.3
        root = b.joint("pivot", -1, (0, y, 0), (10, 10, 10), "base", direction=(1, 0, 0))
        b.add(ellipsoid(root, [0, y, 0], [0.035, 0.035, 0.045]))
        spread = u(0.1, 0.3)
        for side, sgn in (("a", 1.0), ("b", -1.0)):
            d = _unit(1.0, sgn * spread, 0.0)
            j = b.joint(f"jaw_{side}", root, (0, y, 0), (0, (-30, 30), 0), "jaw", direction=d)
            th = u(0.015, 0.03)
            rz = rot_z(np.arctan2(d[1], d[0]))
            zoff = np.array([0, 0, sgn * 0.018])
            b.add(round_box(j, np.array([0, y, 0]) + zoff + d * length * 0.5, [length * 0.5, th, 0.014], 0.01, rz))
            # the handle continues the blade past the pivot, bent away from the other one
            hd = _unit(-1.0, sgn * spread * u(0.5, 1.5), 0.0)
            b.add(round_box(j, np.array([0, y, 0]) + zoff + hd * length * 0.35, [length * 0.35, th * 1.4, 0.016],
                            0.012, rot_z(np.arctan2(hd[1], hd[0]))))
        b.params.update(hinges=[("jaw_a", 1, 1.0), ("jaw_b", 1, -1.0)])
        return b, 0.004, 0.004
    else:  # lid: a box with a hinged lid (chest, laptop)
        w, d, h = u(0.3, 0.6), u(0.25, 0.45), u(0.05, 0.3)
        root = b.joint("box", -1, (0, h / 2, 0), (0, 0, 0), "base")
        b.add(round_box(root, [0, h / 2, 0], [w / 2, h / 2, d / 2], 0.015))
        hinge = b.joint("hinge", root, (0, h + 0.01, -d / 2), ((0, 110), 0, 0), "lid", direction=(0, 0, 1))
        b.add(round_box(hinge, [0, h + 0.03, 0], [w / 2, 0.02, d / 2], 0.012))
        b.params.update(hinges=[("hinge", 0, 1.0)])
    return b, 0.006, 0.006


#################################################################################
#                              Non-rigid objects                                #
#################################################################################


def _nonrigid(rng: np.random.Generator, kind: str) -> tuple[_Body, float, float]:
    u = rng.uniform
    b = _Body()
    if kind == "flag":
        w, h = u(0.6, 1.2), u(0.4, 0.8)
        pole_h = h + u(0.5, 1.2)
        root = b.joint("pole", -1, (0, 0, 0), (0, 0, 0), "base")
        b.add(capsule(root, [0, 0, 0], [0, pole_h, 0], u(0.015, 0.03)))
        t = u(0.01, 0.02)
        n_tiles = int(rng.integers(1, 3))
        for k in range(n_tiles):  # one sheet, or two stacked strips
            hh = h / n_tiles
            b.add(round_box(root, [w / 2 + 0.02, pole_h - hh * (k + 0.5), 0], [w / 2, hh / 2 - 0.002, t], t * 0.9))
        b.params.update(deform="flag", x0=0.02, width=w, top=pole_h, height=h)
    elif kind == "jelly":
        r = u(0.2, 0.4)
        root = b.joint("blob", -1, (0, 0, 0), (0, 0, 0), "base")
        if rng.random() < 0.5:
            b.add(round_box(root, [0, r, 0], [r, r * u(0.7, 1.2), r], r * u(0.3, 0.7)))
        else:
            b.add(ellipsoid(root, [0, r, 0], [r, r * u(0.8, 1.3), r * u(0.8, 1.1)]))
        for _ in range(int(rng.integers(0, 4))):  # bumps
            d = _unit(*rng.normal(size=3))
            d[1] = abs(d[1])
            b.add(ellipsoid(root, [0, r, 0] + d * r * 0.8, [r * u(0.2, 0.4)] * 3))
        b.params.update(deform="jelly", height=2 * r)
    else:  # plant
        h = u(0.5, 1.2)
        root = b.joint("root", -1, (0, 0, 0), (0, 0, 0), "base")
        r = h * u(0.015, 0.03)
        b.add(capsule(root, [0, 0, 0], [0, h, 0], r * 1.5, r))
        b.add(ellipsoid(root, [0, 0.02, 0], [r * 5, 0.03, r * 5]))
        n_leaves = int(rng.integers(2, 7))
        for k in range(n_leaves):
            yk = h * (0.3 + 0.65 * k / max(n_leaves - 1, 1))
            a = rng.uniform(0, 2 * np.pi)
            d = np.array([np.sin(a), 0.35, np.cos(a)])
            ll = h * u(0.15, 0.3)
            c = np.array([0, yk, 0]) + _unit(*d) * ll * 0.55
            b.add(ellipsoid(root, c, [ll * 0.22, 0.012, ll * 0.55], rot_y(a) @ rot_x(-0.35)))
        if rng.random() < 0.5:
            b.add(ellipsoid(root, [0, h + 0.04, 0], [h * 0.08] * 3))
        b.params.update(deform="plant", height=h + 0.05)
    return b, 0.01, 0.01


_BUILDERS = {
    "biped": _biped, "quadruped": _quadruped, "flyer": _flyer, "long_body": _long_body,
    "many_limbed": _many_limbed, "articulated": _articulated, "nonrigid": _nonrigid,
}


def build_subject(
    family: str, rng: np.random.Generator, kind: str | None = None, target_vertices: int | None = None,
    max_vertices: int = 8000, min_vertices: int = 500,
) -> Subject:
    """A random subject of ``family`` (and ``kind``, random by default), with about ``target_vertices``.

    The target is log-uniform in [600, 6000] unless given; the mesh lands in [min_vertices, max_vertices].
    """
    if family not in _BUILDERS:
        raise ValueError(f"unknown family {family!r}; choose from {FAMILIES}")
    kind = kind or str(rng.choice(KINDS[family]))
    body, blend, tau = _BUILDERS[family](rng, kind)
    if target_vertices is None:
        target_vertices = int(np.exp(rng.uniform(np.log(600), np.log(6000))))
    v, f = mesh_primitives(body.prims, blend, target_vertices, max_vertices=max_vertices, min_vertices=min_vertices)
    sk = body.sk.build()
    jidx, w = skin_weights(body.prims, v, sk.n_joints, tau)
    drop = float(v[:, 1].min())
    if drop < 0:  # long legs or tentacles reach below the ground: stand the subject on y = 0
        v = v - [0.0, drop, 0.0]
        sk.rest = sk.rest - [0.0, drop, 0.0]
    params = dict(body.params)
    params.setdefault("extent", float(np.ptp(v, axis=0).max()))
    return Subject(family=family, kind=kind, vertices=v, faces=f, skeleton=sk, joint_idx=jidx, weights=w,
                   params=params)
