"""Training (issue 5): EucD, schedule, data preparation, resumable VAE/DiT stages, bundle, eval CLI."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from model.config import small
from model.train import metrics
from model.train.bundle import load_bundle, save_bundle
from model.train.checkpoint import load_checkpoint, read_jsonl
from model.train.data import collate, prepare_clip, toy_clip
from model.train.dit_trainer import DiTTrainConfig, train_dit
from model.train.evaluate import evaluate_bundle
from model.train.generate import generate
from model.train.latents import extract_latents, latent_stats
from model.train.schedule import warmup_cosine
from model.train.vae_trainer import VAETrainConfig, train_vae
from model.video import silhouette_encoder_config

T, S = 8, 32


def tiny_config():
    base = small()
    vae = dataclasses.replace(base.vae, enc_depth=1, dec_depth=1, dim=32, latent_dim=8, latent_dim_x1=4, T=T,
                              num_traj=16, heads=2, dim_head=16)
    dit = dataclasses.replace(base.dit, width=32, layers=1, heads=2, input_channels=20, output_channels=20,
                              video_dim=24)
    sampler = dataclasses.replace(base.sampler, steps=3)
    return dataclasses.replace(base, name="tiny", vae=vae, dit=dit, sampler=sampler, min_tokens=16,
                               max_tokens=16, image_size=S)


def tiny_encoder_config(cfg):
    return silhouette_encoder_config(cfg, patch=4, tubelet=2, width=32, depth=1, heads=2)


@pytest.fixture(scope="module")
def clips():
    cfg = tiny_config()
    sizes = [(6, 6), (5, 8), (7, 5), (6, 7), (5, 5), (6, 6)]
    return [prepare_clip(toy_clip(i, frames=T, image_size=S, rows=r, cols=c), cfg, 2)
            for i, (r, c) in enumerate(sizes)]


#################################################################################
#                                    EucD                                       #
#################################################################################


def _seq(seed=0, b=2, n=30):
    g = torch.Generator().manual_seed(seed)
    cond = torch.randn(b, n, 3, generator=g, dtype=torch.float64)
    seq = cond[:, None] + 0.1 * torch.randn(b, T, n, 3, generator=g, dtype=torch.float64)
    return cond, seq


def test_eucd_ignores_each_sequences_own_translation():
    cond, seq = _seq()
    assert float(metrics.eucd(seq + torch.tensor([0.3, -2.0, 5.0]), seq, cond).abs().max()) < 1e-12


def test_eucd_is_the_mean_distance_over_the_condition_scale():
    cond, seq = _seq(1)
    n = seq.shape[2]
    d = torch.zeros_like(seq)
    d[:, 1:, : n // 2, 0] = 0.2  # half the vertices move by 0.2 along x in frames 1..T-1; frame 0 exact
    d[:, 1:, n // 2 :, 0] = -0.2 * (n // 2) / (n - n // 2)  # keeps frame centroids fixed: no re-centring
    pred = seq + d
    scale = (cond - cond.mean(1, keepdim=True)).abs().amax((1, 2))
    expected = d.norm(dim=-1).mean((1, 2)) / scale
    torch.testing.assert_close(metrics.eucd(pred, seq, cond), expected.double())
    assert float(metrics.first_frame_eucd(pred, seq, cond).abs().max()) < 1e-12


def test_jump_alignment_reads_the_direction_of_the_jump():
    cond, seq = _seq(4)
    shift = torch.tensor([0.5, 0.0, 0.0], dtype=seq.dtype)  # a translation changes nothing
    assert torch.allclose(metrics.jump_alignment(seq + shift, seq, cond), torch.ones(2, dtype=seq.dtype))
    half = cond[:, None] + 0.5 * (seq - cond[:, None])  # the true jump, halved: still the right direction
    assert torch.allclose(metrics.jump_alignment(half, seq, cond), torch.ones(2, dtype=seq.dtype))
    opposite = cond[:, None] - (seq - cond[:, None])
    assert torch.allclose(metrics.jump_alignment(opposite, seq, cond), -torch.ones(2, dtype=seq.dtype))
    static = metrics.static_baseline(cond, seq.shape[1])
    assert float(metrics.jump_alignment(static, seq, cond).abs().max()) == 0.0  # no jump: 0
    other = cond[:, None] + 0.1 * torch.randn(seq.shape, generator=torch.Generator().manual_seed(9), dtype=seq.dtype)
    assert float(metrics.jump_alignment(other, seq, cond).abs().max()) < 0.2  # an unrelated jump: near 0


def test_eucd_ignores_padded_vertices():
    cond, seq = _seq(2, b=1, n=20)
    pred = seq + 0.05 * torch.randn(seq.shape, generator=torch.Generator().manual_seed(3), dtype=seq.dtype)
    ref = metrics.eucd(pred, seq, cond)
    pad = lambda x, v: torch.cat([x, torch.full((*x.shape[:-2], 7, 3), v)], dim=-2)  # noqa: E731
    mask = torch.arange(27)[None] < 20
    out = metrics.eucd(pad(pred, 100.0), pad(seq, -50.0), pad(cond, 9.0), mask)
    torch.testing.assert_close(out, ref)


def test_static_baseline_scores_the_motion():
    cond, seq = _seq(4)
    stat = metrics.static_baseline(cond, T)
    assert stat.shape == seq.shape
    assert float(metrics.eucd(stat, stat, cond).max()) == 0.0
    assert float(metrics.eucd(stat, seq, cond).min()) > 0.01


#################################################################################
#                             Schedule and data                                 #
#################################################################################


def test_warmup_cosine():
    assert warmup_cosine(0, 100, 10, 1.0) == pytest.approx(0.1)
    assert warmup_cosine(9, 100, 10, 1.0) == pytest.approx(1.0)
    assert warmup_cosine(55, 100, 10, 1.0, 0.0) == pytest.approx(0.5)
    assert warmup_cosine(100, 100, 10, 1.0, 0.05) == pytest.approx(0.05)
    lrs = [warmup_cosine(s, 100, 10, 1.0) for s in range(10, 101)]
    assert all(a >= b for a, b in zip(lrs, lrs[1:], strict=False))


def test_prepare_clip_normalises_like_the_model(clips):
    it = clips[0]
    cond, seq = it.pc[0], it.pc[1:]
    assert float(cond.mean(0).abs().max()) < 1e-6  # condition centred on itself
    assert float(seq[0].mean(0).abs().max()) < 1e-6  # sequence centred on its first frame
    assert float(cond.abs().max()) == pytest.approx(1.0, abs=1e-6)  # shared scale from the condition
    assert it.pooled.shape == (T, S // 2, S // 2) and it.pooled.dtype == torch.uint8
    assert int(it.pooled.max()) > 200  # the subject is visible


def test_collate_pads_with_a_validity_mask(clips):
    b = collate(clips[:2])
    n0, n1 = clips[0].n_vertices, clips[1].n_vertices
    assert b.pc.shape == (2, T + 1, max(n0, n1), 3)
    assert b.valid_mask.sum(1).tolist() == [n0, n1]
    assert b.graph.index.shape[:2] == (2, max(n0, n1))
    assert float(b.pooled.max()) <= 1.0


#################################################################################
#                         Resumable stages, bundle                              #
#################################################################################


def _params(module):
    return torch.cat([p.detach().flatten() for p in module.state_dict().values() if p.is_floating_point()])


def test_vae_training_lowers_the_loss_and_resumes_exactly(clips, tmp_path):
    cfg = tiny_config()
    tc = VAETrainConfig(steps=12, batch_size=2, lr=3e-3, warmup=2, val_every=6, ckpt_every=4)
    straight = train_vae(cfg, clips[:4], clips[4:], tmp_path / "a", tc, progress=False)
    train_vae(cfg, clips[:4], clips[4:], tmp_path / "b", dataclasses.replace(tc, stop_at_step=5), progress=False)
    assert load_checkpoint(tmp_path / "b" / "vae_last.pt")["step"] == 5
    resumed = train_vae(cfg, clips[:4], clips[4:], tmp_path / "b", tc, progress=False)
    torch.testing.assert_close(_params(resumed), _params(straight), rtol=0, atol=0)
    log = read_jsonl(tmp_path / "a" / "vae_log.jsonl")
    losses = [r["loss"] for r in log if r["kind"] == "train"]
    assert len(losses) == 12 and np.mean(losses[-4:]) < np.mean(losses[:4])
    assert [r["step"] for r in log if r["kind"] == "val"] == [6, 12]
    assert any(r["kind"] == "resume" for r in read_jsonl(tmp_path / "b" / "vae_log.jsonl"))


@pytest.fixture(scope="module")
def trained(clips, tmp_path_factory):
    """A tiny VAE + DiT + encoder trained for a few steps, with statistics and a run directory."""
    cfg, enc_cfg = tiny_config(), tiny_encoder_config(tiny_config())
    run = tmp_path_factory.mktemp("run")
    vae = train_vae(cfg, clips[:4], clips[4:], run, VAETrainConfig(steps=6, batch_size=2, lr=3e-3, warmup=2,
                                                                   val_every=3), progress=False)
    lat = extract_latents(vae, cfg, clips)
    stats = latent_stats(lat[:4], cfg)
    tc = DiTTrainConfig(steps=8, batch_size=3, lr=1e-3, warmup=2, val_every=4, val_gen_clips=2, ckpt_every=2)
    dit, enc = train_dit(cfg, enc_cfg, vae, stats, lat[:4], clips[:4], lat[4:], clips[4:], run, tc,
                         progress=False)
    return dict(cfg=cfg, enc_cfg=enc_cfg, vae=vae, dit=dit, enc=enc, stats=stats, lat=lat, run=run, tc=tc)


def test_latent_statistics_standardise_the_training_latents(trained):
    x = trained["stats"].scale(trained["lat"][:4]).reshape(-1, 20)
    torch.testing.assert_close(x.mean(0), torch.zeros(20), atol=1e-4, rtol=0)
    torch.testing.assert_close(x.std(0), torch.ones(20), atol=1e-3, rtol=0)


def test_dit_training_resumes_exactly(trained, clips, tmp_path):
    t, cfg = trained, trained["cfg"]
    args = (cfg, t["enc_cfg"], t["vae"], t["stats"], t["lat"][:4], clips[:4], t["lat"][4:], clips[4:], tmp_path)
    train_dit(*args, dataclasses.replace(t["tc"], stop_at_step=3), progress=False)
    train_dit(*args, t["tc"], progress=False)
    ref = load_checkpoint(t["run"] / "dit_last.pt")
    got = load_checkpoint(tmp_path / "dit_last.pt")
    assert got["step"] == ref["step"] == 8
    for part in ("dit", "encoder"):
        for k, v in ref[part].items():
            assert torch.equal(got[part][k], v), (part, k)
    vals = [r for r in read_jsonl(t["run"] / "dit_log.jsonl") if r["kind"] == "val"]
    assert [r["step"] for r in vals] == [4, 8]
    assert all(math.isfinite(r["gen_eucd"]) and math.isfinite(r["flow_loss"]) for r in vals)


def test_bundle_round_trip_and_deterministic_generation(trained, clips, tmp_path):
    t = trained
    path = save_bundle(tmp_path / "b.safetensors", t["cfg"], t["vae"], t["dit"], t["enc"], t["stats"],
                       dtype=torch.float32)
    b = load_bundle(path)
    batch = collate(clips[4:])

    def run(bundle, seed):
        tokens = bundle.video_encoder(batch.pooled.repeat_interleave(2, -1).repeat_interleave(2, -2))
        return generate(bundle.config, bundle.vae, bundle.dit, bundle.video_encoder, bundle.stats, batch.cond,
                        batch.valid_mask, batch.graph, tokens, seed=seed)

    ref = run(_as_bundle(t), 7)
    a, a2, other = run(b, 7), run(b, 7), run(b, 8)
    assert a.shape == (2, T, batch.pc.shape[2], 3) and torch.isfinite(a).all()
    assert torch.equal(a, a2)
    torch.testing.assert_close(a, ref, atol=1e-5, rtol=1e-5)
    assert float((a - other).abs().max()) > 0  # the seed matters
    res = evaluate_bundle(b, clips[4:], progress=False)
    for k in ("vae_recon_eucd", "vae_recon_first_frame_eucd", "gen_eucd", "gen_first_frame_eucd", "static_eucd",
              "gen_over_static"):
        assert math.isfinite(res[k]) and res[k] >= 0
    assert -1.0 <= res["gen_jump_alignment"] <= 1.0
    assert res["clips"] == 2


def _as_bundle(t):
    from model.train.bundle import Bundle

    return Bundle(t["cfg"], t["vae"], t["dit"], t["enc"], t["stats"], t["enc_cfg"])


def test_clip_source_reads_the_data_engine_names():
    from model.train.evaluate import clip_source

    assert clip_source("shard-00000/1:real/monster/Death") == "real"
    assert clip_source("shard-00000/0:articulated/lamp/hinge") == "procedural"
    assert clip_source("toy3") is None and clip_source("shard-00000/2:/") is None


def test_eval_splits_real_and_procedural_clips(trained, clips):
    """``by_source`` is reported when the clips hold both kinds, and its two means make up the whole."""
    b = _as_bundle(trained)
    named = [dataclasses.replace(c, name=f"shard-00000/{i}:{'real/robot/Walk' if i % 2 else 'biped/humanoid/walk'}")
             for i, c in enumerate(clips)]
    res = evaluate_bundle(b, named, progress=False)
    real, proc = res["by_source"]["real"], res["by_source"]["procedural"]
    assert real["clips"] == 3 and proc["clips"] == 3
    for k in ("gen_eucd", "static_eucd", "gen_first_frame_eucd", "static_first_frame_eucd"):
        assert (real[k] + proc[k]) / 2 == pytest.approx(res[k], rel=1e-5)
    assert real["static_eucd"] != proc["static_eucd"]
    assert "by_source" not in evaluate_bundle(b, clips, progress=False)  # toy names: no split


def test_jump_weight_scales_only_the_jump_channels(trained, clips):
    from model.train.dit_trainer import dit_step_loss

    t = trained
    x = t["stats"].scale(t["lat"][:3])
    pooled = torch.stack([c.pooled for c in clips[:3]]).float() / 255.0
    fixed = dict(noise=torch.randn(x.shape, generator=torch.Generator().manual_seed(0)), u=torch.full((3,), 0.4),
                 drop=torch.zeros(3, dtype=torch.bool))
    with torch.no_grad():
        one = dit_step_loss(t["dit"], t["enc"], t["cfg"], x, pooled, t["tc"], **fixed)
        three = dit_step_loss(t["dit"], t["enc"], t["cfg"], x, pooled, dataclasses.replace(t["tc"], jump_weight=3.0),
                              **fixed)
    torch.testing.assert_close(one["loss"], one["mse_x1"] + one["mse_xt"])
    torch.testing.assert_close(three["mse_x1"], one["mse_x1"])
    torch.testing.assert_close(three["loss"], 3.0 * one["mse_x1"] + one["mse_xt"])
    log = read_jsonl(t["run"] / "dit_log.jsonl")
    val = [r for r in log if r["kind"] == "val"][-1]
    assert -1.0 <= val["gen_jump_alignment"] <= 1.0 and 0 < val["flow_loss_jump"] < val["flow_loss"]


def test_time_power_draws_more_times_near_the_noise_end():
    from model.train.dit_trainer import flow_times

    g = torch.Generator().manual_seed(0)
    u1 = flow_times(20000, DiTTrainConfig(), torch.Generator().manual_seed(0))
    u2 = flow_times(20000, DiTTrainConfig(time_power=2.0), g)
    assert float(u2.min()) >= 0 and float(u2.max()) <= 1
    assert abs(float((u1 < 0.25).float().mean()) - 0.25) < 0.02
    assert abs(float((u2 < 0.25).float().mean()) - 0.5) < 0.02  # P(U^2 < 1/4) = P(U < 1/2)


def _run_dir(t, tmp_path):
    """A copy of the trained fixture's run directory with the config.json the stages read."""
    import json
    import shutil

    run = tmp_path / "run"
    shutil.copytree(t["run"], run)
    (run / "config.json").write_text(json.dumps({"model": t["cfg"].to_dict(),
                                                 "video": json.loads(t["enc_cfg"].to_json())}))
    return run


