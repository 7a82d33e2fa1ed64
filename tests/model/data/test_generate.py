"""Generation: determinism (same seed -> same bytes), resuming, framed non-empty silhouettes, jump
magnitudes, and the loader's padding."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch

from model.data.clips import CONDITION_KINDS, normalise_clip
from model.data.dataset import ShardDataset, collate
from model.data.generate import GenerateConfig, default_mix, generate
from model.data.shards import shard_name
from model.silhouette import FRAME_MARGIN


def _cfg(count=6, seed=5, **kw):
    kw.setdefault("shard_size", 3)
    kw.setdefault("n_frames", 16)
    kw.setdefault("size", 64)
    return GenerateConfig(count=count, seed=seed, mix=default_mix(real=False), **kw)


def _digests(root):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.glob("shard-*.safetensors"))}


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    report = generate(root / "a", _cfg())
    return root, report


def test_same_seed_gives_identical_bytes_and_another_seed_does_not(made, tmp_path):
    root, report = made
    assert report.clips == 6 and report.shards_made == 2
    again = generate(tmp_path / "b", _cfg())
    assert again.clips == 6
    assert _digests(root / "a") == _digests(tmp_path / "b")
    other = generate(tmp_path / "c", _cfg(seed=6))
    assert other.clips == 6
    assert _digests(tmp_path / "c") != _digests(root / "a")


def test_resume_keeps_finished_shards_and_remakes_missing_ones(made, tmp_path):
    root, _ = made
    target = tmp_path / "r"
    generate(target, _cfg())
    (target / shard_name(1)).unlink()
    (target / shard_name(0)).with_name(shard_name(0) + ".tmp").write_bytes(b"partial")  # an interrupted write
    report = generate(target, _cfg())
    assert report.shards_kept == 1 and report.shards_made == 1 and report.clips == 3
    assert _digests(target) == _digests(root / "a")
    # a finished dataset is left alone; a different configuration remakes every shard
    assert generate(target, _cfg()).shards_made == 0
    assert generate(target, _cfg(seed=9)).shards_made == 2


def test_silhouettes_are_non_empty_and_framed(made):
    root, _ = made
    ds = ShardDataset(root / "a")
    assert len(ds) == 6
    for i in range(len(ds)):
        sil = ds[i]["silhouettes"].numpy()  # (T, S, S)
        S = sil.shape[-1]
        assert sil.shape == (16, 64, 64) and sil.min() >= 0 and sil.max() <= 1
        assert (sil.reshape(len(sil), -1).max(axis=1) > 0.5).all()  # every frame shows the subject
        fg = sil > 0.5
        rows = np.flatnonzero(fg.any(axis=(0, 2)))
        cols = np.flatnonzero(fg.any(axis=(0, 1)))
        side = max(rows[-1] - rows[0] + 1, cols[-1] - cols[0] + 1)
        # framing: the union box's larger side is S / margin, centred
        assert abs(side - S / FRAME_MARGIN) <= 3
        centre = 0.5 * (rows[0] + rows[-1] + 1), 0.5 * (cols[0] + cols[-1] + 1)
        assert max(abs(centre[0] - S / 2), abs(centre[1] - S / 2)) <= 2 or side < S / FRAME_MARGIN - 1


def test_metadata_records_condition_and_jump(made):
    root, _ = made
    ds = ShardDataset(root / "a")
    metas = [ds[i]["meta"] for i in range(len(ds))]
    assert all(m["condition"] in CONDITION_KINDS for m in metas)
    assert np.mean([m["jump_mean"] for m in metas]) > 0
    for i, m in enumerate(metas):
        item = ds[i]
        jump = (item["seq"][0] - item["cond"]).norm(dim=-1).mean().item()
        assert jump == pytest.approx(m["jump_mean"], abs=2e-3)  # float16 storage
        if m["condition"] == "first":
            assert m["jump_mean"] < 2e-3
        assert m["motion_max"] >= 0.01  # static clips are filtered


def test_stored_coordinates_are_dual_centre_normalised(made):
    root, _ = made
    item = ShardDataset(root / "a")[0]
    cond, seq = item["cond"].numpy().astype(np.float64), item["seq"].numpy().astype(np.float64)
    np.testing.assert_allclose(cond.mean(0), 0, atol=1e-6)
    assert np.abs(cond).max() == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(seq[0].mean(0), 0, atol=2e-3)
    c2, s2, _ = normalise_clip(cond, seq)  # normalising again changes nothing
    np.testing.assert_allclose(c2, cond, atol=1e-6)


def test_collate_pads_with_masks(made):
    root, _ = made
    ds = ShardDataset(root / "a")
    items = [ds[i] for i in range(4)]
    b = collate(items)
    n = [it["cond"].shape[0] for it in items]
    B, N = b["cond"].shape[:2]
    assert (4, max(n)) == (B, N) and b["seq"].shape == (4, 16, max(n), 3)
    assert b["silhouettes"].shape == (4, 16, 64, 64)
    for k, it in enumerate(items):
        assert b["vertex_mask"][k].sum().item() == n[k] and b["vertex_mask"][k, : n[k]].all()
        assert torch.equal(b["cond"][k, : n[k]], it["cond"]) and (b["cond"][k, n[k]:] == 0).all()
        assert torch.equal(b["seq"][k, :, : n[k]], it["seq"]) and (b["seq"][k, :, n[k]:] == 0).all()
        f = it["faces"].shape[0]
        assert torch.equal(b["faces"][k, :f], it["faces"]) and (b["faces"][k, f:] == -1).all()
    loader = torch.utils.data.DataLoader(ds, batch_size=3, collate_fn=collate)
    assert sum(x["cond"].shape[0] for x in loader) == 6


def test_jobs_do_not_change_the_bytes(made, tmp_path):
    root, _ = made
    generate(tmp_path / "j", _cfg(), jobs=2)
    assert _digests(tmp_path / "j") == _digests(root / "a")
