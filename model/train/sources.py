"""Where training clips come from, and a cache of prepared clips per run.

A data spec is ``toy`` / ``toy:SEED`` (the toy tubes of :func:`model.train.data.toy_clip`, for smoke
runs and tests), ``interim`` (clips from the data engine's subject and motion generators,
:mod:`model.train.interim_source`; splits ``train`` / ``val`` / ``test`` on disjoint seeds) or a
directory written by ``rdmesh data generate`` (the synthetic data engine's shards).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from model.config import ModelConfig
from model.train.data import Clip, PreparedClip, prepare_clip, toy_clip

TOY_VAL_OFFSET = 1_000_000  # toy validation seeds never meet training seeds
INTERIM_OFFSETS = (1_000_000, 2_000_000)  # interim val / test seeds
ENGINE_MAX_VERTICES = 600  # shard clips above this are decimated for CPU training


def iter_clips(
    spec: str, split: str, limit: int | None = None, frames: int = 64, image_size: int = 128, start: int = 0
) -> Iterator[Clip]:
    """Clips ``start``, ``start+1``, … (up to index ``limit``) of ``split`` from a data spec; toy and
    interim clips are made with ``frames`` frames of ``image_size``² silhouettes."""
    if spec == "toy" or spec.startswith("toy:"):
        base = int(spec.split(":", 1)[1]) if ":" in spec else 0
        n = 64 if limit is None else limit
        off = TOY_VAL_OFFSET if split == "val" else 0
        for i in range(start, n):
            yield toy_clip(base + off + i, frames=frames, image_size=image_size)
        return
    if spec == "interim" or spec.startswith("interim:"):
        from model.train.interim_source import interim_clip

        base = int(spec.split(":", 1)[1]) if ":" in spec else 0
        off = {"train": 0, "val": INTERIM_OFFSETS[0], "test": INTERIM_OFFSETS[1]}[split]
        for i in range(start, 256 if limit is None else limit):
            yield interim_clip(base + off + i, frames=frames, image_size=image_size)
        return
    yield from _engine_clips(Path(spec), split, limit, start)


def _shard_paths(root: Path, split: str) -> list[Path]:
    """Shards of ``root/<split>/``, else of ``root`` itself: a flat dataset directory is taken whole as
    whichever split is asked for (pass a separately generated directory for held-out evaluation)."""
    for d in (root / split, root):
        paths = sorted(d.glob("shard-*.safetensors"))
        if paths:
            return paths
    raise FileNotFoundError(f"no shard-*.safetensors under {root / split} or {root}")


def _engine_clips(
    root: Path, split: str, limit: int | None, start: int = 0, max_vertices: int = ENGINE_MAX_VERTICES
) -> Iterator[Clip]:
    """Clips of the synthetic data engine's shards (``root/<split>/shard-*.safetensors``, else ``root``),
    decimated by vertex clustering on the condition mesh when larger than ``max_vertices``."""
    from safetensors import safe_open

    from model.data.render import decompress_masks
    from model.data.shards import read_sample, read_shard_header
    from model.train.interim_source import cluster_average, cluster_decimate

    k = 0
    for path in _shard_paths(root, split):
        header = read_shard_header(path)
        shape = (int(header["n_frames"]), int(header["size"]), int(header["size"]))
        with safe_open(str(path), framework="numpy") as f:
            for i in range(int(header["count"])):
                if limit is not None and k >= limit:
                    return
                if k < start:
                    k += 1
                    continue
                c = read_sample(f, header, i)
                cond, seq = np.asarray(c["cond"], np.float32), np.asarray(c["seq"], np.float32)
                faces = np.asarray(c["faces"], np.int64)
                if cond.shape[0] > max_vertices:
                    labels, faces = cluster_decimate(cond, faces, max_vertices)
                    cond = cluster_average(cond, labels).astype(np.float32)
                    seq = cluster_average(seq, labels).astype(np.float32)
                meta = c.get("meta", {})
                name = f"{path.stem}/{i}:{meta.get('family', '')}/{meta.get('kind', '')}/{meta.get('motion', '')}"
                yield Clip(cond=cond, seq=seq, faces=faces, silhouettes=decompress_masks(c["masks"], shape),
                           name=name)
                k += 1


def _pack(items: list[PreparedClip]) -> dict:
    return {
        "pc": [it.pc for it in items],
        "faces": [torch.from_numpy(it.faces) for it in items],
        "nbr_index": [it.nbr_index for it in items],
        "nbr_weight": [it.nbr_weight for it in items],
        "pooled": [it.pooled for it in items],
        "names": [it.name for it in items],
    }


def _unpack(d: dict) -> list[PreparedClip]:
    return [
        PreparedClip(pc, f.numpy(), i, w, p, n)
        for pc, f, i, w, p, n in zip(d["pc"], d["faces"], d["nbr_index"], d["nbr_weight"], d["pooled"],
                                     d["names"], strict=True)
    ]


def _prepare_range(spec: str, split: str, cfg: ModelConfig, pool: int, start: int, stop: int) -> list[PreparedClip]:
    """Clips ``start`` … ``stop − 1`` of a split, prepared (one worker's share of :func:`prepared_split`)."""
    torch.set_num_threads(1)
    return [prepare_clip(c, cfg, pool) for c in iter_clips(spec, split, stop, cfg.T, cfg.image_size, start=start)]


def prepared_split(
    spec: str, split: str, cfg: ModelConfig, pool: int, cache_dir: str | Path | None = None,
    limit: int | None = None, progress: bool = True, jobs: int = 1,
) -> list[PreparedClip]:
    """Prepared clips of a split, cached as ``<cache_dir>/prepared_<split>.pt``.

    A cache holding fewer clips than ``limit`` is extended with the split's next clips (the clips of a
    split are a fixed sequence), so a later stage may ask for more data than an earlier one. ``jobs`` > 1
    (with a ``limit``) prepares contiguous ranges in that many processes, the same clips in the same order:
    the preparation is single-threaded NumPy, ~40 clips/s per core, which is a minute of a 10-minute GPU run
    for 3,000 clips on one core.
    """
    cache = None if cache_dir is None else Path(cache_dir) / f"prepared_{split}.pt"
    items: list[PreparedClip] = []
    if cache is not None and cache.is_file():
        items = _unpack(torch.load(str(cache), weights_only=True))
        if limit is None or len(items) >= limit:
            return items if limit is None else items[:limit]
    if jobs > 1 and limit is not None and limit - len(items) > jobs:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        edges = np.linspace(len(items), limit, jobs + 1).round().astype(int)
        with ProcessPoolExecutor(jobs, mp_context=mp.get_context("spawn")) as ex:
            futures = [ex.submit(_prepare_range, spec, split, cfg, pool, int(a), int(b))
                       for a, b in zip(edges[:-1], edges[1:], strict=True)]
            for f in tqdm(futures, desc=f"prepare {split} ({jobs} jobs)", disable=not progress):
                items += f.result()
    else:
        clips = iter_clips(spec, split, limit, cfg.T, cfg.image_size, start=len(items))
        items += [prepare_clip(c, cfg, pool) for c in tqdm(clips, desc=f"prepare {split}", disable=not progress,
                                                           initial=len(items), total=limit)]
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        tmp = cache.with_suffix(".tmp")
        torch.save(_pack(items), str(tmp))
        tmp.replace(cache)
    return items
