"""Training on a chosen device (issue 5's GPU entry point), its time-fitted schedules and the ``base`` preset.

What runs everywhere: the device choice, batches moved whole, the step fitter, the parallel preparation, a run
keeping its preset, and a toy VAE run whose schedule is fitted to its minutes. The ``gpu`` tests need CUDA (the
lent machine: ``pytest -m gpu tests/model/test_train_device.py``) and check that a training step computes the
same losses there as on the CPU.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from model.config import preset
from model.train.data import collate, prepare_clip, toy_clip
from model.train.device import autocast, batch_to, resolve_device
from model.train.pipeline import run_config
from model.train.schedule import StepFitter, warmup_cosine
from model.train.sources import prepared_split
from model.train.vae_trainer import VAETrainConfig, train_vae, vae_step_loss
from model.vae import RDMeshVAE
from model.video import silhouette_encoder_config

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


def _batch(n: int = 2):
    cfg = preset("small")
    return cfg, collate([prepare_clip(toy_clip(i), cfg, silhouette_encoder_config(cfg).pool) for i in range(n)])


def test_auto_is_cuda_only_where_torch_sees_it() -> None:
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA"):
            resolve_device("cuda")


def test_batch_to_moves_every_tensor() -> None:
    _, b = _batch()
    assert batch_to(b, "cpu") is b  # already there: nothing copied
    m = batch_to(b, "meta")
    tensors = [m.pc, m.valid_mask, m.pooled, m.graph.index, m.graph.weight]
    assert all(t.device.type == "meta" for t in tensors) and m.graph.dense is None
    assert [t.shape for t in tensors] == [b.pc.shape, b.valid_mask.shape, b.pooled.shape, b.graph.index.shape,
                                          b.graph.weight.shape]
    assert m.names == b.names


def test_step_fitter_fits_the_schedule_to_the_minutes() -> None:
    f = StepFitter(total=10_000, minutes=1.0, probe=4, skip=2, share=0.5)
    fits = [f.update(step, 0.25 * step) for step in range(1, 10)]  # 0.25 s per step
    assert fits[:5] == [None] * 5 and fits[5] == 120 and fits[6:] == [None] * 3  # 0.5 · 60 s / 0.25 s, at step 6
    assert f.total == 120 and f.fitted
    capped = StepFitter(total=50, minutes=1.0, probe=4, skip=2, share=0.5)
    assert [capped.update(s, 0.25 * s) for s in range(1, 7)][-1] == 50  # never more than asked for
    late = StepFitter(total=10_000, minutes=0.01, probe=4, skip=2)
    assert [late.update(s, 10.0 * s) for s in range(1, 7)][-1] == 7  # over budget already: stop at the next step
    off = StepFitter(total=100, minutes=None, probe=4)
    assert all(off.update(s, float(s)) is None for s in range(1, 20)) and off.total == 100


def test_vae_run_fits_its_schedule_and_keeps_it_on_resume(tmp_path: Path) -> None:
    cfg = preset("small")
    pool = silhouette_encoder_config(cfg).pool
    clips = [prepare_clip(toy_clip(i, rows=6, cols=6), cfg, pool) for i in range(4)]
    tc = VAETrainConfig(steps=100_000, batch_size=2, lr=1e-3, warmup=1, val_every=100_000, max_minutes=0.15,
                        fit_probe=3, sample_posterior=False)
    train_vae(cfg, clips, clips[:1], tmp_path, tc, progress=False)
    recs = [json.loads(x) for x in (tmp_path / "vae_log.jsonl").read_text().splitlines()]
    fit = [r for r in recs if r["kind"] == "fit_steps"]
    assert len(fit) == 1 and fit[0]["step"] == 8  # skip 5 + probe 3
    total = fit[0]["total_steps"]
    assert 9 <= total < 100_000
    steps = [r for r in recs if r["kind"] == "train"]
    for r in steps:  # the cosine runs over the fitted count once it is known (the probe's steps over the cap)
        want = warmup_cosine(r["step"] - 1, total if r["step"] > 8 else tc.steps, tc.warmup, tc.lr, tc.min_lr_ratio)
        assert r["lr"] == pytest.approx(want), r
    if not any(r["kind"] == "time_limit" for r in recs):  # a heavily shared machine may hit the wall-time cap first
        assert steps[-1]["step"] == total
    # a later call resumes with the fitted count, not the asked-for one
    assert torch.load(tmp_path / "vae_last.pt", weights_only=True)["total_steps"] == total
    train_vae(cfg, clips, clips[:1], tmp_path, dataclasses.replace(tc, max_minutes=5.0), progress=False)
    recs = [json.loads(x) for x in (tmp_path / "vae_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in recs if r["kind"] == "train"][-1] == total
    assert len([r for r in recs if r["kind"] == "fit_steps"]) == 1


def test_parallel_preparation_gives_the_same_clips() -> None:
    cfg = preset("small")
    pool = silhouette_encoder_config(cfg).pool
    one = prepared_split("toy", "train", cfg, pool, limit=5, progress=False)
    two = prepared_split("toy", "train", cfg, pool, limit=5, progress=False, jobs=2)
    assert [c.name for c in two] == [c.name for c in one]
    for a, b in zip(one, two, strict=True):
        assert torch.equal(a.pc, b.pc) and torch.equal(a.nbr_index, b.nbr_index) and torch.equal(a.pooled, b.pooled)


def test_a_run_keeps_the_preset_it_started_with(tmp_path: Path) -> None:
    cfg, enc = run_config(tmp_path, "base")
    assert cfg.name == "base" and enc.out_dim == cfg.dit.video_dim
    assert run_config(tmp_path)[0] == cfg  # later stages read it back
    with pytest.raises(ValueError, match="started with preset 'base'"):
        run_config(tmp_path, "small")
    assert run_config(tmp_path / "new")[0].name == "small"  # the default


def test_base_preset_is_small_widened() -> None:
    s, b = preset("small"), preset("base")
    assert (b.vae.dim, b.vae.enc_depth, b.vae.latent_dim, b.vae.latent_dim_x1) == (128, 4, 48, 12)
    assert b.dit.input_channels == b.dit.output_channels == b.vae.latent_channels == 108
    same = ("T", "image_size", "framing", "normalisation", "num_hops", "min_tokens", "max_tokens", "sampler",
            "video_encoder")
    assert all(getattr(b, k) == getattr(s, k) for k in same)
    n = sum(p.numel() for p in RDMeshVAE(b.vae).parameters())
    assert n > 2 * sum(p.numel() for p in RDMeshVAE(s.vae).parameters())


@pytest.mark.gpu
@needs_cuda
def test_a_vae_step_computes_the_same_loss_on_cuda() -> None:
    cfg, b = _batch()
    torch.manual_seed(0)
    vae = RDMeshVAE(cfg.vae)
    tc = VAETrainConfig(sample_posterior=False)
    cpu = vae_step_loss(vae, cfg, b, tc)
    gpu = vae_step_loss(vae.cuda(), cfg, batch_to(b, "cuda"), tc)
    for k in ("loss_x1", "loss_xt", "loss_rec_global"):
        assert float(gpu[k]) == pytest.approx(float(cpu[k]), rel=1e-3), k
    gpu["loss"].backward()  # the sparse attention's backward runs there too
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in vae.parameters())
    with autocast(True, "cuda"):
        assert torch.ones(2, 2, device="cuda").matmul(torch.ones(2, 2, device="cuda")).dtype == torch.bfloat16
