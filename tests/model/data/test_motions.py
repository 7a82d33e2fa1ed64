"""Rig maths and motions: FK/LBS identities, every family's motions finite and within limits."""

from __future__ import annotations

import numpy as np
import pytest

from model.data.motions import animate, motion_names, sample_motion
from model.data.rig import SkeletonBuilder, axis_angle_matrix, forward_kinematics, linear_blend_skinning, rot_y
from model.data.subjects import FAMILIES, build_subject


def _arm():
    b = SkeletonBuilder()
    r = b.add("root", -1, (0, 0, 0), (0, 0, 0))
    s = b.add("shoulder", r, (1, 0, 0), (90, 90, 90))
    b.add("elbow", s, (2, 0, 0), ((0, 140), 10, 10), direction=(1, 0, 0))
    return b.build()


def test_identity_pose_gives_rest_and_a_hinge_moves_the_child():
    sk = _arm()
    verts = np.array([[0.5, 0, 0], [1.5, 0, 0], [3.0, 0, 0]])
    jidx = np.array([[0, 1], [1, 2], [2, 0]])
    w = np.array([[1.0, 0.0], [0.5, 0.5], [1.0, 0.0]])
    zero = np.zeros((1, 3, 3))
    G = forward_kinematics(sk, sk.local_rotations(zero))
    np.testing.assert_allclose(linear_blend_skinning(verts, jidx, w, G)[0], verts, atol=1e-12)
    ang = np.zeros((1, 3, 3))
    ang[0, 2, 0] = np.pi / 2  # elbow flex: the forearm turns toward the front (+Z)
    out = linear_blend_skinning(verts, jidx, w, forward_kinematics(sk, sk.local_rotations(ang)))[0]
    np.testing.assert_allclose(out[2], [2.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(out[0], verts[0], atol=1e-12)
    # the root rotation turns everything about the root
    G = forward_kinematics(sk, sk.local_rotations(zero), root_rot=rot_y(np.array([np.pi / 2])))
    np.testing.assert_allclose(linear_blend_skinning(verts, jidx, w, G)[0][2], [0, 0, -3.0], atol=1e-12)


def test_axis_angle_is_a_rotation():
    R = axis_angle_matrix(np.random.default_rng(0).normal(size=(50, 3)))
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


@pytest.mark.parametrize("family", FAMILIES)
def test_every_motion_of_every_family_is_finite_and_moves(family):
    rng = np.random.default_rng(11)
    s = build_subject(family, rng, target_vertices=700)
    t = np.arange(32) / 30.0
    for name in motion_names(family):
        m = sample_motion(s, rng, name)
        seq = animate(s, m, t)
        assert seq.shape == (32, s.n_vertices, 3)
        assert np.isfinite(seq).all()
        assert np.abs(seq - seq[:1]).max() > 1e-4 * s.extent, f"{family}/{m.name} does not move"
        if m.deform is None:  # angles are clipped to the limits
            ang = s.skeleton.clamp(m.angles(t))
            assert (ang >= s.skeleton.limits[..., 0] - 1e-12).all() and (ang <= s.skeleton.limits[..., 1] + 1e-12).all()