def test_bundle_stage_takes_the_last_or_the_best_dit(trained, tmp_path):
    import json

    from model.train.pipeline import stage_bundle

    t = trained
    run = _run_dir(t, tmp_path)
    torch.save({"stats": t["stats"].to_dict()}, str(run / "latents.pt"))
    for which in ("best", "last"):
        b = load_bundle(stage_bundle(run, tmp_path / f"{which}.safetensors", torch.float32, dit=which))
        src = json.loads(b.metadata["source"])
        assert src["dit_checkpoint"] == f"dit_{which}.pt"
        want = load_checkpoint(run / f"dit_{which}.pt")
        assert src["dit_step"] == want["step"]
        for k, v in want["dit"].items():
            assert torch.equal(b.dit.state_dict()[k], v), (which, k)


def test_latents_stage_takes_the_statistics_of_a_bundle_when_asked(trained, tmp_path):
    """`train latents --stats-from B`: a warm start on a new data mix keeps B's latent scaling."""
    from model.flow import LatentStats
    from model.train.pipeline import stage_latents

    t = trained
    run = _run_dir(t, tmp_path)
    other = LatentStats.identity(t["cfg"].vae.latent_dim, t["cfg"].vae.latent_dim_x1)
    bundle = save_bundle(tmp_path / "b.safetensors", t["cfg"], t["vae"], t["dit"], t["enc"], other,
                         dtype=torch.float32)
    own = torch.load(str(stage_latents(run, "toy", 4, 2, progress=False)), weights_only=True)
    assert own["stats"] == latent_stats(own["train"], t["cfg"]).to_dict()
    assert own["stats"] != other.to_dict()
    taken = torch.load(str(stage_latents(run, "toy", 4, 2, progress=False, stats_from=bundle)), weights_only=True)
    assert taken["stats"] == other.to_dict()
    assert torch.equal(taken["train"], own["train"])


