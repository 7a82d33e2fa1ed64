"""Weights: our safetensors layout (config in the header) and the importer of official checkpoints.

Our layout is one ``.safetensors`` file holding ``vae.*`` and ``dit.*`` state dicts (official key
names after the prefix) and the latent statistics ``stats.*``; the header metadata carries
``format = "rdmesh"``, ``format_version``, the :class:`~model.config.ModelConfig` as JSON (``config``)
and free-form provenance (``source``). Parameters may be stored as float16 / bfloat16 (bundled
weights); buffers always stay float32, and everything loads back as float32.

Official checkpoints are read with ``torch.load(weights_only=True)``; the only class allowed beyond
tensors and containers is ``argparse.Namespace`` (pickled as ``opt`` in the per-epoch VAE files).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from model.config import ModelConfig, from_official_training_config
from model.dit import RDMeshDiT
from model.flow import LatentStats
from model.vae import RDMeshVAE

FORMAT = "rdmesh"
FORMAT_VERSION = "1"
BUNDLED_SMALL = Path(__file__).resolve().parent / "weights" / "small.safetensors"

__all__ = [
    "BUNDLED_SMALL",
    "LoadedModel",
    "OfficialCheckpointError",
    "import_official",
    "load_model",
    "load_official_state_dict",
    "read_config",
    "save_model",
]


class OfficialCheckpointError(ValueError):
    """An official checkpoint directory or file is missing, malformed or does not fit the config."""


#################################################################################
#                              Our safetensors layout                           #
#################################################################################


@dataclass
class LoadedModel:
    """A model config with its networks (eval mode) and latent statistics, as stored."""

    config: ModelConfig
    vae: RDMeshVAE | None
    dit: RDMeshDiT | None
    stats: LatentStats | None
    metadata: dict[str, str] = field(default_factory=dict)

    @property
    def cfg(self) -> ModelConfig:
        """Alias of :attr:`config`."""
        return self.config


def _stored(tensor: torch.Tensor, dtype: torch.dtype, is_buffer: bool) -> torch.Tensor:
    t = tensor.detach().to("cpu")
    if not is_buffer and t.is_floating_point():
        t = t.to(dtype)
    return t.contiguous()


def _module_tensors(prefix: str, module: torch.nn.Module, dtype: torch.dtype) -> dict[str, torch.Tensor]:
    buffers = {name for name, _ in module.named_buffers()}
    return {f"{prefix}.{k}": _stored(v, dtype, k in buffers) for k, v in module.state_dict().items()}


def save_model(
    path: str | Path,
    config: ModelConfig,
    vae: RDMeshVAE | None = None,
    dit: RDMeshDiT | None = None,
    stats: LatentStats | None = None,
    *,
    dtype: torch.dtype = torch.float32,
    source: dict[str, Any] | None = None,
) -> Path:
    """Write networks and statistics to one safetensors file, the config in its header."""
    tensors: dict[str, torch.Tensor] = {}
    if vae is not None:
        tensors.update(_module_tensors("vae", vae, dtype))
    if dit is not None:
        tensors.update(_module_tensors("dit", dit, dtype))
    if stats is not None:
        for k, v in stats.to_dict().items():
            tensors[f"stats.{k}"] = torch.tensor(v, dtype=torch.float32)
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": config.to_json(),
        "source": json.dumps(source or {}, sort_keys=True),
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(path), metadata=meta)
    return path


def _read(path: Path) -> tuple[dict[str, str], dict[str, torch.Tensor]]:
    with safe_open(str(path), framework="pt") as f:
        meta = dict(f.metadata() or {})
        tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 - safe_open has no iterator
    return meta, tensors


def read_config(path: str | Path) -> ModelConfig:
    """The ModelConfig stored in a weights file's header (no tensors are read)."""
    with safe_open(str(path), framework="pt") as f:
        meta = dict(f.metadata() or {})
    _check_meta(meta, Path(path))
    return ModelConfig.from_json(meta["config"])


def _check_meta(meta: dict[str, str], path: Path) -> None:
    if meta.get("format") != FORMAT or "config" not in meta:
        raise ValueError(f"{path} is not an rdmesh weights file (header format={meta.get('format')!r})")
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: unsupported rdmesh format version {meta.get('format_version')!r}")


def load_model(path: str | Path, device: str | torch.device = "cpu") -> LoadedModel:
    """Load a weights file written by :func:`save_model`; networks are strict-loaded, float32, eval mode."""
    path = Path(path)
    meta, tensors = _read(path)
    _check_meta(meta, path)
    cfg = ModelConfig.from_json(meta["config"])

    def part(prefix: str) -> dict[str, torch.Tensor]:
        n = len(prefix) + 1
        return {k[n:]: v.float() for k, v in tensors.items() if k.startswith(prefix + ".")}

    vae = dit = stats = None
    if vae_sd := part("vae"):
        vae = RDMeshVAE(cfg.vae)
        vae.load_state_dict(vae_sd, strict=True)
        vae = vae.to(device).eval()
    if dit_sd := part("dit"):
        dit = RDMeshDiT(cfg.dit)
        dit.load_state_dict(dit_sd, strict=True)
        dit = dit.to(device).eval()
    if stats_sd := part("stats"):
        stats = LatentStats.from_dict(stats_sd)
    return LoadedModel(cfg, vae, dit, stats, meta)


#################################################################################
#                            Official checkpoints                               #
#################################################################################


