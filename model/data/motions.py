"""Motions for procedural subjects: gaits, flapping, undulation, dances, random and idle joint motion,
hinge cycles, root translation and turning, mixtures, and analytic deformations for non-rigid objects.

A :class:`Motion` is a set of functions of time (seconds): joint angles ``(T, J, 3)`` in the anatomical
convention of :mod:`model.data.rig` (clipped to the joint limits by :func:`animate`), a root rotation
and translation, and for non-rigid objects a deformation of the rest vertices. Motions are sampled
once per clip (:func:`sample_motion`) and can be evaluated at any times, so one motion gives a long
clip, its windows and single condition frames alike.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from model.data.rig import axis_angle_matrix, forward_kinematics, linear_blend_skinning, rot_x, rot_y, rot_z
from model.data.subjects import Subject

__all__ = ["Motion", "animate", "motion_names", "sample_motion"]

Angles = Callable[[np.ndarray], np.ndarray]
Root = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
Deform = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass
class Motion:
    """A motion of one subject, evaluated at times ``t`` (T,) in seconds."""

    name: str
    angles: Angles  # t -> (T, J, 3) (flex, abduct, twist) radians
    root: Root  # t -> (rotation (T, 3, 3), translation (T, 3))
    deform: Deform | None = None  # (rest (N, 3), t) -> (T, N, 3) in the rest frame, before the root motion


def animate(subject: Subject, motion: Motion, t: np.ndarray) -> np.ndarray:
    """Vertices (T, N, 3) of ``subject`` following ``motion`` at times ``t``."""
    t = np.asarray(t, dtype=np.float64)
    sk = subject.skeleton
    rot, trans = motion.root(t)
    if motion.deform is not None:
        v = motion.deform(subject.vertices, t)  # (T, N, 3)
        c = sk.rest[0]
        return np.einsum("tab,tnb->tna", rot, v - c) + c + trans[:, None, :]
    ang = sk.clamp(motion.angles(t))
    G = forward_kinematics(sk, sk.local_rotations(ang), rot, trans)
    return linear_blend_skinning(subject.vertices, subject.joint_idx, subject.weights, G)


#################################################################################
#                                  Helpers                                      #
#################################################################################


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, ...], f_lo: float, f_hi: float, n: int = 3):
    """A function t -> (T, *shape) of sums of ``n`` random sinusoids, roughly in [-1, 1]."""
    f = rng.uniform(f_lo, f_hi, size=(n, *shape))
    ph = rng.uniform(0, 2 * np.pi, size=(n, *shape))
    a = rng.uniform(0.3, 1.0, size=(n, *shape))
    a /= a.sum(axis=0, keepdims=True)

    def fn(t: np.ndarray) -> np.ndarray:
        tt = t.reshape(-1, *([1] * (len(shape) + 1)))
        return (a * np.sin(2 * np.pi * f * tt + ph)).sum(axis=1)

    return fn


def _phase(rng: np.random.Generator, f0: float, vary: float):
    """Gait phase φ(t) = 2π ∫ f: constant, a smooth speed-up / slow-down ramp, or a slow oscillation."""
    mode = rng.choice(["constant", "ramp", "wave"], p=[0.4, 0.3, 0.3])
    f1 = f0 * (1.0 + rng.uniform(-vary, vary))
    period = rng.uniform(1.5, 4.0)
    c = rng.uniform(0, 2 * np.pi)
    ramp_t = rng.uniform(0.3, 2.0)
    phi0 = rng.uniform(0, 2 * np.pi)

    def phi(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if mode == "constant":
            return phi0 + 2 * np.pi * f0 * t, np.full_like(t, f0)
        if mode == "ramp":  # f goes from f0 to f1 smoothly over ramp_t seconds around t = ramp_t
            s = np.clip(t / (2 * ramp_t), 0, 1)
            w = s * s * (3 - 2 * s)
            f = f0 + (f1 - f0) * w
            # integral of f, piecewise: closed form of the smoothstep integral
            integ = f0 * t + (f1 - f0) * np.where(
                t < 2 * ramp_t, 2 * ramp_t * (s**3 - 0.5 * s**4), t - ramp_t)
            return phi0 + 2 * np.pi * integ, f
        amp = 0.5 * abs(f1 - f0) + 0.05 * f0
        f = f0 + amp * np.sin(2 * np.pi * t / period + c)
        integ = f0 * t - amp * period / (2 * np.pi) * (np.cos(2 * np.pi * t / period + c) - np.cos(c))
        return phi0 + 2 * np.pi * integ, f

    return phi


def _root_motion(rng: np.random.Generator, speed: Callable[[np.ndarray], np.ndarray] | None,
                 bob: Callable[[np.ndarray], np.ndarray] | None = None, turn: float = 0.5,
                 tilt: float = 0.05, lift: float = 0.0) -> Root:
    """Yaw that drifts (turns up to ``turn`` rad/s), small pitch/roll sway, forward travel along the heading."""
    yaw0 = rng.uniform(-0.3, 0.3)
    rate = rng.uniform(-turn, turn) if rng.random() < 0.6 else 0.0
    wob = _smooth_noise(rng, (3,), 0.1, 0.6)
    climb = rng.uniform(-lift, lift)

    def root(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w = wob(t)
        yaw = yaw0 + rate * t + 0.15 * w[:, 0]
        rot = rot_y(yaw) @ rot_x(tilt * w[:, 1]) @ rot_z(tilt * w[:, 2])
        trans = np.zeros((t.shape[0], 3))
        if speed is not None:
            v = speed(t)
            dt = np.diff(t, prepend=t[0])
            # travel along the heading (+Z turned by the yaw), integrated with the trapezoid rule
            step = v * dt
            trans[:, 0] = np.cumsum(step * np.sin(yaw))
            trans[:, 2] = np.cumsum(step * np.cos(yaw))
            trans -= trans[:1]
        if bob is not None:
            trans[:, 1] += bob(t)
        trans[:, 1] += climb * t
        return rot, trans

    return root


def _zeros(J: int) -> Angles:
    return lambda t: np.zeros((t.shape[0], J, 3))


def _range_sign(subject: Subject, j: int, k: int = 0) -> float:
    """+1 when joint j's angle k has more room on the positive side, else -1."""
    lo, hi = subject.skeleton.limits[j, k]
    return 1.0 if hi + lo >= 0 else -1.0