def test_dit_command_stops_at_a_step_of_its_schedule(trained, tmp_path):
    """`train dit --steps N --stop-at-step S`: S steps of N's warm-up and cosine, then the last state is saved."""
    from typer.testing import CliRunner

    from model.train.pipeline import stage_latents
    from worker.cli import app

    run = _run_dir(trained, tmp_path)
    for f in ("dit_last.pt", "dit_best.pt", "dit_log.jsonl"):
        (run / f).unlink(missing_ok=True)
    stage_latents(run, "toy", 4, 2, progress=False)
    res = CliRunner().invoke(app, ["train", "dit", "--data", "toy", "--run", str(run), "--steps", "6",
                                   "--stop-at-step", "3", "--batch", "2", "--lr", "1e-3", "--warmup", "1",
                                   "--val-every", "3", "--val-gen-clips", "1", "--train-clips", "4",
                                   "--val-clips", "2", "--threads", "1"])
    assert res.exit_code == 0, res.output
    log = _stopped_at_3_of_6(run, "dit")
    assert next(r for r in log if r["kind"] == "start")["train"]["stop_at_step"] == 3


def _stopped_at_3_of_6(run, stage):
    """The checks of a `--steps 6 --stop-at-step 3 --lr 1e-3 --warmup 1` call: the last state at step 3,
    trained on the 6-step schedule's cosine, not a 3-step one's. -> the stage's log."""
    assert load_checkpoint(run / f"{stage}_last.pt")["step"] == 3
    log = read_jsonl(run / f"{stage}_log.jsonl")
    steps = [r for r in log if r["kind"] == "train"]
    assert [r["step"] for r in steps] == [1, 2, 3]
    assert steps[-1]["lr"] == pytest.approx(warmup_cosine(2, 6, 1, 1e-3))
    assert steps[-1]["lr"] != pytest.approx(warmup_cosine(2, 3, 1, 1e-3))
    return log


