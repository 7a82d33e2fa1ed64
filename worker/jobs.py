"""The RQ job of the service: ``animate_job(job_id)``, its failure callback, and what API and worker share.

A job is a plain function with one plain argument, referenced by its dotted path
(``worker.jobs.animate_job``): everything else is read from storage (``job.json`` + ``input/``), so a
retry on another machine is the same call. State lives in Redis (RQ's job hash, its ``meta`` for
progress, errors and metrics) and, once terminal, in ``status.json`` beside the files.

Failure policy (who decides whether RQ retries):

- typed input errors (:class:`worker.errors.RDMeshError`), a timeout and a cancellation are final:
  the job clears its own ``retries_left`` before raising, so RQ does not run it again;
- a lost worker (its heartbeat expired, :func:`reap_abandoned`) and any unexpected exception are
  retried while ``retries_left`` lasts (``Retry(max=retries)`` at enqueue), then end ``failed`` with
  ``worker_lost`` / ``out_of_memory`` / ``internal_error``.

Job error codes beyond DESIGN.md §6: ``canceled``, ``timeout``, ``worker_lost``, ``out_of_memory``
(retried like an unexpected exception), ``internal_error``, ``inputs_missing``. This module imports no
torch; the pipeline is imported inside the job.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import time
import uuid
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any, Literal

from pydantic_settings import BaseSettings, SettingsConfigDict

from worker.errors import RDMeshError
from worker.storage import LocalStorage

log = logging.getLogger("rdmesh.jobs")

#: The job function, as RQ stores it.
JOB_FUNCTION = "worker.jobs.animate_job"
FAILURE_CALLBACK = "worker.jobs.on_job_failure"
#: RQ serializer on both sides: JSON, never pickle (anyone who can write to Redis could run code).
SERIALIZER = "rq.serializers.JSONSerializer"
KEY_PREFIX = "rdmesh"


class QueueSettings(BaseSettings):
    """Settings shared by the API and the workers (environment variables ``RDMESH_*``)."""

    model_config = SettingsConfigDict(env_prefix="RDMESH_", env_file=None, extra="ignore")

    redis_url: str = "redis://127.0.0.1:6379/0"
    storage_root: Path = Path("./data/storage")
    queue_prefix: str = "animate"
    job_timeout_s: int = 900
    retention_s: int = 86400
    tombstone_s: int = 7 * 86400
    retries: int = 1
    heartbeat_interval_s: float = 10.0
    heartbeat_ttl_s: int = 30
    reaper_interval_s: float = 10.0
    hard_timeout_grace_s: int = 60
    #: Fault injection for tests only: sleep this long at every stage boundary (never set in production).
    stage_delay_s: float = 0.0
    #: ... with SIGALRM blocked, like a long C call that RQ's timeout cannot interrupt (tests only).
    stage_delay_blocks_alarm: bool = False

    @property
    def reaper_grace_s(self) -> float:
        """How long after a Redis (re)start the reapers wait: workers have refreshed their jobs by then."""
        return float(self.heartbeat_ttl_s) + float(self.heartbeat_interval_s)

    def queue_name(self, preset: str) -> str:
        return f"{self.queue_prefix}-{preset}"

    def storage(self) -> LocalStorage:
        return LocalStorage(self.storage_root, tombstone_s=float(self.tombstone_s))


class WorkerSettings(QueueSettings):
    """What only a worker needs."""

    preset: Literal["small", "official"] = "small"
    device: Literal["cpu", "cuda", "auto"] = "cpu"
    weights: Path | None = None
    torch_threads: int | None = None
    warmup: bool = True
    #: CPU priority increment (os.nice) taken before loading the model: on a machine shared with the API
    #: (`rdmesh serve`, one host) inference then never starves request handling. 50 pollers at 1/s with a
    #: busy worker on 2 cores: client p99 of GET /jobs 105.8 ms at nice 0, 19.1 ms at nice 10.
    nice: int = 10
    #: Touched at every heartbeat: a container healthcheck reads its age.
    health_file: Path | None = None
    #: How long the job's own bookkeeping (its meta at start and end) and the worker wait for an
    #: unreachable Redis before giving up; a restart with AOF takes seconds.
    redis_wait_s: float = 60.0


def cancel_key(job_id: str) -> str:
    return f"{KEY_PREFIX}:cancel:{job_id}"


def metrics_key(name: str) -> str:
    return f"{KEY_PREFIX}:metrics:{name}"


#: Upper bounds (seconds) of the job and stage duration histograms kept in Redis.
DURATION_BUCKETS = (0.5, 1, 2, 5, 10, 30, 60, 120, 300, 600, 1800)


def utcnow() -> datetime:
    return datetime.now(UTC)


def iso(dt: datetime | None) -> str | None:
    if dt is None:
        return None
    if dt.tzinfo is None:  # RQ stores naive UTC datetimes
        dt = dt.replace(tzinfo=UTC)
    return dt.astimezone(UTC).isoformat().replace("+00:00", "Z")


# ---------------------------------------------------------------------- errors of the job itself
class JobCanceled(Exception):
    """The job's cancel flag was seen at a stage boundary."""