def _chain(subject: Subject, name: str) -> list[int]:
    return list(subject.params.get("chains", {}).get(name, []))


def _legs(subject: Subject, gait: str, rng: np.random.Generator) -> list[tuple[str, float]]:
    """(chain name, phase offset in cycles) per leg for a gait."""
    p = subject.params
    if "quad_legs" in p:
        offsets = {
            "walk": {"leg_hl": 0.0, "leg_fl": 0.25, "leg_hr": 0.5, "leg_fr": 0.75},
            "trot": {"leg_fl": 0.0, "leg_hr": 0.0, "leg_fr": 0.5, "leg_hl": 0.5},
            "gallop": {"leg_hl": 0.0, "leg_hr": 0.1, "leg_fl": 0.45, "leg_fr": 0.55},
            "bound": {"leg_hl": 0.0, "leg_hr": 0.0, "leg_fl": 0.5, "leg_fr": 0.5},
        }[gait]
        return [(n, offsets[n]) for n in p["quad_legs"]]
    return list(p.get("legs", []))


#################################################################################
#                                  Motions                                      #
#################################################################################


def _gait(subject: Subject, rng: np.random.Generator, gait: str) -> Motion:
    """Cyclic legged locomotion with speed changes: hips swing, knees fold in the swing phase."""
    sk = subject.skeleton
    J = sk.n_joints
    p = subject.params
    fast = gait in ("run", "gallop", "bound")
    size = max(float(p.get("stride", 0.5)), 0.05)
    f0 = rng.uniform(1.8, 3.0) if fast else rng.uniform(0.8, 1.6)
    f0 *= float(np.clip(0.8 / size, 0.6, 2.0)) ** 0.5  # small legs step faster
    phi = _phase(rng, f0, 0.35)
    legs = _legs(subject, gait, rng)
    amp_hip = np.radians(rng.uniform(35, 55) if fast else rng.uniform(18, 35))
    amp_knee = np.radians(rng.uniform(60, 100) if fast else rng.uniform(30, 60))
    upper = _smooth_noise(rng, (J, 3), 0.2, 0.8)
    extra = rng.uniform(0.0, 0.25)
    arms = p.get("arms", [])
    arm_down = float(p.get("arm_down", 80.0))
    lean = np.radians(rng.uniform(5, 15) if fast else rng.uniform(0, 5))
    spine = sk.groups.get("spine", [])
    tail = _chain(subject, "tail")

    def angles(t: np.ndarray) -> np.ndarray:
        ph, f = phi(t)
        out = np.zeros((t.shape[0], J, 3))
        for name, off in legs:
            ch = _chain(subject, name)
            if not ch:
                continue
            q = ph + 2 * np.pi * off
            out[:, ch[0], 0] += amp_hip * np.sin(q)  # positive flex swings a leg forward
            swing = (0.5 + 0.5 * np.cos(q - 0.4)) ** 2  # knee folds while the leg swings forward
            for k, j in enumerate(ch[1:3]):
                out[:, j, 0] += amp_knee * (1.0 if k == 0 else 0.4) * swing * _range_sign(subject, j)
            if "many" in p:  # spider / centipede legs lift by abduction
                out[:, ch[0], 1] += 0.5 * amp_hip * np.maximum(np.cos(q), 0)
        for i, name in enumerate(arms):
            ch = _chain(subject, name)
            leg_off = legs[i][1] if i < len(legs) else 0.5 * i
            q = ph + 2 * np.pi * leg_off
            out[:, ch[0], 1] += -np.radians(max(80.0 - arm_down, 0.0))  # bring T/A-pose arms down
            out[:, ch[0], 0] += -0.8 * amp_hip * np.sin(q)
            out[:, ch[1], 0] += np.radians(20) + 0.3 * amp_hip * (1 - np.sin(q))
        for j in spine[1:]:
            out[:, j, 0] += lean / max(len(spine) - 1, 1)
            out[:, j, 2] += 0.15 * amp_hip * np.sin(ph)
        for k, j in enumerate(tail):
            out[:, j, 1] += np.radians(10) * np.sin(ph - 0.6 * k)
        out += extra * upper(t) * np.ptp(sk.limits, axis=-1)[None] * 0.5
        return out

    # 0: on the spot (most game clips); else a share of the natural speed, kept small so the subject
    # stays large in a frame fitted to the whole clip
    travel = float(rng.choice([0.0, rng.uniform(0.1, 0.45)], p=[0.5, 0.5]))

    def speed(t: np.ndarray) -> np.ndarray:
        _, f = phi(t)
        return travel * f * size * (1.6 if fast else 0.9)

    def bob(t: np.ndarray) -> np.ndarray:
        ph, _ = phi(t)
        return (0.06 if fast else 0.025) * size * np.abs(np.sin(ph))

    return Motion(f"gait:{gait}", angles, _root_motion(rng, speed, bob, turn=0.6))