def test_vae_command_stops_at_a_step_of_its_schedule(trained, tmp_path):
    """`train vae --steps N --stop-at-step S` (make train's VAE stage: 4,096 of a 4,500-step cosine, whatever
    the machine's speed): S steps of N's schedule, the stop validated, and a second call adds nothing."""
    from typer.testing import CliRunner

    from worker.cli import app

    run = _run_dir(trained, tmp_path)
    for f in ("vae_last.pt", "vae_best.pt", "vae_log.jsonl"):
        (run / f).unlink(missing_ok=True)
    argv = ["train", "vae", "--data", "toy", "--run", str(run), "--steps", "6", "--stop-at-step", "3",
            "--batch", "2", "--lr", "1e-3", "--warmup", "1", "--val-every", "5", "--train-clips", "4",
            "--val-clips", "2", "--threads", "1", "--no-sample-posterior"]
    for _ in range(2):
        res = CliRunner().invoke(app, argv)
        assert res.exit_code == 0, res.output
    log = _stopped_at_3_of_6(run, "vae")
    assert [r["step"] for r in log if r["kind"] == "val"] == [3]  # the stop is validated, once
    assert load_checkpoint(run / "vae_best.pt")["step"] == 3


def test_fp16_bundle_is_half_the_size(trained, tmp_path):
    t = trained
    args = (t["cfg"], t["vae"], t["dit"], t["enc"], t["stats"])
    p32 = save_bundle(tmp_path / "a.safetensors", *args, dtype=torch.float32)
    p16 = save_bundle(tmp_path / "b.safetensors", *args, dtype=torch.float16)
    assert p16.stat().st_size < 0.6 * p32.stat().st_size
    b = load_bundle(p16)
    assert all(p.dtype == torch.float32 for p in b.dit.parameters())


