"""A torch ``Dataset`` over the engine's shards and a collate that pads vertices with validity masks."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import safe_open

from model.data.render import decompress_masks
from model.data.shards import read_sample, read_shard_header
from model.dmesh import pad_faces, pad_vertices

__all__ = ["ShardDataset", "collate"]


class ShardDataset(torch.utils.data.Dataset):
    """Every sample of every ``shard-*.safetensors`` under ``root`` (sorted), decoded to float32 tensors.

    An item: ``cond`` (N, 3), ``seq`` (T, N, 3), ``faces`` (F, 3) int64, ``silhouettes`` (T, S, S) in
    [0, 1], ``meta`` (dict). Coordinates are the stored dual-centre normalised ones.
    """

    def __init__(self, root: str | Path) -> None:
        self.paths = sorted(Path(root).glob("shard-*.safetensors"))
        if not self.paths:
            raise FileNotFoundError(f"no shard-*.safetensors in {root}")
        self.headers = [read_shard_header(p) for p in self.paths]
        self.index = [(s, i) for s, h in enumerate(self.headers) for i in range(h["count"])]
        self._handles: dict[int, Any] = {}

    def __len__(self) -> int:
        return len(self.index)

    def _handle(self, s: int) -> Any:
        if s not in self._handles:
            self._handles[s] = safe_open(str(self.paths[s]), framework="numpy")
        return self._handles[s]

    def __getitem__(self, idx: int) -> dict[str, Any]:
        s, i = self.index[idx]
        h = self.headers[s]
        raw = read_sample(self._handle(s), h, i)
        T, S = h["n_frames"], h["size"]
        return {
            "cond": torch.from_numpy(np.asarray(raw["cond"], dtype=np.float32)),
            "seq": torch.from_numpy(np.asarray(raw["seq"], dtype=np.float32)),
            "faces": torch.from_numpy(np.asarray(raw["faces"], dtype=np.int64)),
            "silhouettes": torch.from_numpy(decompress_masks(raw["masks"], (T, S, S))),
            "meta": raw["meta"],
        }

    def __getstate__(self) -> dict[str, Any]:  # handles do not cross into DataLoader workers
        d = dict(self.__dict__)
        d["_handles"] = {}
        return d


def collate(batch: list[dict[str, Any]]) -> dict[str, Any]:
    """Pad to the largest mesh of the batch.

    Returns ``cond`` (B, N, 3), ``seq`` (B, T, N, 3), ``vertex_mask`` (B, N) bool (True on real
    vertices; padding is zero), ``faces`` (B, F, 3) padded with -1, ``n_vertices`` (B,),
    ``silhouettes`` (B, T, S, S) and ``meta`` (list).
    """
    cond, mask = pad_vertices([b["cond"] for b in batch])
    seq, _ = pad_vertices([b["seq"] for b in batch])
    return {
        "cond": cond,
        "seq": seq,
        "vertex_mask": mask,
        "faces": pad_faces([b["faces"] for b in batch]),
        "n_vertices": torch.tensor([b["cond"].shape[0] for b in batch]),
        "silhouettes": torch.stack([b["silhouettes"] for b in batch]),
        "meta": [b["meta"] for b in batch],
    }
