"""The RQ worker of the service (``rdmesh worker``): the model loaded once, a heartbeat, a reaper.

Why a :class:`rq.SimpleWorker` subclass and not RQ's forking ``Worker`` (``bench/bench_service.py
overhead``): the model stays loaded in the one process between jobs. Measured on 2 cores with tiny
jobs: 33 ms of overhead per job for this worker, 91 ms for a forking worker whose parent preloads
the model (single-threaded); with torch's OpenMP pool started in the parent, the forked work horse
deadlocks in its first parallel op, and CUDA cannot be used after a fork at all. What SimpleWorker
lacks we add here:

- **heartbeat** — a thread refreshes the worker key, and the running job's entry in RQ's
  StartedJobRegistry with a short ``heartbeat_ttl_s`` (30 s) every ``heartbeat_interval_s`` (10 s);
  a worker that dies (kill -9, OOM, lost machine) stops refreshing and its job is reaped;
- **reaper** — the same thread (and the API) calls :func:`worker.jobs.reap_abandoned` every
  ``reaper_interval_s``: RQ's cleanup retries the expired job or fails it with ``worker_lost``.
  A lost job leaves ``running`` within ``heartbeat_ttl_s + reaper_interval_s`` (≤ 40 s by default);
- **hard timeout** — RQ's SIGALRM timeout only interrupts Python bytecode; a job stuck in one C call
  past ``job_timeout + hard_timeout_grace_s`` gets its worker killed by this thread, after marking
  the job so the reaper records ``timeout`` (no retry). The supervisor (compose ``restart``, or
  ``rdmesh serve``) starts a fresh worker;
- **cancel** — cooperative, through a Redis flag checked at stage boundaries (worker.jobs).

Warm shutdown on SIGTERM (finish the current job, exit 0) and cold shutdown on a second signal
(the job fails and is retried) are RQ's own.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from rq import SimpleWorker
from rq.utils import now
from rq.worker.base import WorkerStatus

from worker.jobs import SERIALIZER, WorkerSettings, configure_worker, reap_abandoned, redis_unreachable
from worker.memory import release_free_heap

log = logging.getLogger("rdmesh.worker")


class AnimationWorker(SimpleWorker):
    """SimpleWorker with its own heartbeat/reaper thread and a hard-timeout watchdog."""

    def __init__(self, queues: Any, *, settings: WorkerSettings, **kwargs: Any) -> None:
        kwargs.setdefault("serializer", SERIALIZER)
        kwargs.setdefault("worker_ttl", max(30, int(settings.heartbeat_ttl_s) * 2))
        kwargs.setdefault("maintenance_interval", 60)
        super().__init__(queues, **kwargs)
        self.settings = settings
        self._current: tuple[Any, Any, Any, float] | None = None
        self._current_lock = threading.Lock()
        self._stop_beating = threading.Event()
        self._beater: threading.Thread | None = None
        #: Jobs this worker ran (in memory: RQ keeps its success/failure counts only in Redis).
        self.executed_jobs = 0

    # RQ uses this TTL for the execution entry when a job starts; ours is short because we refresh it.
    def get_heartbeat_ttl(self, job: Any, working_time: float = 0.0) -> int:
        return int(self.settings.heartbeat_ttl_s)

    def bootstrap(self, *args: Any, **kwargs: Any) -> None:
        super().bootstrap(*args, **kwargs)
        self._stop_beating.clear()
        self._beater = threading.Thread(target=self._beat_loop, name="rdmesh-heartbeat", daemon=True)
        self._beater.start()

    def teardown(self) -> None:
        self._stop_beating.set()
        if self._beater is not None:
            self._beater.join(timeout=5)
        super().teardown()

    def execute_job(self, job: Any, queue: Any) -> None:
        execution = self.prepare_execution(job)
        with self._current_lock:
            self._current = (job, execution, queue, time.monotonic())
        try:
            with contextlib.suppress(Exception):  # Redis down: the heartbeat thread keeps trying
                self._beat()  # the short TTL starts now
            self.perform_job(job, queue, execution)
        except Exception as exc:
            # RQ's own bookkeeping of the outcome (registries, status) needs Redis; RQ's loop quits on
            # any exception from here. When Redis is restarting, wait for it instead: the job's entry
            # in the started registry then expires and the reaper retries or fails it, as for a lost
            # worker, and this worker goes on taking jobs.
            if not redis_unreachable(exc):
                raise
            log.warning("job %s: Redis unreachable while recording its outcome (%s); waiting", job.id, exc)
            self._wait_for_redis()
        finally:
            self.executed_jobs += 1
            with self._current_lock:
                self._current = None
            release_free_heap()  # the job's freed temporaries back to the OS (worker/memory.py)
        with contextlib.suppress(Exception):
            self.set_state(WorkerStatus.IDLE)

    def _wait_for_redis(self) -> None:
        """Block until Redis answers a PING (at most ``settings.redis_wait_s``, then raise)."""
        deadline = time.monotonic() + float(self.settings.redis_wait_s)
        while True:
            try:
                self.connection.ping()
                return
            except Exception as exc:
                if not redis_unreachable(exc) or time.monotonic() > deadline:
                    raise
                time.sleep(0.5)

    # ------------------------------------------------------------------ the thread
    def _beat_loop(self) -> None:
        next_reap = 0.0
        interval = max(0.2, float(self.settings.heartbeat_interval_s))
        while not self._stop_beating.is_set():
            try:
                self._beat()
            except Exception as exc:  # noqa: BLE001 - Redis down: keep trying, RQ reconnects on its own
                log.warning("heartbeat failed: %s", exc)
            if time.monotonic() >= next_reap:
                try:
                    reap_abandoned(self.connection, self.queue_names(), self.settings.reaper_grace_s)
                except Exception as exc:  # noqa: BLE001
                    log.warning("reaper failed: %s", exc)
                next_reap = time.monotonic() + float(self.settings.reaper_interval_s)
            self._stop_beating.wait(interval)

    def _beat(self) -> None:
        with self._current_lock:
            current = self._current
        ttl = int(self.settings.heartbeat_ttl_s)
        with self.connection.pipeline() as p:
            self.heartbeat(self.worker_ttl + 60, pipeline=p)
            if current is not None:
                job, execution, queue, _ = current
                execution.heartbeat(queue.started_job_registry, ttl, pipeline=p)
                job.heartbeat(now(), ttl, pipeline=p, xx=True)
            p.execute()
        if self.settings.health_file is not None:
            self.settings.health_file.touch()
        if current is not None:
            self._watchdog(current)

    def _watchdog(self, current: tuple[Any, Any, Any, float]) -> None:
        job, _, _, started = current
        timeout = job.timeout or 0
        if timeout <= 0 or time.monotonic() - started <= timeout + self.settings.hard_timeout_grace_s:
            return
        log.error(
            "job %s is stuck %ds past its %ds timeout: killing this worker",
            job.id,
            int(time.monotonic() - started - timeout),
            timeout,
        )
        try:
            job.meta["hard_timeout"] = True
            job.save_meta()
            job.connection.hset(job.key, "retries_left", 0)
        finally:
            os.kill(os.getpid(), signal.SIGKILL)


# ---------------------------------------------------------------------- start-up
def write_sample_inputs(
    directory: str | Path, *, side: int = 8, frames: int = 16, size: int = 64
) -> tuple[Path, Path]:
    """A tiny mesh (a ``side``×``side`` bumpy grid) and a video of a moving disc on black: warm-up inputs."""
    import numpy as np

    from worker.gltf import BinaryBuilder, write_glb
    from worker.video_out import write_mp4

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    xs = np.linspace(-0.5, 0.5, side)
    gx, gy = np.meshgrid(xs, xs, indexing="xy")
    verts = np.stack([gx, gy, 0.1 * np.sin(3 * gx) * np.cos(2 * gy)], -1).reshape(-1, 3).astype(np.float32)
    idx = np.arange(side * side).reshape(side, side)
    quads = [
        (idx[r, c], idx[r, c + 1], idx[r + 1, c + 1], idx[r + 1, c])
        for r in range(side - 1)
        for c in range(side - 1)
    ]
    faces = np.array([t for a, b, c, e in quads for t in ((a, b, c), (a, c, e))], dtype=np.uint16)
    doc: dict[str, Any] = {
        "asset": {"version": "2.0", "generator": "rdmesh warm-up"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}],
    }
    b = BinaryBuilder(doc)
    pos = b.add_accessor(verts, "VEC3", with_bounds=True, target=34962)
    ind = b.add_accessor(np.ascontiguousarray(faces.reshape(-1, 1)), "SCALAR", target=34963)
    doc["meshes"] = [{"primitives": [{"attributes": {"POSITION": pos}, "indices": ind}]}]
    data = b.data()
    doc["buffers"] = [{"byteLength": len(data) + (-len(data) % 4)}]
    mesh = d / "mesh.glb"
    mesh.write_bytes(write_glb(doc, data))
    yy, xx = np.mgrid[0:size, 0:size]
    video = np.zeros((frames, size, size), dtype=np.float32)
    for t in range(frames):
        cx = size * (0.35 + 0.3 * t / max(1, frames - 1))
        video[t] = ((xx - cx) ** 2 + (yy - size / 2) ** 2 <= (size / 5) ** 2).astype(np.float32)
    clip = d / "video.mp4"
    write_mp4(clip, video, 24.0)
    return mesh, clip


def load_model(settings: WorkerSettings) -> Any:
    """Load the model for the worker's preset (once per process) and run one warm-up job through it.

    The warm-up goes through every stage (decode, segment, the numba rasteriser, the networks,
    export, preview), so the first real job pays no compile or first-call cost.
    """
    from worker import pipeline
    from worker.params import AnimateParams

    if settings.torch_threads:
        import torch

        torch.set_num_threads(settings.torch_threads)
    t0 = time.perf_counter()
    runner = pipeline.get_runner(settings.preset, settings.device, settings.weights)
    log.info("model %s loaded on %s in %.2f s", settings.preset, settings.device, time.perf_counter() - t0)
    if settings.warmup:
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory(prefix="rdmesh-warmup-") as tmp:
            mesh, video = write_sample_inputs(tmp)
            params = AnimateParams(preset=settings.preset, steps=2, device=settings.device)
            pipeline.animate(
                mesh, video, params, pipeline.OutputPaths.in_dir(Path(tmp) / "out"), runner=runner
            )
        log.info("warm-up job done in %.2f s", time.perf_counter() - t0)
    release_free_heap()
    return runner


def run_worker(
    settings: WorkerSettings,
    *,
    burst: bool = False,
    max_jobs: int | None = None,
    name: str | None = None,
    logging_level: str = "INFO",
) -> int:
    """Load the model, then serve the preset's queue until SIGTERM (warm) or SIGINT; return an exit code.

    If RQ's loop gives up on an error (Redis gone at an unlucky moment), a fresh worker is started
    on the same loaded model after a short back-off; only a shutdown request, ``burst`` or
    ``max_jobs`` (recycling: the supervisor starts a new process) end the process.
    """
    from redis import Redis

    configure_worker(settings)
    load_model(settings)
    queue = settings.queue_name(settings.preset)
    backoff = 1.0
    done = 0
    while True:
        connection = Redis.from_url(settings.redis_url, socket_connect_timeout=5, health_check_interval=30)
        worker = AnimationWorker([queue], connection=connection, settings=settings, name=name)
        left = None if max_jobs is None else max_jobs - done
        try:
            worker.work(burst=burst, max_jobs=left, logging_level=logging_level)
        except Exception as exc:  # noqa: BLE001 - e.g. Redis down during register_birth
            log.error("worker loop failed: %s", exc)
        # Not successful_job_count + failed_job_count: RQ increments those in Redis only, so they stay
        # 0 here and --max-jobs never ended the process (the loop restarted after every N jobs).
        done += worker.executed_jobs
        if (
            burst
            or worker._shutdown_requested_date is not None
            or (max_jobs is not None and done >= max_jobs)
        ):
            return 0
        log.warning("worker loop ended unexpectedly; restarting in %.0f s", backoff)
        time.sleep(backoff)
        backoff = min(backoff * 2, 30.0)