def test_eval_cli_on_toy_clips(trained, tmp_path):
    from typer.testing import CliRunner

    from worker.cli import app

    t = trained
    path = save_bundle(tmp_path / "b.safetensors", t["cfg"], t["vae"], t["dit"], t["enc"], t["stats"])
    out = tmp_path / "eval.json"
    res = CliRunner().invoke(app, ["train", "eval", "--data", "toy", "--weights", str(path), "--clips", "2",
                                   "--threads", "1", "-o", str(out)])
    assert res.exit_code == 0, res.output
    figures = json.loads(out.read_text())
    assert figures["clips"] == 2 and figures["static_eucd"] > 0 and figures["video_condition"] == "own"
    res = CliRunner().invoke(app, ["train", "eval", "--data", "toy", "--weights", str(path), "--clips", "2",
                                   "--threads", "1", "--video", "none"])
    assert res.exit_code == 2 and "--video" in res.output


def test_video_condition_ablation_swaps_only_the_silhouettes(clips):
    from model.train.evaluate import with_video_condition

    items = clips[:3]
    assert with_video_condition(items, "own") == list(items)
    other = with_video_condition(items, "other")
    blank = with_video_condition(items, "blank")
    for i, (c, o, b) in enumerate(zip(items, other, blank, strict=True)):
        assert torch.equal(o.pooled, items[(i + 1) % 3].pooled) and not torch.equal(o.pooled, c.pooled)
        assert b.pooled.shape == c.pooled.shape and int(b.pooled.max()) == 0
        for x in (o, b):
            assert x.pc is c.pc and x.name == c.name
    with pytest.raises(ValueError):
        with_video_condition(items, "mirrored")
    with pytest.raises(ValueError):
        with_video_condition(items[:1], "other")


