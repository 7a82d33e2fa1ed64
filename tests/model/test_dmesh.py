"""Tests of model/dmesh.py: welding, official merge, normalisation, decomposition, hop weights, padding."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from model import dmesh
from model.weld import weld_radius

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "official"


@pytest.fixture(scope="module")
def vae_io() -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    path = FIXTURES / "vae_io.safetensors"
    if not path.exists():
        pytest.skip(f"official fixtures missing: {path}")
    return load_file(str(path))


def _grid_faces(rows: int, cols: int) -> np.ndarray:
    idx = np.arange(rows * cols).reshape(rows, cols)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    return np.concatenate([np.stack([a, b, d], -1), np.stack([a, d, c], -1)]).reshape(-1, 3)


finite = st.floats(-1e3, 1e3, allow_nan=False, width=64)


#################################################################################
#                      Official merge, adjacency and hops                       #
#################################################################################


def test_merge_matches_official(vae_io):
    verts = [vae_io["in.merge_part0_vertices"].numpy(), vae_io["in.merge_part1_vertices"].numpy()]
    faces = [vae_io["in.merge_part0_faces"].numpy(), vae_io["in.merge_part1_faces"].numpy()]
    v, f, maps = dmesh.merge_identical_vertices_official(verts, faces)
    assert v.dtype == np.float64 and np.array_equal(v, vae_io["in.merge_vertices"].numpy())
    assert np.array_equal(f, vae_io["in.merge_faces"].numpy())
    assert np.array_equal(maps[0], vae_io["in.merge_indices_0"].numpy())
    assert np.array_equal(maps[1], vae_io["in.merge_indices_1"].numpy())


def test_adjacency_matches_official(vae_io):
    adj = dmesh.adjacency_dense(vae_io["in.faces"], 220, vae_io["in.valid_length"])
    assert adj.dtype == torch.bool
    assert torch.equal(adj, vae_io["in.adj"])


def test_hop_matrices_match_official(vae_io):
    adj = vae_io["in.adj"]
    assert torch.equal(dmesh.hop_matrix_dense(adj, 4, 0.5), vae_io["in.adj_nhops"].float())
    adj_b = adj[1:, :56, :56]
    assert torch.equal(dmesh.hop_matrix_dense(adj_b, 5, 0.7), vae_io["in.nhops_b_h5_a07"])
    rownorm = dmesh.hop_matrix_dense(adj_b, 4, 0.5, no_norm=False)
    assert torch.equal(rownorm, vae_io["in.nhops_b_h4_a05_rownorm"])


@pytest.mark.parametrize("num_hops,alpha", [(1, 0.5), (2, 0.3), (4, 0.5), (5, 0.7)])
def test_sparse_lists_equal_dense_on_fixture_meshes(vae_io, num_hops, alpha):
    adj = vae_io["in.adj"]
    for b, n in ((0, 200), (1, 56)):
        idx, w = dmesh.neighbour_lists(vae_io["in.faces"][b].numpy(), n, num_hops, alpha)
        assert idx.dtype == np.int64 and w.dtype == np.float32
        dense = dmesh.neighbour_lists_to_dense(idx, w, n)
        assert torch.equal(dense, dmesh.hop_matrix_dense(adj[b, :n, :n], num_hops, alpha))


def test_sparse_rownorm_equals_official(vae_io):
    idx, w = dmesh.neighbour_lists(vae_io["in.faces"][1].numpy(), 56, 4, 0.5, no_norm=False)
    dense = dmesh.neighbour_lists_to_dense(idx, w, 56)
    torch.testing.assert_close(dense, vae_io["in.nhops_b_h4_a05_rownorm"][0], rtol=1e-6, atol=0)


def test_doubling_bands_by_bfs_distance():
    # a path graph 0-1-2-...-19: distance from vertex 0 is the index
    faces = np.array([[i, i + 1, i + 1] for i in range(19)])  # degenerate faces give the path edges
    idx, w = dmesh.neighbour_lists(faces, 20, 5, 0.5)
    row = dict(zip(idx[0][idx[0] >= 0].tolist(), w[0][idx[0] >= 0].tolist(), strict=True))
    expected = {1: 1.0, 2: 0.5, 3: 0.25, 4: 0.25, **{d: 0.125 for d in range(5, 9)}}
    expected.update({d: 0.0625 for d in range(9, 17)})
    assert row == expected  # d = 17..19 > 2**(5-1) get nothing, nor does the vertex itself


def test_neighbour_lists_sorted_padded_and_self():
    faces = _grid_faces(5, 6)
    idx, w = dmesh.neighbour_lists(faces, 30, 3, 0.5)
    for r in range(30):
        row = idx[r][idx[r] >= 0]
        assert np.all(np.diff(row) > 0) and r not in row
        assert np.all(idx[r][len(row) :] == -1) and np.all(w[r][len(row) :] == 0)
    idx_s, w_s = dmesh.neighbour_lists(faces, 30, 3, 0.5, include_self=True, self_weight=2.0)
    assert np.array_equal(idx_s[:, 0], np.arange(30)) and np.all(w_s[:, 0] == 2.0)
    assert np.array_equal(idx_s[:, 1:], idx) and np.array_equal(w_s[:, 1:], w)
    # an isolated vertex (no faces) has an empty row, or only itself
    idx_i, _ = dmesh.neighbour_lists(faces, 31, 3, 0.5, include_self=True)
    assert idx_i[30, 0] == 30 and np.all(idx_i[30, 1:] == -1)


@settings(max_examples=25, deadline=None)
@given(
    n=st.integers(3, 40),
    data=st.data(),
    num_hops=st.integers(1, 5),
    alpha=st.sampled_from([0.5, 0.7, 0.3]),
)
def test_sparse_lists_equal_dense_random_meshes(n, data, num_hops, alpha):
    shape = st.tuples(st.integers(0, 60), st.just(3))
    faces = data.draw(hnp.arrays(np.int64, shape, elements=st.integers(0, n - 1)))
    valid = data.draw(st.integers(1, n))
    idx, w = dmesh.neighbour_lists(faces, valid, num_hops, alpha)
    padded = np.full((1, 64, 3), -1)
    padded[0, : len(faces)] = faces
    adj = dmesh.adjacency_dense(padded, n, np.array([valid]))
    ref = dmesh.hop_matrix_dense(adj, num_hops, alpha)[0, :valid, :valid]
    assert torch.equal(dmesh.neighbour_lists_to_dense(idx, w, valid), ref)


#################################################################################
#                                    Weld                                        #
#################################################################################


def test_weld_seams_first_occurrence_and_orientation():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    f = np.array([[0, 1, 2], [3, 4, 5], [1, 3, 4]])  # the last one degenerates after welding
    wv, wf, inv = dmesh.weld(v, f)
    assert np.array_equal(wv, v[[0, 1, 2, 4]])
    assert np.array_equal(inv, [0, 1, 2, 1, 3, 2])
    assert np.array_equal(wf, [[0, 1, 2], [1, 3, 2]])  # orientation kept, order kept


@settings(max_examples=50, deadline=None)
@given(
    base=hnp.arrays(np.float64, st.tuples(st.integers(1, 20), st.just(3)), elements=st.integers(-3, 3)),
    data=st.data(),
)
def test_weld_properties(base, data):
    n = base.shape[0]
    pick = data.draw(hnp.arrays(np.int64, st.integers(1, 40), elements=st.integers(0, n - 1)))
    v = base[pick]
    shape = st.tuples(st.integers(0, 30), st.just(3))
    faces = data.draw(hnp.arrays(np.int64, shape, elements=st.integers(0, len(v) - 1)))
    wv, wf, inv = dmesh.weld(v, faces)
    assert np.array_equal(wv[inv], v)
    assert len(np.unique(wv, axis=0)) == len(wv)
    firsts = [int(np.flatnonzero(inv == k)[0]) for k in range(len(wv))]
    assert firsts == sorted(firsts)
    mapped = inv[faces] if len(faces) else np.zeros((0, 3), np.int64)
    keep = (mapped[:, 0] != mapped[:, 1]) & (mapped[:, 1] != mapped[:, 2]) & (mapped[:, 0] != mapped[:, 2])
    assert np.array_equal(wf, mapped[keep])


def test_weld_merges_copies_a_few_float32_steps_apart():
    """Seam copies one or two float32 steps apart (an exporter's rounding) weld to their first occurrence, also far
    from the origin (there, within 4 float32 steps); a vertex farther off does not, nor any copy with
    ``tolerance=0``."""
    for offset in (0.0, 1.0e4):
        v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], np.float32) + np.float32(offset)
        once = np.nextafter(v[[1, 3]], np.float32(np.inf))
        twice = np.nextafter(once, np.float32(np.inf))
        apart = v[[2]] + np.float32(1e-4 if offset == 0 else 1e-2)  # beyond weld_radius: 1.4e-6, 4.8e-3
        vv = np.concatenate([v, once, twice, apart]).astype(np.float64)  # 0-3, 4-5 (of 1, 3), 6-7 (of 4, 5), 8
        assert (vv[4:8] != vv[[1, 3, 1, 3]]).all(axis=1).any()  # the copies really differ
        f = np.array([[0, 1, 2], [4, 3, 2], [1, 4, 6], [8, 5, 7]])
        wv, wf, inv = dmesh.weld(vv, f)
        np.testing.assert_array_equal(inv, [0, 1, 2, 3, 1, 3, 1, 3, 4])
        np.testing.assert_array_equal(wv, vv[[0, 1, 2, 3, 8]])
        np.testing.assert_array_equal(wf, [[0, 1, 2], [1, 3, 2]])  # the last two degenerate
        assert np.abs(wv[inv] - vv).max() <= weld_radius(vv)
        wv0, _, inv0 = dmesh.weld(vv, f, tolerance=0.0)
        assert len(wv0) == 9 and np.array_equal(wv0[inv0], vv)


def test_weld_rejects_bad_faces():
    with pytest.raises(ValueError):
        dmesh.weld(np.zeros((3, 3)), np.array([[0, 1, 3]]))
    with pytest.raises(ValueError):
        dmesh.weld(np.zeros((3, 2)), np.array([[0, 1, 2]]))


#################################################################################
#                          Normalisation and decomposition                      #
#################################################################################


def test_training_normalisation_matches_official(vae_io):
    for b, raw, n in ((0, vae_io["in.raw_frames_a"], 200), (1, vae_io["in.raw_frames_b"], 56)):
        cond_n, seq_n, norm = dmesh.normalise(raw[0], raw[1:], variant="training")
        assert torch.equal(cond_n, vae_io["in.vertices"][b, 0, :n])
        assert torch.equal(seq_n, vae_io["in.vertices"][b, 1:, :n])
        assert norm.divisor == norm.v_max


def test_inference_normalisation_matches_official(vae_io):
    raw = vae_io["in.raw_frames_a"][0]
    cond_n, _, norm = dmesh.normalise(raw.numpy(), variant="inference")
    assert isinstance(cond_n, np.ndarray)
    assert torch.equal(norm.cond_centre, vae_io["in.infer_center_a"])
    assert norm.v_max == float(vae_io["in.infer_vmax_a"][0])
    assert norm.divisor == norm.v_max + 1e-8
    assert np.array_equal(cond_n, vae_io["in.infer_norm_a"].numpy())
    assert torch.equal(norm.seq_centre, norm.cond_centre)  # outputs map back with the mesh's centre


def test_normalisation_floor():
    tiny = torch.tensor([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]])
    for variant in ("training", "inference", "extraction"):
        norm = dmesh.fit_normalisation(tiny, variant=variant)
        assert norm.v_max == pytest.approx(0.1)
    assert dmesh.fit_normalisation(tiny * 100, variant="extraction").v_max == pytest.approx(0.5)


@settings(max_examples=60, deadline=None)
@given(
    cond=hnp.arrays(np.float64, st.tuples(st.integers(1, 12), st.just(3)), elements=finite),
    data=st.data(),
    variant=st.sampled_from(["training", "inference", "extraction"]),
)
def test_normalise_denormalise_identity(cond, data, variant):
    t = data.draw(st.integers(1, 5))
    seq = data.draw(hnp.arrays(np.float64, (t, *cond.shape), elements=finite))
    cond_n, seq_n, norm = dmesh.normalise(cond, seq, variant=variant)
    # the inference variant divides by v_max + 1e-8 and multiplies back by v_max (as released)
    rel = 1e-8 / norm.v_max if variant == "inference" else 0.0
    for x, xn, inv in ((cond, cond_n, norm.invert_cond), (seq, seq_n, norm.invert_seq)):
        back = inv(xn)
        scale = 2 * np.abs(x).max() + norm.v_max  # bounds |x - centre| + v_max
        np.testing.assert_allclose(back, x, rtol=0, atol=scale * (rel + 1e-13))
    assert np.abs(cond_n).max() <= 1.0 + 1e-12
    np.testing.assert_allclose(cond_n.mean(0), 0, atol=1e-9 * (1 + np.abs(cond).max()))
    np.testing.assert_allclose(seq_n[0].mean(0), 0, atol=1e-9 * (1 + np.abs(seq).max()))


@settings(max_examples=60, deadline=None)
@given(
    cond=hnp.arrays(np.float64, st.tuples(st.integers(1, 10), st.just(3)), elements=finite),
    data=st.data(),
)
def test_decompose_compose_identity(cond, data):
    t = data.draw(st.integers(1, 6))
    seq = data.draw(hnp.arrays(np.float64, (t, *cond.shape), elements=finite))
    jump, rel = dmesh.decompose(cond, seq)
    assert jump.shape == cond.shape and rel.shape == seq.shape
    assert np.all(rel[0] == 0)
    np.testing.assert_allclose(dmesh.compose(cond, jump, rel), seq, rtol=0, atol=1e-12 * 4e3)
    # and the other way round: composing components, then decomposing, gives them back
    jump2 = data.draw(hnp.arrays(np.float64, cond.shape, elements=finite))
    rel2 = data.draw(hnp.arrays(np.float64, seq.shape, elements=finite))
    rel2[0] = 0
    j, r = dmesh.decompose(cond, dmesh.compose(cond, jump2, rel2))
    np.testing.assert_allclose(j, jump2, rtol=0, atol=1e-12 * 4e3)
    np.testing.assert_allclose(r, rel2, rtol=0, atol=1e-12 * 8e3)


def test_decompose_torch_batched_and_flatten_layout():
    seq = torch.randn(2, 4, 5, 3)
    cond = torch.randn(2, 5, 3)
    jump, rel = dmesh.decompose(cond, seq)
    assert torch.equal(jump, seq[:, 0] - cond) and torch.equal(rel, seq - seq[:, :1])
    feats = dmesh.flatten_trajectories(rel)  # (2, 5, 12): [frame0 xyz, frame1 xyz, ...]
    assert feats.shape == (2, 5, 12)
    assert torch.equal(feats[1, 3, 6:9], rel[1, 2, 3])
    assert torch.equal(dmesh.unflatten_trajectories(feats, 4), rel)
    np_feats = dmesh.flatten_trajectories(rel.numpy())
    assert np.array_equal(np_feats, feats.numpy())
    assert np.array_equal(dmesh.unflatten_trajectories(np_feats, 4), rel.numpy())


#################################################################################
#                                    Padding                                     #
#################################################################################


def test_padding_reproduces_fixture_batch(vae_io):
    faces_a = vae_io["in.faces"][0][(vae_io["in.faces"][0] >= 0).all(-1)]
    faces_b = vae_io["in.faces"][1][(vae_io["in.faces"][1] >= 0).all(-1)]
    seqs = [vae_io["in.vertices"][0, :, :200], vae_io["in.vertices"][1, :, :56]]
    padded, mask = dmesh.pad_vertices(seqs, 220)
    assert torch.equal(padded, vae_io["in.vertices"]) and torch.equal(mask, vae_io["in.valid_mask"])
    assert torch.equal(dmesh.pad_faces([faces_a, faces_b], 350), vae_io["in.faces"])
    assert torch.equal(dmesh.official_valid_mask(vae_io["in.vertices"]), vae_io["in.valid_mask"])
    assert torch.equal(dmesh.valid_mask_from_lengths(vae_io["in.valid_length"], 220), vae_io["in.valid_mask"])
    with pytest.raises(ValueError):
        dmesh.pad_faces([faces_a], 100)
    assert dmesh.pad_faces([faces_a], 100, truncate=True).shape == (1, 100, 3)
    with pytest.raises(ValueError):
        dmesh.pad_vertices(seqs, 100)


def test_pad_neighbour_lists():
    a = dmesh.neighbour_lists(_grid_faces(3, 3), 9, 2, 0.5)
    b = dmesh.neighbour_lists(_grid_faces(2, 2), 4, 2, 0.5)
    idx, w = dmesh.pad_neighbour_lists([a, b])
    assert idx.shape == (2, 9, a[0].shape[1]) and w.dtype == torch.float32
    assert torch.equal(idx[1, :4, : b[0].shape[1]], torch.from_numpy(b[0]))
    assert torch.all(idx[1, 4:] == -1) and torch.all(w[1, 4:] == 0)
    assert torch.all(idx[1, :, b[0].shape[1] :] == -1)