class InputsMissing(Exception):
    """The job's manifest or input files are gone (storage cleaned or not shared with this worker)."""


def error_of(exc: BaseException) -> dict[str, Any]:
    """The ``error`` object a client sees for an exception raised by (or around) a job."""
    from rq.exceptions import AbandonedJobError
    from rq.timeouts import JobTimeoutException

    if isinstance(exc, RDMeshError):
        return {"code": exc.code, "reason": exc.reason, "message": exc.message}
    if isinstance(exc, JobCanceled):
        return {"code": "canceled", "reason": "requested", "message": "the job was canceled"}
    if isinstance(exc, JobTimeoutException):
        return {
            "code": "timeout",
            "reason": "job_timeout",
            "message": str(exc) or "the job ran past its timeout",
        }
    if isinstance(exc, AbandonedJobError):
        return {
            "code": "worker_lost",
            "reason": "heartbeat_expired",
            "message": "the worker running the job stopped sending heartbeats (killed, crashed or lost)",
        }
    if isinstance(exc, InputsMissing):
        return {"code": "inputs_missing", "reason": "storage", "message": str(exc)}
    if out_of_memory(exc):
        return {
            "code": "out_of_memory",
            "reason": "allocation_failed",
            "message": "the worker could not allocate the memory this job needs (a smaller video or mesh needs less)",
        }
    return {"code": "internal_error", "reason": type(exc).__name__, "message": "the job failed unexpectedly"}


#: What torch's CPU allocator raises (a plain RuntimeError) when an allocation fails.
_TORCH_CPU_OOM = "DefaultCPUAllocator: can't allocate memory"


def out_of_memory(exc: BaseException) -> bool:
    """An allocation failure: ``MemoryError`` (Python, numpy, PyAV), torch's ``OutOfMemoryError`` (CUDA)
    or the ``RuntimeError`` of its CPU allocator. Not final: a retry may run on a worker with more
    memory free. This module never imports torch: a torch error can only come from a process that has.
    """
    if isinstance(exc, MemoryError):
        return True
    torch = sys.modules.get("torch")
    torch_oom = getattr(torch, "OutOfMemoryError", None)
    if isinstance(torch_oom, type) and isinstance(exc, torch_oom):
        return True
    return isinstance(exc, RuntimeError) and _TORCH_CPU_OOM in str(exc)


def _final(exc: BaseException) -> bool:
    """Errors that a retry cannot fix."""
    from rq.timeouts import JobTimeoutException

    return isinstance(exc, RDMeshError | JobCanceled | JobTimeoutException | InputsMissing)