def _flap(subject: Subject, rng: np.random.Generator) -> Motion:
    """Flapping wings with a lag along each wing, bursts and glides, body bob; legs tucked."""
    sk = subject.skeleton
    J = sk.n_joints
    f0 = rng.uniform(1.5, 5.0)
    phi = _phase(rng, f0, 0.3)
    amp = np.radians(rng.uniform(35, 70))
    bias = np.radians(rng.uniform(-10, 20))
    lag = rng.uniform(0.2, 0.8)
    glide = rng.random() < 0.35
    env_f = rng.uniform(0.2, 0.6)
    env_c = rng.uniform(0, 2 * np.pi)
    wings = subject.params.get("wings", [])
    noise = _smooth_noise(rng, (J, 3), 0.2, 1.0)

    def envelope(t: np.ndarray) -> np.ndarray:
        return 0.55 + 0.45 * np.sin(2 * np.pi * env_f * t + env_c) if glide else np.ones_like(t)

    def angles(t: np.ndarray) -> np.ndarray:
        ph, _ = phi(t)
        e = envelope(t)
        out = np.zeros((t.shape[0], J, 3))
        for w in wings:
            for k, j in enumerate(_chain(subject, w)):
                out[:, j, 1] += (bias if k == 0 else 0.0) + e * amp * (0.6 ** k) * np.sin(ph - lag * k)
                out[:, j, 0] += e * 0.25 * amp * (0.7 ** k) * np.cos(ph - lag * k)
        for side in ("leg_l", "leg_r"):
            ch = _chain(subject, side)
            if ch:
                out[:, ch[0], 0] -= np.radians(40)
                out[:, ch[1], 0] += np.radians(60)
        for j in _chain(subject, "tail"):
            out[:, j, 0] += np.radians(8) * np.sin(ph + 1.0)
        out += 0.1 * noise(t) * np.ptp(sk.limits, axis=-1)[None] * 0.5
        return out

    ext = float(subject.params.get("extent", 1.0))

    def bob(t: np.ndarray) -> np.ndarray:
        ph, _ = phi(t)
        return -0.04 * ext * envelope(t) * np.sin(ph)

    travel = rng.uniform(0.0, 0.5) * ext
    return Motion("flap", angles, _root_motion(rng, lambda t: np.full_like(t, travel), bob, turn=0.5, tilt=0.1,
                                               lift=0.2 * ext))


