"""Procedural subjects: every family and kind meshes cleanly and skins smoothly."""

from __future__ import annotations

import numpy as np
import pytest

from model.data.subjects import FAMILIES, KINDS, build_subject

CASES = [(f, k) for f in FAMILIES for k in KINDS[f]]


def _edge_checks(faces: np.ndarray) -> tuple[bool, bool]:
    """(every directed edge appears once, every undirected edge is shared by exactly two faces)."""
    d = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    directed_unique = np.unique(d, axis=0).shape[0] == d.shape[0]
    _, counts = np.unique(np.sort(d, axis=1), axis=0, return_counts=True)
    return bool(directed_unique), bool((counts == 2).all())


@pytest.mark.parametrize(("family", "kind"), CASES)
def test_every_kind_meshes_watertight_outward_and_skinned(family, kind):
    for seed in (0, 1):
        s = build_subject(family, np.random.default_rng(seed), kind=kind)
        v, f = s.vertices, s.faces
        assert np.isfinite(v).all()
        assert 500 <= s.n_vertices <= 8000
        assert f.shape[0] / s.n_vertices < 2.5
        tri = v[f]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        degenerate = area <= 1e-8 * s.extent**2
        assert degenerate.mean() < 0.01, f"{degenerate.mean():.4f} degenerate faces"
        consistent, closed = _edge_checks(f)
        assert consistent and closed  # one orientation for the whole surface, no holes
        volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
        assert volume > 0  # outward
        np.testing.assert_allclose(s.weights.sum(axis=1), 1.0, atol=1e-9)
        assert s.joint_idx.max() < s.skeleton.n_joints
        assert (s.skeleton.parents[1:] < np.arange(1, s.skeleton.n_joints)).all()
        assert v[:, 1].min() > -0.05 * s.extent  # stands on (or above) the ground


def test_subjects_face_plus_z_with_y_up():
    s = build_subject("quadruped", np.random.default_rng(3), kind="horse")
    head = s.skeleton.rest[s.skeleton.index("head")]
    assert head[2] > 0.2 * s.extent  # the head is on the +Z side
    b = build_subject("biped", np.random.default_rng(3), kind="humanoid")
    assert b.skeleton.rest[b.skeleton.index("head")][1] > 0.8 * b.height  # the head is up


def test_same_seed_same_subject():
    a = build_subject("flyer", np.random.default_rng(7))
    b = build_subject("flyer", np.random.default_rng(7))
    assert a.kind == b.kind
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