# ---------------------------------------------------------------------- progress and cancel
class ProgressReporter:
    """The pipeline's ``progress(stage, fraction)`` callback: checks the cancel flag, throttles meta writes.

    The pipeline calls it at every stage boundary, so a cancel takes effect within one stage.
    Progress is best effort: a Redis hiccup never fails the job.
    """

    def __init__(self, job: Any, settings: QueueSettings, *, min_interval_s: float = 0.5) -> None:
        self.job = job
        self.settings = settings
        self.min_interval_s = min_interval_s
        self.last_write = 0.0
        self.last_stage: str | None = None
        self.fractions: list[float] = []
        self.window_of: tuple[int, int] | None = None  # (window, windows) of a chained-window job

    def canceled(self) -> bool:
        try:
            return bool(self.job.connection.exists(cancel_key(self.job.id)))
        except Exception:  # Redis unreachable: keep working, check again at the next boundary
            return False

    def _sleep(self, seconds: float) -> None:
        import signal

        if self.settings.stage_delay_blocks_alarm:
            # One call that runs no bytecode while SIGALRM goes to another thread: RQ's timeout
            # handler cannot run until it returns, as with a long C call.
            signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGALRM})
            try:
                time.sleep(seconds)
            finally:
                signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGALRM})
            return
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            if self.canceled():
                raise JobCanceled()
            time.sleep(min(0.1, left))

    def __call__(self, stage: str, fraction: float) -> None:
        if self.canceled():
            raise JobCanceled()
        if self.settings.stage_delay_s > 0 and stage != self.last_stage:
            self._sleep(self.settings.stage_delay_s)
        now = time.monotonic()
        fraction = round(float(fraction), 4)
        if stage != self.last_stage or now - self.last_write >= self.min_interval_s or fraction >= 1.0:
            self.write(stage, fraction)
            self.last_write = now
        self.last_stage = stage

    def window(self, k: int, total: int) -> None:
        """The pipeline's ``on_window(k, total)``: shown in ``progress`` from the next write on."""
        self.window_of = (k, total)

    def write(self, stage: str, fraction: float) -> None:
        self.fractions.append(fraction)
        self.job.meta["progress"] = {"stage": stage, "fraction": fraction, "updated_at": iso(utcnow())}
        if self.window_of is not None:
            self.job.meta["progress"].update(window=self.window_of[0], windows=self.window_of[1])
        try:
            self.job.save_meta()
        except Exception as exc:  # noqa: BLE001 - best effort
            log.warning("job %s: progress not saved: %s", self.job.id, exc)


# ---------------------------------------------------------------------- the job
_RUNTIME: dict[str, Any] = {}


def configure_worker(settings: WorkerSettings) -> None:
    """Called once by ``rdmesh worker`` before taking jobs: the settings the job function uses, and
    the process's CPU priority (``settings.nice``)."""
    _RUNTIME["settings"] = settings
    if settings.nice > 0 and hasattr(os, "nice"):
        with contextlib.suppress(OSError):  # a sandbox may forbid it; priority is an optimisation
            os.nice(settings.nice)


def _settings() -> WorkerSettings:
    if "settings" not in _RUNTIME:
        _RUNTIME["settings"] = WorkerSettings()
    return _RUNTIME["settings"]


def redis_unreachable(exc: BaseException) -> bool:
    """True for the errors of a Redis that is down or restarting (connection refused/reset, timeout,
    still loading its AOF)."""
    import redis.exceptions as rex

    return isinstance(exc, rex.ConnectionError | rex.TimeoutError | rex.BusyLoadingError)


def save_meta_waiting(job: Any, wait_s: float) -> None:
    """``job.save_meta()``, retried with back-off while Redis is unreachable (at most ``wait_s``).

    A job that finishes while Redis restarts must not fail (or take its worker down) for want of one
    write: its outputs are already in storage, and the meta is what the API reads.
    """
    deadline = time.monotonic() + wait_s
    delay = 0.1
    while True:
        try:
            job.save_meta()
            return
        except Exception as exc:
            if not redis_unreachable(exc) or time.monotonic() + delay > deadline:
                raise
            log.warning("job %s: Redis unreachable (%s); retrying the meta write in %.1f s", job.id, exc, delay)
            time.sleep(delay)
            delay = min(2.0, delay * 2)