def _undulate(subject: Subject, rng: np.random.Generator) -> Motion:
    """A travelling bending wave along the body chain (snakes, fish) or curling waves along tentacles."""
    sk = subject.skeleton
    J = sk.n_joints
    tentacles = subject.params.get("tentacles")
    chains = tentacles if tentacles else [subject.params.get("chain", "body")]
    f0 = rng.uniform(0.5, 2.0)
    phi = _phase(rng, f0, 0.3)
    amp = np.radians(rng.uniform(10, 30))
    waves = rng.uniform(0.6, 1.6)  # waves along the chain
    axis = 0 if tentacles else 1  # tentacles curl (flex), bodies bend sideways (abduct)
    grow = rng.uniform(0.0, 1.0)
    vert = np.radians(rng.uniform(0, 8))
    noise = _smooth_noise(rng, (J, 3), 0.2, 0.8)
    rng_off = rng.uniform(0, 1, size=max(len(chains), 1))

    def angles(t: np.ndarray) -> np.ndarray:
        ph, _ = phi(t)
        out = np.zeros((t.shape[0], J, 3))
        for ci, name in enumerate(chains):
            ch = _chain(subject, name)
            n = max(len(ch), 1)
            off = 2 * np.pi * ci / max(len(chains), 1) * rng_off[ci]
            for k, j in enumerate(ch):
                a = amp * (1.0 + grow * k / n)
                out[:, j, axis] += a * np.sin(ph - 2 * np.pi * waves * k / n + off)
                out[:, j, 1 - axis] += vert * np.sin(0.5 * ph - 2 * np.pi * k / n)
        out += 0.1 * noise(t) * np.ptp(sk.limits, axis=-1)[None] * 0.5
        return out

    ext = float(subject.params.get("extent", 1.0))
    travel = rng.uniform(0.0, 0.4) * ext
    return Motion("undulate", angles, _root_motion(rng, lambda t: np.full_like(t, travel), turn=0.4,
                                                   lift=0.1 * ext if tentacles else 0.0))


def _random(subject: Subject, rng: np.random.Generator, scale: tuple[float, float] = (0.2, 0.7),
            freq: tuple[float, float] = (0.15, 1.2), name: str = "random") -> Motion:
    """Smooth random joint rotations within the limits (a share of each joint's range)."""
    sk = subject.skeleton
    J = sk.n_joints
    noise = _smooth_noise(rng, (J, 3), *freq)
    amp = rng.uniform(*scale, size=(J, 3)) * (rng.random((J, 3)) < 0.8)
    centre = sk.limits.mean(axis=-1)
    half = 0.5 * np.ptp(sk.limits, axis=-1)
    ext = float(subject.params.get("extent", 1.0))
    travel = float(rng.choice([0.0, rng.uniform(0.05, 0.4)])) * ext

    def angles(t: np.ndarray) -> np.ndarray:
        return centre * 0.5 + amp * half * noise(t)

    return Motion(name, angles, _root_motion(rng, lambda t: np.full_like(t, travel), turn=0.3))