def load_official_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """Read an official ``.pth`` safely and unwrap it the way the release's loaders do.

    ``torch.load(weights_only=True)`` with ``argparse.Namespace`` as the only allow-listed class; a
    dict holding ``model_state_dict`` yields that, anything else is taken as the state dict itself;
    a leading ``module.`` (DataParallel) is stripped from every key that has it.
    """
    path = Path(path)
    if not path.is_file():
        raise OfficialCheckpointError(f"missing official checkpoint {path}")
    try:
        with torch.serialization.safe_globals([argparse.Namespace]):
            obj = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as exc:  # UnpicklingError for disallowed globals, RuntimeError for bad archives
        raise OfficialCheckpointError(f"cannot read {path} safely: {exc}") from exc
    if isinstance(obj, dict) and "model_state_dict" in obj:
        obj = obj["model_state_dict"]
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise OfficialCheckpointError(f"{path} holds no state dict of tensors")
    return {(k[len("module.") :] if k.startswith("module.") else k): v for k, v in obj.items()}


def _strict_load(module: torch.nn.Module, sd: dict[str, torch.Tensor], what: str) -> None:
    own = module.state_dict()
    missing = sorted(set(own) - set(sd))
    unexpected = sorted(set(sd) - set(own))
    wrong = sorted(k for k in set(own) & set(sd) if own[k].shape != sd[k].shape)
    if missing or unexpected or wrong:
        detail = "; ".join(
            f"{name}: {keys[:5]}{' …' if len(keys) > 5 else ''}"
            for name, keys in (("missing", missing), ("unexpected", unexpected), ("shape mismatch", wrong))
            if keys
        )
        raise OfficialCheckpointError(f"{what} does not match the config: {detail}")
    module.load_state_dict({k: v.float() for k, v in sd.items()}, strict=True)


def _find_ckpts(src: Path) -> Path:
    for cand in (src / "ckpts", src):
        if (cand / "rf_model").is_dir():
            return cand
    raise OfficialCheckpointError(f"{src}: no ckpts/rf_model directory (the official layout)")


def import_official(
    src_dir: str | Path,
    out_path: str | Path,
    *,
    rf_exp: str = "rdmeshdit",
    rf_epoch: str = "f",
    num_t: int = -1,
    dtype: torch.dtype = torch.float32,
) -> LoadedModel:
    """Convert an official checkpoint directory (official-format.md §1.1) to our weights file.

    ``src_dir`` is the official repository root (holding ``ckpts/``) or the ``ckpts`` folder itself:
    ``rf_model/<rf_exp>/training_config.json`` and ``rf_epoch_<rf_epoch>.pth``; the VAE experiment and
    epoch named by its ``training_args``, ``dvae/<vae_exp>/dvae_<vae_epoch>.pth``; the statistics
    ``dvae_factors/<vae_exp>_<vae_epoch>.json`` (also found as ``dvae_factor/`` or beside the DiT).
    Every state dict must match the config exactly. Writes ``out_path`` and returns the loaded model.
    """
    ckpts = _find_ckpts(Path(src_dir))
    rf_dir = ckpts / "rf_model" / rf_exp
    cfg_path = rf_dir / "training_config.json"
    if not cfg_path.is_file():
        raise OfficialCheckpointError(f"missing {cfg_path}")
    try:
        training_config = json.loads(cfg_path.read_text())
        args = training_config["training_args"]
        vae_exp, vae_epoch = str(args["vae_exp_dependency"]), str(args["vae_epoch_dependency"])
        config = from_official_training_config(training_config, num_t=num_t)
    except (KeyError, TypeError, json.JSONDecodeError, ValueError) as exc:
        raise OfficialCheckpointError(f"{cfg_path}: {exc}") from exc

    vae_path = ckpts / "dvae" / vae_exp / f"dvae_{vae_epoch}.pth"
    dit_path = rf_dir / f"rf_epoch_{rf_epoch}.pth"
    stats_name = f"{vae_exp}_{vae_epoch}.json"
    stats_candidates = [
        ckpts / "dvae_factors" / stats_name,
        ckpts / "dvae_factor" / stats_name,
        rf_dir / stats_name,
    ]
    stats_path = next((p for p in stats_candidates if p.is_file()), None)
    if stats_path is None:
        raise OfficialCheckpointError(
            f"missing latent statistics {stats_candidates[0]} (required: inference rescales)"
        )

    vae = RDMeshVAE(config.vae)
    _strict_load(vae, load_official_state_dict(vae_path), f"VAE {vae_path}")
    dit = RDMeshDiT(config.dit)
    _strict_load(dit, load_official_state_dict(dit_path), f"DiT {dit_path}")
    try:
        stats = LatentStats.from_json(stats_path)
    except (KeyError, json.JSONDecodeError) as exc:
        raise OfficialCheckpointError(f"{stats_path}: {exc}") from exc
    L, L1 = config.vae.latent_dim, config.vae.latent_dim_x1
    if (stats.f0_mean.numel(), stats.f1_mean.numel(), stats.ft_mean.numel()) != (L, L1, L):
        raise OfficialCheckpointError(f"{stats_path}: statistics widths do not match latents {L}/{L1}/{L}")

    source = {
        "importer": "model.weights.import_official",
        "training_config": str(cfg_path.relative_to(ckpts.parent)),
        "vae": str(vae_path.relative_to(ckpts.parent)),
        "dit": str(dit_path.relative_to(ckpts.parent)),
        "stats": str(stats_path.relative_to(ckpts.parent)),
        "training_args": args,
    }
    save_model(out_path, config, vae.eval(), dit.eval(), stats, dtype=dtype, source=source)
    return LoadedModel(config, vae.eval(), dit.eval(), stats, {"source": json.dumps(source)})
