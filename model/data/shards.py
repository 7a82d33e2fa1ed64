"""Dataset shards: safetensors files of a few hundred samples, deterministic bytes.

One shard ``shard-00000.safetensors`` holds, for its samples concatenated along the vertex axis:

- ``cond`` (ΣN, 3) float32 and ``seq`` (ΣN, T, 3) float16, normalised (dual centre, DESIGN §3);
- ``faces`` (ΣF, 3) int32, indices local to each sample;
- ``masks``: the framed silhouettes of every sample, uint8 levels zlib-compressed, concatenated;
- ``vertex_offsets``, ``face_offsets``, ``mask_offsets`` (n + 1,) int64;

and one metadata entry ``rdmesh`` (JSON, sorted keys): format, frame count T, silhouette size S and
per-sample metadata (family, kind, motion, condition kind, jump and motion magnitudes, yaw, ...).
A single metadata key keeps the header's bytes independent of map ordering, so the same samples
always give the same file.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from safetensors import safe_open
from safetensors.numpy import save

__all__ = ["FORMAT", "Sample", "read_shard_header", "read_sample", "shard_name", "write_shard"]

FORMAT = "rdmesh-synth-v1"


@dataclass
class Sample:
    """A rendered sample, ready to store."""

    cond: np.ndarray  # (N, 3) float32
    seq: np.ndarray  # (T, N, 3) float16
    faces: np.ndarray  # (F, 3) int32
    masks: bytes  # compressed (T, S, S) silhouettes (model.data.render.compress_masks)
    meta: dict[str, Any]


def shard_name(index: int) -> str:
    return f"shard-{index:05d}.safetensors"


def write_shard(
    path: Path, samples: list[Sample], n_frames: int, size: int, extra: dict[str, Any] | None = None
) -> None:
    """Write ``samples`` to ``path`` atomically (a temporary file renamed into place)."""
    nv = [s.cond.shape[0] for s in samples]
    nf = [s.faces.shape[0] for s in samples]
    nm = [len(s.masks) for s in samples]
    tensors = {
        "cond": np.concatenate([s.cond.astype(np.float32) for s in samples]),
        "seq": np.concatenate([np.ascontiguousarray(s.seq.astype(np.float16).transpose(1, 0, 2)) for s in samples]),
        "faces": np.concatenate([s.faces.astype(np.int32) for s in samples]),
        "masks": np.frombuffer(b"".join(x.masks for x in samples), dtype=np.uint8).copy(),
        "vertex_offsets": np.concatenate([[0], np.cumsum(nv)]).astype(np.int64),
        "face_offsets": np.concatenate([[0], np.cumsum(nf)]).astype(np.int64),
        "mask_offsets": np.concatenate([[0], np.cumsum(nm)]).astype(np.int64),
    }
    header = {"format": FORMAT, "n_frames": int(n_frames), "size": int(size), "count": len(samples),
              "samples": [s.meta for s in samples], **(extra or {})}
    blob = save(tensors, metadata={"rdmesh": json.dumps(header, sort_keys=True, separators=(",", ":"))})
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(blob)
    os.replace(tmp, path)


def read_shard_header(path: Path) -> dict[str, Any]:
    """The ``rdmesh`` metadata of a shard (raises on a truncated or foreign file)."""
    with safe_open(str(path), framework="numpy") as f:
        meta = f.metadata() or {}
        header = json.loads(meta["rdmesh"])
        header["vertex_offsets"] = f.get_tensor("vertex_offsets")
        header["face_offsets"] = f.get_tensor("face_offsets")
        header["mask_offsets"] = f.get_tensor("mask_offsets")
    if header.get("format") != FORMAT:
        raise ValueError(f"{path.name}: not a {FORMAT} shard")
    return header


def read_sample(handle: Any, header: dict[str, Any], i: int) -> dict[str, Any]:
    """Sample ``i`` of an open shard (``safe_open`` handle) -> numpy arrays (masks still compressed)."""
    v0, v1 = (int(x) for x in header["vertex_offsets"][i:i + 2])
    f0, f1 = (int(x) for x in header["face_offsets"][i:i + 2])
    m0, m1 = (int(x) for x in header["mask_offsets"][i:i + 2])
    return {
        "cond": handle.get_slice("cond")[v0:v1],
        "seq": np.ascontiguousarray(handle.get_slice("seq")[v0:v1].transpose(1, 0, 2)),
        "faces": handle.get_slice("faces")[f0:f1],
        "masks": handle.get_slice("masks")[m0:m1].tobytes(),
        "meta": header["samples"][i],
    }