def _dance(subject: Subject, rng: np.random.Generator) -> Motion:
    """Rhythmic motion: every joint moves on harmonics of one beat, big arm and hip moves, a bounce."""
    sk = subject.skeleton
    J = sk.n_joints
    beat = rng.uniform(0.8, 2.2)
    harm = rng.integers(1, 3, size=(2, J, 3)).astype(float) * rng.choice([0.5, 1.0], size=(2, J, 3))
    ph = rng.uniform(0, 2 * np.pi, size=(2, J, 3))
    amp = rng.uniform(0.1, 0.6, size=(J, 3))
    half = 0.5 * np.ptp(sk.limits, axis=-1)
    centre = sk.limits.mean(axis=-1)
    arms = [j for a in subject.params.get("arms", []) for j in _chain(subject, a)]
    amp[arms] *= 1.6
    arm_down = float(subject.params.get("arm_down", 80.0))
    ext = float(subject.params.get("extent", 1.0))

    def angles(t: np.ndarray) -> np.ndarray:
        w = 2 * np.pi * beat * t[:, None, None]
        s = 0.6 * np.sin(harm[0] * w + ph[0]) + 0.4 * np.sin(harm[1] * w + ph[1])
        out = centre * 0.3 + amp * half * s
        for a in subject.params.get("arms", []):
            ch = _chain(subject, a)
            out[:, ch[0], 1] -= np.radians(max(60.0 - arm_down, 0.0))
        return out

    def bob(t: np.ndarray) -> np.ndarray:
        return 0.02 * ext * np.abs(np.sin(2 * np.pi * beat * t))

    return Motion("dance", angles, _root_motion(rng, None, bob, turn=0.8))


def _hinge(subject: Subject, rng: np.random.Generator) -> Motion:
    """Articulated objects: each hinge eases between random angles in its range (open, close, hold)."""
    sk = subject.skeleton
    J = sk.n_joints
    hinges = subject.params.get("hinges", [])
    n_keys = 12
    dur = rng.uniform(0.4, 1.4, size=n_keys)
    key_t = np.concatenate([[0.0], np.cumsum(dur)]) - rng.uniform(0, 1.0)
    vals = {}
    for name, axis, _sgn in hinges:
        j = sk.index(name)
        lo, hi = sk.limits[j, axis]
        v = rng.uniform(lo, hi, size=n_keys + 1)
        if rng.random() < 0.5:  # open / close between the ends
            v[::2] = lo + 0.1 * (hi - lo)
            v[1::2] = lo + rng.uniform(0.6, 1.0) * (hi - lo)
        vals[(j, axis)] = v
    ext = float(subject.params.get("extent", 1.0))
    hop = rng.random() < 0.3

    def angles(t: np.ndarray) -> np.ndarray:
        out = np.zeros((t.shape[0], J, 3))
        k = np.clip(np.searchsorted(key_t, t, side="right") - 1, 0, n_keys - 1)
        s = np.clip((t - key_t[k]) / (key_t[k + 1] - key_t[k]), 0, 1)
        s = s * s * (3 - 2 * s)
        for (j, axis), v in vals.items():
            out[:, j, axis] = v[k] + (v[k + 1] - v[k]) * s
        return out

    def bob(t: np.ndarray) -> np.ndarray:
        return 0.08 * ext * np.abs(np.sin(2 * np.pi * 0.9 * t)) if hop else np.zeros_like(t)

    travel = rng.uniform(0.0, 0.3) * ext if hop else 0.0
    return Motion("hinge", angles, _root_motion(rng, lambda t: np.full_like(t, travel), bob, turn=0.3, tilt=0.02))