def _no_more_retries(job: Any) -> None:
    job.retries_left = 0
    with contextlib.suppress(Exception):  # the in-memory value is what this worker's failure handling reads
        job.connection.hset(job.key, "retries_left", 0)


def animate_job(job_id: str) -> dict[str, Any]:
    """Run the animation of ``job_id``: inputs from storage, results renamed into ``output/``."""
    from rq import get_current_job

    job = get_current_job()
    if job is None or job.id != job_id:
        raise RuntimeError("animate_job must run inside the RQ job of the same id")
    settings = _settings()
    storage = settings.storage()
    t_start = time.perf_counter()
    attempt = int(job.meta.get("attempts", 0)) + 1
    job.meta.update({"attempts": attempt, "attempt_started_at": iso(utcnow())})
    job.meta.pop("progress", None)
    save_meta_waiting(job, settings.redis_wait_s)
    reporter = ProgressReporter(job, settings)
    try:
        if reporter.canceled():  # canceled between dequeue and start (rq#2160): never start
            raise JobCanceled()
        manifest = storage.read_manifest(job_id)
        files = storage.job(job_id)
        mesh, video = files.input_file("mesh"), files.input_file("video")
        if manifest is None or mesh is None or video is None:
            raise InputsMissing(f"inputs of job {job_id} are not in storage at {files.root}")
        from worker import pipeline
        from worker.params import AnimateParams

        params = AnimateParams(**manifest["params"]).model_copy(update={"device": settings.device})
        runner = pipeline.get_runner(params.preset, settings.device, settings.weights)
        work = storage.fresh_work_dir(job_id, f"attempt-{attempt}-{uuid.uuid4().hex[:8]}")
        t_pipe = time.perf_counter()
        result = pipeline.animate(
            mesh, video, params, pipeline.OutputPaths.in_dir(work), progress=reporter, runner=runner,
            on_window=reporter.window,
        )
        compute_s = time.perf_counter() - t_pipe
        if reporter.canceled():
            raise JobCanceled()
        published = storage.publish_outputs(job_id, work)
    except BaseException as exc:
        if _final(exc):
            _no_more_retries(job)
        if isinstance(exc, Exception) and not isinstance(exc, JobCanceled | RDMeshError):
            log.exception("job %s attempt %d failed", job_id, attempt)
        raise
    completed = utcnow()
    stages = {k: v for k, v in result.report.get("timings_s", {}).items() if "." not in k}
    metrics = {
        "attempts": attempt,
        "compute_s": round(compute_s, 4),
        "job_overhead_s": round(time.perf_counter() - t_start - compute_s, 4),
        "stages_s": stages,
        "silhouette_iou": result.report.get("silhouette_iou", {}).get("mean"),
        "windows": len(result.report.get("windows") or []) or 1,
    }
    job.meta.update({"outcome": "succeeded", "outputs": published, "metrics": metrics, "error": None})
    job.meta["progress"] = {"stage": "done", "fraction": 1.0, "updated_at": iso(completed),
                            "window": metrics["windows"], "windows": metrics["windows"]}
    save_meta_waiting(job, settings.redis_wait_s)
    storage.write_status(
        job_id, status_record("succeeded", completed, settings, outputs=published, metrics=metrics)
    )
    _record_outcome(job.connection, "succeeded", time.perf_counter() - t_start, stages)
    return {"outputs": published, "compute_s": metrics["compute_s"]}


def status_record(status: str, completed: datetime, settings: QueueSettings, **extra: Any) -> dict[str, Any]:
    expires = completed + timedelta(seconds=settings.retention_s)
    return {
        "status": status,
        "completed_at": iso(completed),
        "expires_at": iso(expires),
        "expires_at_unix": expires.timestamp(),
        **extra,
    }