#################################################################################
#                           Interim decimation                                  #
#################################################################################


def test_cluster_decimation_fits_the_budget_and_averages_motion():
    from model.train.interim_source import cluster_average, cluster_decimate
    from tests.model.test_networks import grid_faces

    rows, cols = 30, 30
    y, x = np.meshgrid(np.linspace(0, 1, rows), np.linspace(0, 1, cols), indexing="ij")
    rest = np.stack([x, y, 0.1 * np.sin(3 * x)], -1).reshape(-1, 3)
    labels, faces = cluster_decimate(rest, grid_faces(rows, cols), 200)
    m = int(labels.max()) + 1
    assert 50 <= m <= 200 and labels.shape == (rows * cols,)
    assert faces.min() >= 0 and faces.max() < m
    assert np.all((faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2]))
    seq = rest[None] + np.array([[0.5, 0.0, 0.0], [0.0, -1.0, 2.0]])[:, None]  # (2, N, 3) rigid shifts
    avg = cluster_average(seq, labels)
    np.testing.assert_allclose(avg[1] - avg[0], np.broadcast_to([-0.5, -1.0, 2.0], (m, 3)), atol=1e-12)
    for c in (0, m // 2, m - 1):
        np.testing.assert_allclose(avg[0, c], seq[0][labels == c].mean(0))
    same, f2 = cluster_decimate(rest, grid_faces(rows, cols), 5000)  # under the budget: unchanged
    assert np.array_equal(same, np.arange(rows * cols)) and len(f2) == len(grid_faces(rows, cols))


def test_engine_shards_are_read_and_decimated(tmp_path):
    shards = pytest.importorskip("model.data.shards")
    render = pytest.importorskip("model.data.render")
    from model.train.sources import iter_clips
    from tests.model.test_networks import grid_faces

    rows, cols, t, s = 30, 30, 4, 16
    y, x = np.meshgrid(np.linspace(0, 1, rows), np.linspace(0, 1, cols), indexing="ij")
    cond = np.stack([x, y, 0.1 * np.sin(3 * x)], -1).reshape(-1, 3).astype(np.float32)
    seq = (cond[None] + 0.01 * np.arange(t)[:, None, None]).astype(np.float16)
    masks = np.random.default_rng(0).random((t, s, s)).astype(np.float32)
    small_cond = cond[:100]
    samples = [
        shards.Sample(cond, seq, grid_faces(rows, cols).astype(np.int32), render.compress_masks(masks),
                      {"family": "test"}),
        shards.Sample(small_cond, seq[:, :100], grid_faces(10, 10).astype(np.int32),
                      render.compress_masks(masks), {"family": "test"}),
    ]
    (tmp_path / "val").mkdir()
    _write_shard(shards, tmp_path / "val" / shards.shard_name(0), samples, t, s)
    clips = list(iter_clips(str(tmp_path), "val"))
    assert len(clips) == 2
    big, small_clip = clips
    assert big.cond.shape[0] <= 600 and big.seq.shape == (t, big.cond.shape[0], 3)
    np.testing.assert_allclose(big.seq[1] - big.seq[0], 0.01, atol=1e-3)  # the averaged motion
    assert np.array_equal(small_clip.cond, small_cond) and small_clip.faces.shape == (len(grid_faces(10, 10)), 3)
    np.testing.assert_allclose(small_clip.silhouettes, masks, atol=0.5 / 255 + 1e-6)
    assert len(list(iter_clips(str(tmp_path), "val", limit=1))) == 1


def _write_shard(shards, path, samples, t, s):
    """The engine's shard layout (model/data/shards.py docstring), written here independently."""
    from safetensors.numpy import save_file

    def offsets(sizes):
        return np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)

    tensors = {
        "cond": np.concatenate([x.cond.astype(np.float32) for x in samples]),
        "seq": np.concatenate([np.ascontiguousarray(x.seq.transpose(1, 0, 2)) for x in samples]),
        "faces": np.concatenate([x.faces for x in samples]),
        "masks": np.frombuffer(b"".join(x.masks for x in samples), dtype=np.uint8).copy(),
        "vertex_offsets": offsets([x.cond.shape[0] for x in samples]),
        "face_offsets": offsets([x.faces.shape[0] for x in samples]),
        "mask_offsets": offsets([len(x.masks) for x in samples]),
    }
    header = {"format": shards.FORMAT, "n_frames": t, "size": s, "count": len(samples),
              "samples": [x.meta for x in samples]}
    save_file(tensors, str(path), metadata={"rdmesh": json.dumps(header)})


