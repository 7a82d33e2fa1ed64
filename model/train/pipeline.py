"""The training stages wired together for one run directory (what ``rdmesh train …`` calls).

``run/`` holds: ``prepared_{train,val}.pt`` (cached prepared clips), ``vae_*.pt`` / ``vae_log.jsonl``,
``latents.pt`` (posterior-mean latents of both splits and their statistics), ``dit_*.pt`` /
``dit_log.jsonl`` and ``eval.json``. Every stage resumes or reuses what an earlier call left.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch

from model.config import ModelConfig, preset
from model.flow import LatentStats
from model.train.bundle import save_bundle
from model.train.checkpoint import load_checkpoint, read_jsonl
from model.train.data import PreparedClip
from model.train.device import resolve_device
from model.train.dit_trainer import DiTTrainConfig, train_dit
from model.train.latents import extract_latents, latent_stats
from model.train.sources import prepared_split
from model.train.vae_trainer import VAETrainConfig, train_vae
from model.vae import RDMeshVAE
from model.video import SilhouetteEncoder, SilhouetteEncoderConfig, silhouette_encoder_config


def run_config(run: Path, preset_name: str | None = None) -> tuple[ModelConfig, SilhouetteEncoderConfig]:
    """The model and encoder configs of a run: the preset's (``small`` unless named), stored on first use.

    A run keeps the preset it started with: naming another one for an existing run is an error.
    """
    path = run / "config.json"
    if path.is_file():
        d = json.loads(path.read_text())
        cfg = ModelConfig.from_dict(d["model"])
        if preset_name is not None and preset_name != cfg.name:
            raise ValueError(f"{run} was started with preset {cfg.name!r}, not {preset_name!r}: use another --run")
        return cfg, SilhouetteEncoderConfig(**d["video"])
    cfg = preset(preset_name or "small")
    enc = silhouette_encoder_config(cfg)
    run.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"model": cfg.to_dict(), "video": json.loads(enc.to_json())}, indent=1))
    return cfg, enc


def load_splits(
    run: Path, data: str, cfg: ModelConfig, enc: SilhouetteEncoderConfig,
    n_train: int | None, n_val: int | None, progress: bool = True,
) -> tuple[list[PreparedClip], list[PreparedClip]]:
    train = prepared_split(data, "train", cfg, enc.pool, run, n_train, progress)
    val = prepared_split(data, "val", cfg, enc.pool, run, n_val, progress)
    return train, val


def load_vae(run: Path, cfg: ModelConfig) -> RDMeshVAE:
    """The best VAE of a run (else its last state)."""
    for name in ("vae_best.pt", "vae_last.pt"):
        if (run / name).is_file():
            vae = RDMeshVAE(cfg.vae)
            vae.load_state_dict(load_checkpoint(run / name)["model"])
            return vae.eval()
    raise FileNotFoundError(f"{run} has no VAE checkpoint: run `rdmesh train vae` first")


def stage_vae(run: Path, data: str, tc: VAETrainConfig, n_train=None, n_val=None, progress=True,
              preset_name: str | None = None) -> RDMeshVAE:
    cfg, enc = run_config(run, preset_name)
    train, val = load_splits(run, data, cfg, enc, n_train, n_val, progress)
    return train_vae(cfg, train, val, run, tc, progress)


def stage_latents(run: Path, data: str, n_train=None, n_val=None, progress=True,
                  stats_from: Path | None = None, device: str = "cpu") -> Path:
    """Extract latents of both splits with the best VAE and write ``latents.pt`` with their statistics.

    ``stats_from``: take the statistics from this bundle instead of the training latents, so a DiT
    warm-started from the bundle keeps the latent scaling it was trained with when the data mix changes.
    ``device``: where the VAE encodes (the latents are stored on the CPU either way).
    """
    cfg, enc = run_config(run)
    train, val = load_splits(run, data, cfg, enc, n_train, n_val, progress)
    vae = load_vae(run, cfg).to(resolve_device(device))
    t0 = time.perf_counter()
    lat_train = extract_latents(vae, cfg, train)
    lat_val = extract_latents(vae, cfg, val)
    if stats_from is not None:
        from model.weights import load_model

        stats = load_model(stats_from).stats
        if stats is None:
            raise ValueError(f"{stats_from} holds no latent statistics")
    else:
        stats = latent_stats(lat_train, cfg)
    out = run / "latents.pt"
    torch.save({"train": lat_train, "val": lat_val, "stats": stats.to_dict(),
                "seconds": time.perf_counter() - t0}, str(out))
    return out


def stage_dit(run: Path, data: str, tc: DiTTrainConfig, n_train=None, n_val=None, progress=True):
    cfg, enc = run_config(run)
    train, val = load_splits(run, data, cfg, enc, n_train, n_val, progress)
    vae = load_vae(run, cfg)
    lat = torch.load(str(run / "latents.pt"), weights_only=True)
    stats = LatentStats.from_dict(lat["stats"])
    return train_dit(cfg, enc, vae, stats, lat["train"][: len(train)], train, lat["val"][: len(val)], val,
                     run, tc, progress)


def stage_bundle(run: Path, out: Path, dtype: torch.dtype = torch.float16, dit: str = "best") -> Path:
    """Bundle the run's best VAE, its best (or ``dit="last"``: last) DiT + encoder and statistics."""
    cfg, enc_cfg = run_config(run)
    vae = load_vae(run, cfg)
    name = "dit_best.pt" if dit == "best" and (run / "dit_best.pt").is_file() else "dit_last.pt"
    st = load_checkpoint(run / name)
    from model.dit import RDMeshDiT

    net = RDMeshDiT(cfg.dit)
    net.load_state_dict(st["dit"])
    encoder = SilhouetteEncoder(enc_cfg)
    encoder.load_state_dict(st["encoder"])
    stats = LatentStats.from_dict(torch.load(str(run / "latents.pt"), weights_only=True)["stats"])
    vae_log, dit_log = read_jsonl(run / "vae_log.jsonl"), read_jsonl(run / "dit_log.jsonl")

    def last(log, kind):
        recs = [r for r in log if r["kind"] == kind]
        return recs[-1] if recs else {}

    source = {
        "trainer": "model.train (rdmesh train)",
        "vae_checkpoint": "vae_best.pt" if (run / "vae_best.pt").is_file() else "vae_last.pt",
        "vae_steps": last(vae_log, "train").get("step"),
        "vae_train_seconds": last(vae_log, "train").get("elapsed_s"),
        "vae_val": load_checkpoint(run / "vae_best.pt")["val"] if (run / "vae_best.pt").is_file() else None,
        "vae_last_val": last(vae_log, "val"),
        "dit_checkpoint": name,
        "dit_step": st.get("step"),
        "dit_steps": last(dit_log, "train").get("step"),
        "dit_train_seconds": last(dit_log, "train").get("elapsed_s"),
        "dit_val": st.get("val"),
    }
    return save_bundle(out, cfg, vae, net.eval(), encoder.eval(), stats, dtype=dtype, source=source)
