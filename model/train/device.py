"""Where training runs: the device choice, moving batches there, and bf16 autocast on either kind.

The CPU path is the default and stays exactly as before (nothing is moved, the same random streams);
on a CUDA device the networks, latents and each batch go to the GPU while the random draws stay on
CPU generators (so a run's sampling of clips, noise and flow times is the same sequence whatever the
device), and ``--bf16`` becomes CUDA's bf16 autocast.
"""

from __future__ import annotations

import contextlib
import dataclasses

import torch

from model.layers import NeighbourGraph
from model.train.data import Batch


def resolve_device(name: str | torch.device | None = "cpu") -> torch.device:
    """``"auto"``: the first CUDA device when there is one, else the CPU; otherwise ``torch.device(name)``.

    Asking for CUDA where there is none is an error here, not a silent CPU run. On CUDA, float32 matrix
    products may use TF32.
    """
    if name is None or name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(name)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {name!r} asked for, but torch sees no CUDA device")
        # TF32 tensor cores for the float32 parts (the VAE, the sparse attention's dense products)
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    return dev


def device_name(device: torch.device) -> str:
    """``cpu``, or ``cuda:0 (NVIDIA H100 80GB HBM3)``: what a run's log records."""
    if device.type != "cuda":
        return str(device)
    return f"{device} ({torch.cuda.get_device_name(device)})"


def autocast(enabled: bool, device: torch.device | str = "cpu"):
    """bf16 autocast on the device's kind (``cpu`` or ``cuda``), or nothing."""
    kind = torch.device(device).type
    return torch.autocast(kind, dtype=torch.bfloat16) if enabled else contextlib.nullcontext()


def batch_to(batch: Batch, device: torch.device | str) -> Batch:
    """The batch with every tensor on ``device`` (the same object when it is already there)."""
    device = torch.device(device)
    if batch.pc.device == device:
        return batch
    graph = NeighbourGraph(**{f.name: _to(getattr(batch.graph, f.name), device)
                              for f in dataclasses.fields(batch.graph)})
    return Batch(batch.pc.to(device), batch.valid_mask.to(device), graph, batch.pooled.to(device), batch.names)


def _to(x, device: torch.device):
    return x.to(device) if torch.is_tensor(x) else x