def test_prepared_cache_is_reused_and_extended(tmp_path):
    from model.train.sources import TOY_VAL_OFFSET, prepared_split

    cfg = tiny_config()
    two = prepared_split("toy", "val", cfg, 2, tmp_path, limit=2, progress=False)
    again = prepared_split("not-read-when-cached", "val", cfg, 2, tmp_path, limit=2, progress=False)
    assert [c.name for c in again] == [c.name for c in two] == [f"toy{TOY_VAL_OFFSET + i}" for i in range(2)]
    three = prepared_split("toy", "val", cfg, 2, tmp_path, limit=3, progress=False)
    assert [c.name for c in three] == [f"toy{TOY_VAL_OFFSET + i}" for i in range(3)]
    assert torch.equal(three[0].pc, two[0].pc)
    assert len(prepared_split("toy", "val", cfg, 2, tmp_path, progress=False)) == 3


def test_warm_start_from_a_bundle(trained, clips, tmp_path):
    t = trained
    path = save_bundle(tmp_path / "b.safetensors", t["cfg"], t["vae"], t["dit"], t["enc"], t["stats"],
                       dtype=torch.float32)
    vae = train_vae(t["cfg"], clips[:4], clips[4:], tmp_path / "v", VAETrainConfig(steps=0, init_from=str(path)),
                    progress=False)
    torch.testing.assert_close(_params(vae), _params(t["vae"]), rtol=0, atol=0)
    tc = dataclasses.replace(t["tc"], steps=0, init_from=str(path))
    dit, enc = train_dit(t["cfg"], t["enc_cfg"], t["vae"], t["stats"], t["lat"][:4], clips[:4], t["lat"][4:],
                         clips[4:], tmp_path / "d", tc, progress=False)
    torch.testing.assert_close(_params(dit), _params(t["dit"]), rtol=0, atol=0)
    torch.testing.assert_close(_params(enc), _params(t["enc"]), rtol=0, atol=0)


#################################################################################
#                               Warm starts                                     #
#################################################################################


def test_dit_warm_start_is_validated_and_kept_when_not_beaten(trained, clips, tmp_path):
    """init_from loads the bundle's DiT + encoder, validates them at step 0 and keeps them as the best."""
    t = trained
    path = save_bundle(tmp_path / "b.safetensors", t["cfg"], t["vae"], t["dit"], t["enc"], t["stats"],
                       dtype=torch.float32)
    run = tmp_path / "warm"
    tc = dataclasses.replace(t["tc"], steps=0, init_from=str(path))
    args = (t["cfg"], t["enc_cfg"], t["vae"], t["stats"], t["lat"][:4], clips[:4], t["lat"][4:], clips[4:], run)
    dit, enc = train_dit(*args, tc, progress=False)
    vals = [r for r in read_jsonl(run / "dit_log.jsonl") if r["kind"] == "val"]
    assert [r["step"] for r in vals] == [0]
    for k, v in t["dit"].state_dict().items():
        assert torch.equal(dit.state_dict()[k], v), k
    assert load_checkpoint(run / "dit_best.pt")["step"] == 0