def on_job_failure(job: Any, connection: Any, exc_type: Any, exc_value: Any, tb: Any) -> None:
    """RQ failure callback: record the error; when no retry follows, write the terminal status.

    Runs in the worker for exceptions raised by the job, and in whichever process reaps an
    abandoned job (:func:`reap_abandoned`: a worker or the API) with ``AbandonedJobError``.
    """
    settings = _settings()
    exc = exc_value if isinstance(exc_value, BaseException) else (exc_type() if exc_type else Exception())
    err = error_of(exc)
    if job.meta.get("hard_timeout"):
        err = {
            "code": "timeout",
            "reason": "hard_timeout",
            "message": "the job ran past its timeout and was killed",
        }
    final = not (job.retries_left and job.retries_left > 0)
    history = list(job.meta.get("errors", []))[-9:] + [{**err, "at": iso(utcnow())}]
    job.meta["errors"] = history
    outcome = "canceled" if err["code"] == "canceled" else "failed"
    if final:
        job.meta.update({"outcome": outcome, "error": err})
    try:
        job.save_meta()
        if final:
            settings.storage().write_status(job.id, status_record(outcome, utcnow(), settings, error=err))
            started = job.started_at
            took = (utcnow() - started.replace(tzinfo=UTC)).total_seconds() if started else 0.0
            _record_outcome(
                connection, outcome if outcome == "canceled" else f"failed_{err['code']}", took, {}
            )
        else:
            _record_outcome(connection, f"retried_{err['code']}", 0.0, {})
    except Exception as e:  # noqa: BLE001 - a callback must not mask the job's own failure
        log.warning("job %s: failure not recorded: %s", job.id, e)


def _record_outcome(connection: Any, outcome: str, duration_s: float, stages: dict[str, float]) -> None:
    """Counters and histograms for ``GET /metrics`` (kept in Redis: every process sees the same)."""
    try:
        with connection.pipeline(transaction=False) as p:
            p.hincrby(metrics_key("outcomes"), outcome, 1)
            if outcome == "succeeded":
                _observe(p, "job", duration_s)
                for name, secs in stages.items():
                    _observe(p, f"stage:{name}", float(secs))
            p.execute()
    except Exception as exc:  # noqa: BLE001 - metrics are best effort
        log.debug("metrics not recorded: %s", exc)


def _observe(p: Any, name: str, value: float) -> None:
    key = metrics_key(f"hist:{name}")
    p.hincrbyfloat(key, "sum", value)
    p.hincrby(key, "count", 1)
    for b in DURATION_BUCKETS:
        if value <= b:
            p.hincrby(key, f"le:{b}", 1)


# ---------------------------------------------------------------------- liveness
def reap_abandoned(connection: Any, queue_names: list[str], grace_s: float = 0.0) -> int:
    """Fail or retry running jobs whose heartbeat expired (their worker died); return how many.

    Workers refresh each running job's entry in RQ's StartedJobRegistry every
    ``heartbeat_interval_s`` with a ``heartbeat_ttl_s`` expiry. An entry past its expiry belongs to a
    dead worker; RQ's own cleanup then retries the job or moves it to failed, calling
    :func:`on_job_failure` with ``AbandonedJobError``. Safe to call from many processes at once
    (RQ takes a lock).

    Nothing is reaped while the Redis server has been up for less than ``grace_s`` (callers pass one
    heartbeat TTL plus interval): entries that expired while it was down say nothing yet about their
    workers, which could not refresh them. Without this, the API's reaper could retry a healthy job
    between the restart and its worker's next heartbeat (seen in CI: a job finishing during an outage
    ran twice).
    """
    if grace_s > 0 and float(connection.info("server").get("uptime_in_seconds", grace_s)) < grace_s:
        return 0
    from rq.registry import StartedJobRegistry
    from rq.timeouts import TimerDeathPenalty

    n = 0
    for name in queue_names:
        # SIGALRM penalties only work in the main thread; reapers run in background threads.
        reg = StartedJobRegistry(
            name, connection=connection, serializer=SERIALIZER, death_penalty_class=TimerDeathPenalty
        )
        expired = reg.get_expired_job_ids()
        if expired:
            log.warning("queue %s: %d job(s) lost their worker: %s", name, len(expired), ", ".join(expired))
            reg.cleanup()
            n += len(expired)
    return n