def _deform(subject: Subject, rng: np.random.Generator) -> Motion:
    """Analytic deformations: a flag waving, a jelly squashing and stretching, a plant bending in wind."""
    p = subject.params
    kind = p["deform"]
    J = subject.skeleton.n_joints
    if kind == "flag":
        amp = rng.uniform(0.05, 0.2) * p["width"]
        k = 2 * np.pi / (p["width"] * rng.uniform(0.6, 1.5))
        w = 2 * np.pi * rng.uniform(0.8, 2.5)
        gust = _smooth_noise(rng, (1,), 0.2, 0.6)
        sag = rng.uniform(0.0, 0.15) * p["height"]
        x0 = p["x0"]

        def deform(v: np.ndarray, t: np.ndarray) -> np.ndarray:
            x = np.clip((v[:, 0] - x0) / p["width"], 0.0, None)  # 0 at the pole, 1 at the free edge
            g = 1.0 + 0.4 * gust(t)[:, 0:1]
            ph = k * (v[None, :, 0] - x0) - w * t[:, None] + 0.6 * v[None, :, 1]
            out = np.repeat(v[None], t.shape[0], axis=0)
            out[..., 2] += g * amp * x**1.3 * np.sin(ph)
            out[..., 0] -= 0.3 * amp * x**1.3 * (1 - np.cos(ph)) * 0.5
            out[..., 1] -= sag * x**2 * (1.0 - 0.5 * g)
            return out

    elif kind == "jelly":
        f = rng.uniform(0.8, 2.5)
        amp = rng.uniform(0.1, 0.35)
        wob = rng.uniform(0.0, 0.25)
        h = p["height"]
        c = rng.uniform(0, 2 * np.pi)

        def deform(v: np.ndarray, t: np.ndarray) -> np.ndarray:
            s = 1.0 + amp * np.sin(2 * np.pi * f * t + c)[:, None]  # vertical stretch
            lat = 1.0 / np.sqrt(s)  # volume preserving
            y = v[None, :, 1]
            out = np.empty((t.shape[0], v.shape[0], 3))
            out[..., 1] = y * s
            shear = wob * np.sin(2 * np.pi * f * 0.5 * t + 1.3)[:, None] * (y / h) ** 2 * h
            out[..., 0] = v[None, :, 0] * lat + shear
            out[..., 2] = v[None, :, 2] * lat + 0.5 * shear
            return out

    else:  # plant
        h = p["height"]
        sway = _smooth_noise(rng, (2,), 0.2, 1.2)
        amp = np.radians(rng.uniform(10, 45))
        flutter = rng.uniform(0.0, 0.03) * h
        fw = 2 * np.pi * rng.uniform(2, 5)

        def deform(v: np.ndarray, t: np.ndarray) -> np.ndarray:
            s = np.clip(v[:, 1] / h, 0.0, None)  # 0 at the root, 1 at the top
            a = amp * sway(t)  # (T, 2): bend about z (sideways) and x (forward)
            theta = a[:, None, :] * s[None, :, None] ** 1.5
            # bending: rotate each vertex about the root by an angle growing with height
            rv = np.stack([theta[..., 1], np.zeros_like(theta[..., 0]), -theta[..., 0]], axis=-1)
            R = axis_angle_matrix(rv)  # (T, N, 3, 3)
            out = np.einsum("tnab,nb->tna", R, v)
            out[..., 0] += flutter * s * np.sin(fw * t[:, None] + 7.0 * v[None, :, 1])
            return out

    return Motion(f"deform:{kind}", _zeros(J), _root_motion(rng, None, turn=0.2, tilt=0.03), deform)