def test_vae_cli_passes_init_from_and_posterior_choice(tmp_path):
    """`rdmesh train vae --init-from B --no-sample-posterior` warm-starts from B (found once ignored)."""
    from typer.testing import CliRunner

    from model.train.pipeline import run_config
    from worker.cli import app
    from worker.pipeline import BUNDLED_WEIGHTS

    run = tmp_path / "run"
    run_config(run)  # the small preset: the bundled weights' architecture
    res = CliRunner().invoke(app, ["train", "vae", "--data", "toy", "--run", str(run), "--steps", "0",
                                   "--init-from", str(BUNDLED_WEIGHTS), "--no-sample-posterior",
                                   "--train-clips", "1", "--val-clips", "1", "--threads", "1"])
    assert res.exit_code == 0, res.output
    log = read_jsonl(run / "vae_log.jsonl")
    start = next(r for r in log if r["kind"] == "start")
    assert start["train"]["init_from"] == str(BUNDLED_WEIGHTS) and start["train"]["sample_posterior"] is False
    assert [r["step"] for r in log if r["kind"] == "val"] == [0]
    best = load_checkpoint(run / "vae_best.pt")["model"]
    for k, v in load_bundle(BUNDLED_WEIGHTS).vae.state_dict().items():
        assert torch.equal(best[k], v), k


def test_warm_start_into_an_encoder_with_the_condition_image(trained, clips, tmp_path):
    """A bundle without the condition image warm-starts an encoder with it (the new embeddings at zero, the
    step-0 validation equal to the bundle's); training then moves them, and the bundle, the held-out
    evaluation and the generation all feed the condition meshes' silhouettes."""
    t = trained
    path = save_bundle(tmp_path / "b.safetensors", t["cfg"], t["vae"], t["dit"], t["enc"], t["stats"],
                       dtype=torch.float32)
    enc_cfg = dataclasses.replace(t["enc_cfg"], cond_image=True)
    args = (t["cfg"], enc_cfg, t["vae"], t["stats"], t["lat"][:4], clips[:4], t["lat"][4:], clips[4:])
    tc = dataclasses.replace(t["tc"], steps=4, val_every=4, init_from=str(path))
    dit, enc = train_dit(*args, tmp_path / "c", tc, progress=False)
    ref = train_dit(t["cfg"], t["enc_cfg"], *args[2:], tmp_path / "p", dataclasses.replace(tc, steps=0),
                    progress=False)
    val_c = [r for r in read_jsonl(tmp_path / "c" / "dit_log.jsonl") if r["kind"] == "val"]
    val_p = [r for r in read_jsonl(tmp_path / "p" / "dit_log.jsonl") if r["kind"] == "val"]
    assert val_c[0]["step"] == 0 and val_c[0]["flow_loss"] == pytest.approx(val_p[0]["flow_loss"], abs=1e-6)
    last = load_checkpoint(tmp_path / "c" / "dit_last.pt")["encoder"]
    assert float(last["cond_patch_embed.weight"].abs().max()) > 0  # it learnt from the condition image
    # new_lr_scale: the added embeddings move by that factor more (Adam's step is about lr), the rest alike
    train_dit(*args, tmp_path / "f", dataclasses.replace(tc, new_lr_scale=10.0), progress=False)
    fast = load_checkpoint(tmp_path / "f" / "dit_last.pt")["encoder"]
    ratio = float(fast["cond_patch_embed.weight"].norm() / last["cond_patch_embed.weight"].norm())
    assert 5.0 < ratio < 15.0, ratio
    assert ref[1].cfg.cond_image is False
    out = save_bundle(tmp_path / "c.safetensors", t["cfg"], t["vae"], dit, enc, t["stats"], dtype=torch.float32)
    b = load_bundle(out)
    assert b.video_encoder.cfg.cond_image
    res = evaluate_bundle(b, clips[4:], progress=False)
    assert math.isfinite(res["gen_eucd"]) and res["clips"] == 2
