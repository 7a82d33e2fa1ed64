"""The ``official`` preset's model: the released R-DMesh checkpoints plus Wan2.2-TI2V-5B, from local paths.

Settings (environment variables, the same ``RDMESH_`` namespace as the worker's other settings):

- ``RDMESH_OFFICIAL_CHECKPOINTS``: the official checkpoint directory (the repository root holding
  ``ckpts/``, or ``ckpts/`` itself; official-format.md §1.1) **or** a file written by
  ``rdmesh import-official`` (or a folder holding just that one file). The ``--weights`` option /
  ``RDMESH_WEIGHTS`` of a worker whose preset is ``official`` is taken instead when given.
- ``RDMESH_WAN_DIR``: the diffusers-format Wan2.2-TI2V-5B folder (``transformer/``, ``vae/``).
- ``RDMESH_WAN_BLOCK``: the Wan block whose output conditions the DiT (default 10 = ``layer_10``).
- ``RDMESH_WAN_ARCH``: optional JSON file ``{"transformer": {...}, "vae": {...}}`` with the diffusers
  arguments the folder must have (default: Wan2.2-TI2V-5B, ``model.video.wan``); for other Wan sizes
  and for the tests' tiny model.

Nothing is downloaded: the Wan models load with ``HF_HUB_OFFLINE=1`` from the folder.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass
from pathlib import Path

from worker.errors import InvalidParameters


@dataclass(frozen=True)
class OfficialPaths:
    """Where the official preset's files are."""

    checkpoints: Path | None
    wan_dir: Path | None
    block: int = 10
    arch: Path | None = None

    @classmethod
    def from_env(cls, weights: str | Path | None = None) -> OfficialPaths:
        ck = weights or os.environ.get("RDMESH_OFFICIAL_CHECKPOINTS") or None
        wan = os.environ.get("RDMESH_WAN_DIR") or None
        return cls(
            checkpoints=Path(ck) if ck else None,
            wan_dir=Path(wan) if wan else None,
            block=int(os.environ.get("RDMESH_WAN_BLOCK", "10")),
            arch=Path(os.environ["RDMESH_WAN_ARCH"]) if os.environ.get("RDMESH_WAN_ARCH") else None,
        )


def load_official_checkpoints(path: str | Path):  # -> model.weights.LoadedModel
    """The released VAE, DiT and latent statistics from an official directory or an imported file.

    For a directory the DiT's video width is read from its ``dit_proj`` weight (3072 per Wan layer
    for the release), so the check against the Wan model is a width comparison, not an assumption.
    """
    from model.config import from_official_training_config
    from model.dit import RDMeshDiT
    from model.flow import LatentStats
    from model.vae import RDMeshVAE
    from model.weights import LoadedModel, OfficialCheckpointError, load_model, load_official_state_dict

    path = Path(path)
    if path.is_file():
        return load_model(path)
    ckpts = next((c for c in (path / "ckpts", path) if (c / "rf_model").is_dir()), None)
    imported = sorted(path.glob("*.safetensors")) if path.is_dir() else []
    if ckpts is None and len(imported) == 1:  # a folder holding one `rdmesh import-official` file
        return load_model(imported[0])
    if ckpts is None:
        raise OfficialCheckpointError(
            f"{path}: no ckpts/rf_model directory (the official layout) and not one imported .safetensors file"
        )
    rf_dir = ckpts / "rf_model" / "rdmeshdit"
    cfg_path = rf_dir / "training_config.json"
    try:
        training_config = json.loads(cfg_path.read_text())
        args = training_config["training_args"]
        vae_exp, vae_epoch = str(args["vae_exp_dependency"]), str(args["vae_epoch_dependency"])
        cfg = from_official_training_config(training_config)
    except (OSError, KeyError, TypeError, ValueError) as exc:
        raise OfficialCheckpointError(f"{cfg_path}: {exc}") from exc
    vae_sd = load_official_state_dict(ckpts / "dvae" / vae_exp / f"dvae_{vae_epoch}.pth")
    dit_sd = load_official_state_dict(rf_dir / "rf_epoch_f.pth")
    if "dit_proj.weight" not in dit_sd:
        raise OfficialCheckpointError(f"{rf_dir / 'rf_epoch_f.pth'}: no dit_proj.weight")
    video_dim = int(dit_sd["dit_proj.weight"].shape[1]) // cfg.dit.dit_layers
    cfg = dataclasses.replace(cfg, dit=dataclasses.replace(cfg.dit, video_dim=video_dim))
    name = f"{vae_exp}_{vae_epoch}.json"
    stats_path = next(
        (p for p in (ckpts / "dvae_factors" / name, ckpts / "dvae_factor" / name, rf_dir / name) if p.is_file()), None
    )
    if stats_path is None:
        raise OfficialCheckpointError(f"missing latent statistics {ckpts / 'dvae_factors' / name}")
    vae, dit = RDMeshVAE(cfg.vae), RDMeshDiT(cfg.dit)
    for module, sd, what in ((vae, vae_sd, "VAE"), (dit, dit_sd, "DiT")):
        try:
            module.load_state_dict({k: v.float() for k, v in sd.items()}, strict=True)
        except RuntimeError as exc:
            raise OfficialCheckpointError(f"{what} checkpoint does not match {cfg_path}: {exc}") from exc
    return LoadedModel(cfg, vae.eval(), dit.eval(), LatentStats.from_json(stats_path))


def official_runner(device: str = "cpu", weights: str | Path | None = None, paths: OfficialPaths | None = None):
    """A :class:`worker.runner.ModelRunner` for the ``official`` preset (checkpoints + Wan features)."""
    from model.video.wan import WanUnavailable, WanVideoEncoder, load_wan
    from model.weights import OfficialCheckpointError
    from worker.runner import ModelRunner

    paths = paths or OfficialPaths.from_env(weights)
    if paths.checkpoints is None or paths.wan_dir is None:
        raise InvalidParameters(
            "preset_unavailable",
            "preset 'official' needs RDMESH_OFFICIAL_CHECKPOINTS (or --weights) and RDMESH_WAN_DIR set "
            "to local directories (docs/official-path.md)",
        )
    try:
        loaded = load_official_checkpoints(paths.checkpoints)
        arch = json.loads(paths.arch.read_text()) if paths.arch is not None else {}
        wan = load_wan(
            paths.wan_dir, device=device, transformer_config=arch.get("transformer"), vae_config=arch.get("vae")
        )
    except (OfficialCheckpointError, WanUnavailable, OSError, ValueError) as exc:
        raise InvalidParameters("weights_missing", f"official preset: {exc}") from None
    cfg = loaded.config
    if cfg.video_encoder != "wan":
        raise InvalidParameters("weights_missing", f"{paths.checkpoints}: not an official-preset model")
    encoder = WanVideoEncoder(wan, num_frames=cfg.T, size=cfg.image_size, block=paths.block)
    if encoder.width * cfg.dit.dit_layers != cfg.dit.video_channels:
        raise InvalidParameters(
            "weights_missing",
            f"the DiT expects {cfg.dit.video_channels}-wide video features, the Wan model gives {encoder.width}",
        )
    vae, dit = loaded.vae.to(device), loaded.dit.to(device)  # type: ignore[union-attr]
    return ModelRunner(cfg, vae, dit, encoder, loaded.stats, device)  # type: ignore[arg-type]


__all__ = ["OfficialPaths", "load_official_checkpoints", "official_runner"]