def _mixture(subject: Subject, rng: np.random.Generator, primary: Motion) -> Motion:
    """The primary motion plus a random secondary on some joints, or a cross-fade to another motion."""
    J = subject.skeleton.n_joints
    if rng.random() < 0.5:
        sec = _random(subject, rng, scale=(0.1, 0.5), name="random")
        mask = (rng.random(J) < 0.5)[None, :, None].astype(float)

        def angles(t: np.ndarray) -> np.ndarray:
            return primary.angles(t) + mask * sec.angles(t)

        return Motion(f"mix:{primary.name}+random", angles, primary.root, primary.deform)
    other = _primary(subject, rng, exclude=primary.name)
    t_mid = rng.uniform(0.5, 2.5)
    width = rng.uniform(0.3, 1.0)

    def w(t: np.ndarray) -> np.ndarray:
        s = np.clip((t - t_mid) / width + 0.5, 0, 1)
        return s * s * (3 - 2 * s)

    def angles(t: np.ndarray) -> np.ndarray:
        a = w(t)[:, None, None]
        return (1 - a) * primary.angles(t) + a * other.angles(t)

    def root(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r1, t1 = primary.root(t)
        r2, t2 = other.root(t)
        a = w(t)
        # keep the heading continuous: the second motion's root follows the first one's
        return r1, (1 - a)[:, None] * t1 + a[:, None] * (t2 - t2[:1] + t1[:1])

    return Motion(f"crossfade:{primary.name}>{other.name}", angles, root)


#################################################################################
#                                 Sampling                                      #
#################################################################################

#: (motion, probability) per family; "mix" wraps another sampled motion.
_TABLE: dict[str, list[tuple[str, float]]] = {
    "biped": [("walk", 0.25), ("run", 0.12), ("dance", 0.2), ("random", 0.13), ("idle", 0.08), ("mix", 0.22)],
    "quadruped": [("walk", 0.2), ("trot", 0.18), ("gallop", 0.17), ("random", 0.1), ("idle", 0.08),
                  ("mix", 0.27)],
    "flyer": [("flap", 0.55), ("walk", 0.08), ("random", 0.12), ("mix", 0.25)],
    "long_body": [("undulate", 0.7), ("random", 0.12), ("mix", 0.18)],
    "many_limbed": [("walk", 0.45), ("undulate", 0.1), ("random", 0.2), ("mix", 0.25)],
    "articulated": [("hinge", 0.85), ("random", 0.15)],
    "nonrigid": [("deform", 1.0)],
}


def motion_names(family: str) -> list[str]:
    return [m for m, _ in _TABLE[family]]


def _make(subject: Subject, rng: np.random.Generator, name: str) -> Motion:
    if name in ("walk", "run", "trot", "gallop"):
        if subject.family == "many_limbed" and not subject.params.get("legs"):
            return _undulate(subject, rng)
        if "quad_legs" not in subject.params and name in ("trot", "gallop"):
            name = "run"
        if "quad_legs" in subject.params and name == "run":
            name = "gallop"
        return _gait(subject, rng, name)
    if name == "flap":
        return _flap(subject, rng)
    if name == "undulate":
        return _undulate(subject, rng)
    if name == "dance":
        return _dance(subject, rng)
    if name == "idle":
        return _random(subject, rng, scale=(0.03, 0.15), freq=(0.1, 0.5), name="idle")
    if name == "hinge":
        return _hinge(subject, rng)
    if name == "deform":
        return _deform(subject, rng)
    return _random(subject, rng)


def _primary(subject: Subject, rng: np.random.Generator, exclude: str | None = None) -> Motion:
    table = [(m, p) for m, p in _TABLE[subject.family] if m != "mix" and (exclude is None or m not in exclude)]
    if not table:
        table = [(m, p) for m, p in _TABLE[subject.family] if m != "mix"]
    names, probs = zip(*table, strict=True)
    probs = np.asarray(probs) / np.sum(probs)
    return _make(subject, rng, str(rng.choice(names, p=probs)))


def sample_motion(subject: Subject, rng: np.random.Generator, name: str | None = None) -> Motion:
    """A random motion for ``subject`` from its family's table (or the named one)."""
    if name is None:
        names, probs = zip(*_TABLE[subject.family], strict=True)
        name = str(rng.choice(names, p=np.asarray(probs) / np.sum(probs)))
    if name == "mix":
        return _mixture(subject, rng, _primary(subject, rng))
    return _make(subject, rng, name)
