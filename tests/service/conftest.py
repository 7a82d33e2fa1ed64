"""Fixtures of the service tests: model weights, tiny inputs, and the real-process stacks."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.service.stack import REDIS_SERVER, Stack

REPO = Path(__file__).resolve().parents[2]
BUNDLED_WEIGHTS = REPO / "model" / "weights" / "small.safetensors"


@pytest.fixture(scope="session")
def model_weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The model bundle the workers load: the trained one when it is in the repository, else an UNTRAINED one.

    The untrained bundle holds the real ``small`` networks (VAE, DiT, silhouette video encoder) with
    their random initialisation under a fixed seed and identity latent statistics, written in the
    bundle format the workers read. The service tests check the job lifecycle (queueing,
    progress, outputs, failures, cancellation, recovery), not animation quality, so either serves.
    """
    if BUNDLED_WEIGHTS.is_file():
        return BUNDLED_WEIGHTS
    import torch

    from model.config import preset
    from model.dit import RDMeshDiT
    from model.flow import LatentStats
    from model.train.bundle import save_bundle
    from model.vae import RDMeshVAE
    from model.video import SilhouetteEncoder, silhouette_encoder_config

    torch.manual_seed(0)
    cfg = preset("small")
    path = tmp_path_factory.mktemp("weights") / "untrained_small.safetensors"
    save_bundle(
        path,
        cfg,
        RDMeshVAE(cfg.vae),
        RDMeshDiT(cfg.dit),
        SilhouetteEncoder(silhouette_encoder_config(cfg)),
        LatentStats.identity(cfg.vae.latent_dim, cfg.vae.latent_dim_x1),
        source={"untrained": True, "seed": 0},
    )
    return path


@pytest.fixture(scope="session")
def tiny_inputs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A 100-vertex grid mesh and a 16-frame 64×64 video of a moving disc: a job of about a second."""
    from worker.rqworker import write_sample_inputs

    return write_sample_inputs(tmp_path_factory.mktemp("tiny"), side=10, frames=16, size=64)


def _need_redis() -> None:
    if not Path(REDIS_SERVER).exists():
        pytest.skip(f"{REDIS_SERVER} is not installed")


@pytest.fixture
def make_stack(tmp_path: Path, model_weights: Path) -> Iterator:
    """Factory of :class:`Stack`s (closed at the end of the test)."""
    _need_redis()
    stacks: list[Stack] = []

    def make(**settings: object) -> Stack:
        s = Stack(tmp_path / f"stack{len(stacks)}", model_weights, **settings)
        stacks.append(s)
        return s

    yield make
    for s in stacks:
        s.close()
