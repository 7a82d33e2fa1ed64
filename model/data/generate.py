"""The generation driver: mix clip sources, filter, render, write shards; deterministic and resumable.

Determinism: shard ``k`` is made from its own generator ``SeedSequence([seed, k])`` by one process,
so its bytes depend on the seed and the configuration only, not on ``jobs`` or on which shards
existed before. Resuming: finished shards (renamed into place only when complete) whose header
matches the configuration are kept; the others are made again.

Mixing: every sample slot draws a source by the mix weights; each source keeps a queue of the clips
its last subject gave, so the weights are per-clip shares.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from model.data.clips import Clip, ClipSource, check_clip, jump_magnitude, motion_magnitude, normalise_clip
from model.data.procedural import procedural_sources
from model.data.render import compress_masks, render_clip_silhouettes
from model.data.shards import Sample, read_shard_header, shard_name, write_shard
from model.data.subjects import FAMILIES

__all__ = ["GenerateConfig", "GenerateReport", "default_mix", "generate", "limit_threads", "make_shard"]

SourceFactory = Callable[[], dict[str, ClipSource]]


@dataclass(frozen=True)
class GenerateConfig:
    """Everything that decides the bytes of the dataset."""

    count: int
    seed: int = 0
    n_frames: int = 64  # T
    size: int = 128  # S
    fps: float = 30.0
    oversample: int = 2  # render at oversample·S, then frame down (model.silhouette recipe); docs/data.md
    shard_size: int = 128
    yaw_deg: float = 20.0  # the subject turns by U(-yaw, yaw) in the video
    mix: dict[str, float] = field(default_factory=dict)  # source name -> share; empty: default_mix()
    max_vertices: int = 8191
    max_face_ratio: float = 2.5
    min_displacement: float = 0.01

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @property
    def n_shards(self) -> int:
        return -(-self.count // self.shard_size)

    def shard_count(self, k: int) -> int:
        return min(self.shard_size, self.count - k * self.shard_size)


def default_mix(real_share: float = 0.25, real: bool = True) -> dict[str, float]:
    """Equal shares for the procedural families, ``real_share`` for the real assets (when present)."""
    share = real_share if real else 0.0
    mix = {f: (1.0 - share) / len(FAMILIES) for f in FAMILIES}
    if share > 0:
        mix["real"] = share
    return mix


@dataclass
class GenerateReport:
    """What a run did."""

    clips: int = 0  # made in this run
    shards_made: int = 0
    shards_kept: int = 0
    rejected: Counter = field(default_factory=Counter)
    seconds: float = 0.0
    cpu_seconds: float = 0.0  # this process and its finished workers (user + system)

    @property
    def clips_per_second(self) -> float:
        return self.clips / self.seconds if self.seconds > 0 else 0.0

    @property
    def cpu_per_clip(self) -> float:
        return self.cpu_seconds / self.clips if self.clips else 0.0


def _cpu_seconds() -> float:
    import resource

    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


# ------------------------------------------------------------------------------------------------
# one shard
# ------------------------------------------------------------------------------------------------
def _render(clip: Clip, cfg: GenerateConfig, rng: np.random.Generator) -> tuple[Sample | None, str | None]:
    cond_n, seq_n, norm = normalise_clip(clip.cond.astype(np.float64), clip.seq.astype(np.float64))
    mm, mx = motion_magnitude(seq_n)
    why = check_clip(clip, seq_n, cfg.max_vertices, cfg.max_face_ratio, cfg.min_displacement, motion_max=mx)
    if why is not None:
        return None, why
    yaw = float(rng.uniform(-cfg.yaw_deg, cfg.yaw_deg))
    try:
        masks = render_clip_silhouettes(seq_n, clip.faces, cfg.size, yaw, cfg.oversample)
    except ValueError:
        return None, "no_foreground"
    if (masks.reshape(masks.shape[0], -1).max(axis=1) <= 0.5).any():
        return None, "empty_frame"
    jm, jx = jump_magnitude(cond_n, seq_n)
    meta = {
        "family": clip.family, "kind": clip.kind, "motion": clip.motion, "condition": clip.condition,
        "n_vertices": int(seq_n.shape[1]), "n_faces": int(clip.faces.shape[0]), "yaw_deg": round(yaw, 4),
        "jump_mean": round(jm, 6), "jump_max": round(jx, 6), "motion_mean": round(mm, 6), "motion_max": round(mx, 6),
        "scale": round(norm["scale"], 8), **clip.meta,
    }
    return Sample(cond=cond_n.astype(np.float32), seq=seq_n.astype(np.float16), faces=clip.faces.astype(np.int32),
                  masks=compress_masks(masks), meta=meta), None


def make_shard(
    k: int, cfg: GenerateConfig, sources: dict[str, ClipSource], tick: Callable[[], None] | None = None,
) -> tuple[list[Sample], Counter]:
    """The samples of shard ``k`` (deterministic in ``cfg`` and ``k``) and the rejection counts."""
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, k]))
    mix = {n: w for n, w in (cfg.mix or default_mix(real=False)).items() if w > 0 and n in sources}
    if not mix:
        raise ValueError("no source of the mix is available")
    names = sorted(mix)
    weights = np.array([mix[n] for n in names])
    weights = weights / weights.sum()
    queues: dict[str, list[Clip]] = {n: [] for n in names}
    rejected: Counter = Counter()
    out: list[Sample] = []
    need = cfg.shard_count(k)
    attempts = 0
    while len(out) < need:
        attempts += 1
        if attempts > 50 * need + 100:
            raise RuntimeError(f"shard {k}: too many rejected clips ({dict(rejected)})")
        name = names[int(rng.choice(len(names), p=weights))]
        if not queues[name]:
            queues[name] = list(sources[name].clips(rng, cfg.n_frames, cfg.fps))
            if not queues[name]:
                rejected[f"{name}:no_clip"] += 1
                continue
        clip = queues[name].pop(0)
        sample, why = _render(clip, cfg, rng)
        if sample is None:
            rejected[f"{clip.family}:{why}"] += 1
            continue
        sample.meta["source"] = name
        out.append(sample)
        if tick is not None:
            tick()
    return out, rejected


# ------------------------------------------------------------------------------------------------
# the run
# ------------------------------------------------------------------------------------------------
def _shard_done(path: Path, cfg: GenerateConfig, k: int) -> bool:
    if not path.exists():
        return False
    try:
        h = read_shard_header(path)
    except Exception:  # a foreign or damaged file is made again
        return False
    return h.get("count") == cfg.shard_count(k) and h.get("config") == cfg.to_json()


_WORKER: dict[str, Any] = {}


def limit_threads(n: int = 1) -> None:
    """One thread per process for numba and OpenBLAS (best effort).

    Generation runs one process per core; OpenBLAS's own threads then only fight the other
    processes (the framing matmuls got 5x slower on a loaded 2-core machine with them).
    """
    import contextlib
    import ctypes
    import glob
    import os

    import numba

    numba.set_num_threads(max(1, min(n, numba.config.NUMBA_NUM_THREADS)))
    libs = glob.glob(os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs", "libscipy_openblas*.so*"))
    for lib in libs:
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(lib).scipy_openblas_set_num_threads64_(ctypes.c_int(n))


def _init_worker(factory: SourceFactory, queue: Any, threads: int) -> None:
    limit_threads(threads)
    _WORKER["sources"] = factory()
    _WORKER["queue"] = queue


def _run_shard(args: tuple[int, GenerateConfig, str]) -> tuple[int, int, dict[str, int]]:
    k, cfg, out = args
    q = _WORKER["queue"]
    samples, rejected = make_shard(k, cfg, _WORKER["sources"], tick=lambda: q.put(1))
    write_shard(Path(out) / shard_name(k), samples, cfg.n_frames, cfg.size, extra={"config": cfg.to_json()})
    return k, len(samples), dict(rejected)


def generate(
    out_dir: Path, cfg: GenerateConfig, factory: SourceFactory = procedural_sources, jobs: int = 1,
    progress: Callable[[int], None] | None = None,
) -> GenerateReport:
    """Make (or finish) the dataset ``out_dir`` with ``jobs`` processes; ``progress(n)`` after n new clips."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "dataset.json").write_text(json.dumps({"format": "rdmesh-synth-v1", "config": cfg.to_json()},
                                                     indent=1, sort_keys=True))
    report = GenerateReport()
    todo = []
    for k in range(cfg.n_shards):
        if _shard_done(out_dir / shard_name(k), cfg, k):
            report.shards_kept += 1
        else:
            todo.append(k)
    t0 = time.perf_counter()
    c0 = _cpu_seconds()
    if not todo:
        return report
    if jobs <= 1:
        sources = factory()
        for k in todo:
            samples, rejected = make_shard(k, cfg, sources, tick=(lambda: progress(1)) if progress else None)
            write_shard(out_dir / shard_name(k), samples, cfg.n_frames, cfg.size, extra={"config": cfg.to_json()})
            report.clips += len(samples)
            report.shards_made += 1
            report.rejected.update(rejected)
    else:
        ctx = mp.get_context("spawn")
        queue = ctx.Queue()
        with ctx.Pool(jobs, initializer=_init_worker, initargs=(factory, queue, 1)) as pool:
            pending = pool.imap_unordered(_run_shard, [(k, cfg, str(out_dir)) for k in todo])
            for _k, n, rejected in _drain(pending, queue, progress, len(todo)):
                report.clips += n
                report.shards_made += 1
                report.rejected.update(rejected)
    report.seconds = time.perf_counter() - t0
    report.cpu_seconds = _cpu_seconds() - c0
    return report


def _drain(results: Iterator, queue: Any, progress: Callable[[int], None] | None, n: int) -> Iterator:
    """Yield shard results as they finish, forwarding the workers' per-clip ticks to ``progress``."""
    import queue as queue_mod
    import threading

    done: list = []
    errors: list[BaseException] = []
    finished = threading.Event()

    def collect() -> None:
        try:
            for r in results:
                done.append(r)
        except BaseException as exc:  # a worker's exception: re-raised in the caller's thread
            errors.append(exc)
        finally:
            finished.set()

    th = threading.Thread(target=collect, daemon=True)
    th.start()
    yielded = 0
    while yielded < n:
        try:
            queue.get(timeout=0.1)
            if progress:
                progress(1)
        except queue_mod.Empty:
            pass
        while yielded < len(done):
            yield done[yielded]
            yielded += 1
        if errors:
            raise errors[0]
        if finished.is_set() and yielded >= len(done) and yielded < n:
            break
    th.join()
    while True:  # ticks still queued
        try:
            queue.get_nowait()
            if progress:
                progress(1)
        except queue_mod.Empty:
            break
