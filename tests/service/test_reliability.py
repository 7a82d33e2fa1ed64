"""Reliability checks of service-anchors.md §7 that test_lifecycle.py does not make: a job that runs
out of memory (§7.2), SIGTERM with a stop grace shorter than the job (§7.3, short grace), and a soak
of 200 jobs on a worker recycled with ``--max-jobs`` (§7.11).

Real processes throughout (tests/service/stack.py): a private redis-server, one API (uvicorn), and
``rdmesh worker`` subprocesses; each test starts the workers it needs and stops them at its end.
Measured figures are printed (``pytest -s``).
"""

from __future__ import annotations

import contextlib
import json
import signal
import threading
import time
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path
from typing import Any

import psutil
import pytest

from tests.service.stack import REPO, Api, Proc, Stack, fault_tolerant_stack, rss_bytes, wait_until
from worker.pipeline import STAGES

HEARTBEAT_TTL_S = 3
TINY = {"steps": 2, "preview": False}
TINY_OUTPUTS = ("animation.glb", "report.json")
TERMINAL = ("succeeded", "failed", "canceled")
STAGE_ORDER = list(STAGES)


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory, model_weights: Path) -> Iterator[Stack]:
    s = fault_tolerant_stack(tmp_path_factory.mktemp("reliability"), model_weights, HEARTBEAT_TTL_S)
    yield s
    s.close()


@pytest.fixture(scope="module")
def api(stack: Stack) -> Api:
    """The API, with the default retry policy (one retry)."""
    a = stack.start_api()
    a.wait_ready(need_worker=False)
    return a


@pytest.fixture
def own_workers(stack: Stack) -> Iterator[None]:
    """Stops, at the end of the test, every process the test started (so the next test starts clean)."""
    first = len(stack.procs)
    yield
    for p in stack.procs[first:]:
        if p.alive():
            p.stop(timeout_s=20)


@pytest.fixture(scope="module")
def big_video(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """16 frames of 2048×2048 (a moving disc): a valid upload whose decoding and segmentation need
    about 1.7 GB (measured peak RSS of ``read_frames`` + ``segment``), where the tiny video needs a
    few MB."""
    import numpy as np

    from worker.video_out import write_mp4

    size, frames = 2048, 16
    yy, xx = np.mgrid[0:size, 0:size]
    video = np.zeros((frames, size, size), dtype=np.uint8)
    for t in range(frames):
        cx = size * (0.35 + 0.3 * t / (frames - 1))
        video[t] = (((xx - cx) ** 2 + (yy - size / 2) ** 2) <= (size / 5) ** 2) * 255
    return write_mp4(tmp_path_factory.mktemp("big") / "big.mp4", video, 24.0)


def _ok_outputs(stack: Stack, job_id: str, expected: tuple[str, ...]) -> None:
    out = stack.job_dir(job_id) / "output"
    assert sorted(p.name for p in out.iterdir()) == sorted(expected)
    assert not (stack.job_dir(job_id) / "work").exists(), "work files of an attempt were left behind"


def _wait_running(api: Api, job_id: str, stage: str, timeout_s: float = 120) -> dict[str, Any]:
    """Until the job runs and has reached ``stage`` (or a later one)."""
    want = STAGE_ORDER.index(stage)

    def reached() -> dict[str, Any] | None:
        j = api.job(job_id)
        s = j["progress"]["stage"]
        ok = j["status"] == "running" and s in STAGE_ORDER and STAGE_ORDER.index(s) >= want
        return j if ok else None

    return wait_until(reached, timeout_s, f"{job_id} running at {stage}")


def _ts(iso: str) -> float:
    return datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()


def _registries_empty(stack: Stack) -> None:
    """Nothing left queued or started in RQ: no job is stuck in a non-terminal state."""
    from rq import Queue

    q = Queue("animate-small", connection=stack.redis.client(), serializer="rq.serializers.JSONSerializer")
    assert q.count == 0, q.job_ids
    assert q.started_job_registry.get_job_ids() == []


# ---------------------------------------------------------------------- §7.2 MemoryError
#: Address space a worker may add on top of what it had mapped once ready (model loaded, warm-up done):
#: a tiny job needs a few MB of it, the 2048×2048 video about 1.7 GB.
OOM_HEADROOM = 512 << 20


def test_memory_error_fails_out_of_memory_and_the_same_worker_serves_the_next_job(
    api: Api, stack: Stack, tiny_inputs: tuple[Path, Path], big_video: Path, own_workers: None
) -> None:
    """A real allocation failure: the worker's ``RLIMIT_AS`` is lowered (``prlimit``) to what it maps
    once ready plus 512 MB, and a job gets a video too large to decode in that. The job fails with
    ``out_of_memory`` (after its one retry, which starts at once), and the SAME worker process then
    runs a tiny job to success."""
    w = stack.start_worker(warmup=True)
    stack.wait_worker_ready(w)
    proc = psutil.Process(w.pid)
    vms = proc.memory_info().vms
    _, hard = proc.rlimit(psutil.RLIMIT_AS)
    proc.rlimit(psutil.RLIMIT_AS, (vms + OOM_HEADROOM, hard))
    assert proc.rlimit(psutil.RLIMIT_AS)[0] == vms + OOM_HEADROOM

    mesh, video = tiny_inputs
    r = api.submit(mesh, big_video, params=TINY)
    assert r.status_code == 202, r.text
    jid = r.json()["id"]
    wait_until(lambda: api.job(jid)["status"] == "running", 60, "the big job to start")
    t_start = time.monotonic()
    job = api.wait_status(jid, TERMINAL, 120)
    took = time.monotonic() - t_start
    meta = stack.rq_job(jid).meta
    errors = meta["errors"]
    print(
        f"MemoryError: RLIMIT_AS {(vms + OOM_HEADROOM) >> 20} MiB (ready VmSize {vms >> 20} MiB + 512); "
        f"job {job['status']}/{(job['error'] or {}).get('code')} {took:.2f} s after it started, "
        f"attempts {job['metrics']['attempts'] if job['metrics'] else meta.get('attempts')}, "
        f"errors {[(e['code'], e['reason']) for e in errors]}"
    )
    assert job["status"] == "failed", job
    assert job["error"]["code"] == "out_of_memory", job["error"]
    assert [e["code"] for e in errors] == ["out_of_memory", "out_of_memory"], errors
    retry_gap = _ts(meta["attempt_started_at"]) - _ts(errors[0]["at"])
    print(f"  retry started {retry_gap:.2f} s after the first failure was recorded")
    assert 0 <= retry_gap < 5.0
    assert took < 60
    assert w.alive(), w.tail()
    assert not (stack.job_dir(jid) / "output").exists()

    rss_after = proc.memory_info().rss
    nxt = api.submit(mesh, video, params=TINY).json()["id"]
    done = api.wait_status(nxt, TERMINAL, 120)
    assert done["status"] == "succeeded", done["error"]
    assert stack.rq_job(nxt).worker_name == w.name and w.alive() and psutil.Process(w.pid) == proc
    _ok_outputs(stack, nxt, TINY_OUTPUTS)
    print(f"  same worker (pid {w.pid}) then ran a tiny job: succeeded; RSS after the failure {rss_after >> 20} MiB")


def test_torch_and_numpy_allocation_failures_are_out_of_memory(tmp_path: Path) -> None:
    """The allocators' own errors under a real ``RLIMIT_AS``: numpy's ``MemoryError`` and torch's CPU
    allocator ``RuntimeError`` are both classified ``out_of_memory`` (and a plain error is not)."""
    import subprocess
    import sys

    script = (
        "import json, resource, numpy, psutil, torch\n"
        "from worker.jobs import error_of\n"
        "vms = psutil.Process().memory_info().vms\n"
        "resource.setrlimit(resource.RLIMIT_AS, (vms + (256 << 20), resource.RLIM_INFINITY))\n"
        "codes = []\n"
        "for alloc in (lambda: numpy.empty(1 << 30), lambda: torch.empty(1 << 30), lambda: 1 / 0):\n"
        "    try:\n"
        "        alloc()\n"
        "    except Exception as exc:\n"
        "        codes.append([isinstance(exc, MemoryError), isinstance(exc, RuntimeError), error_of(exc)['code']])\n"
        "print(json.dumps(codes))\n"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=str(REPO))
    assert out.returncode == 0, out.stderr
    codes = json.loads(out.stdout.splitlines()[-1])
    assert codes == [
        [True, False, "out_of_memory"],  # numpy
        [False, True, "out_of_memory"],  # torch
        [False, False, "internal_error"],
    ], codes


# ---------------------------------------------------------------------- §7.3 SIGTERM, short grace
STOP_GRACE_S = 1.0


def test_sigterm_with_a_short_grace_then_sigkill_is_retried_on_the_other_worker(
    api: Api, stack: Stack, tiny_inputs: tuple[Path, Path], own_workers: None
) -> None:
    """Compose's stop: SIGTERM (warm shutdown: RQ lets the job go on), then SIGKILL after a stop grace
    of 1 s, far shorter than the ~8 s the job has left (1 s at each stage boundary). The job's
    heartbeat stops, the reaper retries it, the second worker runs it to success; a second job,
    submitted meanwhile, also succeeds; nothing is left queued or started; exactly one set of outputs."""
    workers = [stack.start_worker(stage_delay_s=1.0), stack.start_worker(stage_delay_s=1.0)]
    for w in workers:
        stack.wait_worker_ready(w)
    jid = api.submit(*tiny_inputs, params={**TINY, "seed": 1}).json()["id"]
    _wait_running(api, jid, "decode_video")
    victim = stack.runner_of(jid)
    (other,) = [w for w in workers if w is not victim]
    behind = api.submit(*tiny_inputs, params={**TINY, "seed": 2}).json()["id"]

    victim.signal(signal.SIGTERM)
    time.sleep(STOP_GRACE_S)
    at_kill = api.job(jid)
    assert victim.alive() and at_kill["status"] == "running", (at_kill, victim.tail())
    victim.kill9()
    t_kill = time.monotonic()
    wait_until(
        lambda: (j := api.job(jid))["status"] != "running" or j["metrics"]["attempts"] >= 2,
        30,
        "the killed job to be retried",
    )
    detected = time.monotonic() - t_kill
    job = api.wait_status(jid, TERMINAL, 120)
    queued = api.wait_status(behind, TERMINAL, 120)
    total = time.monotonic() - t_kill
    print(
        f"SIGTERM + SIGKILL after {STOP_GRACE_S:.0f} s (killed at stage {at_kill['progress']['stage']}): "
        f"retried {detected:.1f} s after the kill, {job['status']} {total:.1f} s after it; "
        f"the second job {queued['status']}"
    )
    assert victim.popen.returncode == -signal.SIGKILL
    assert job["status"] == "succeeded" and job["metrics"]["attempts"] == 2, job
    assert stack.rq_job(jid).meta["errors"][0]["code"] == "worker_lost"
    assert stack.rq_job(jid).worker_name == other.name
    assert queued["status"] == "succeeded" and queued["metrics"]["attempts"] == 1, queued
    assert detected < HEARTBEAT_TTL_S + 10
    _ok_outputs(stack, jid, TINY_OUTPUTS)
    _ok_outputs(stack, behind, TINY_OUTPUTS)
    _registries_empty(stack)
    assert other.alive(), other.tail()


# ---------------------------------------------------------------------- §7.11 soak
SOAK_JOBS = 200
MAX_JOBS = 50


def test_max_jobs_ends_the_worker_after_n_jobs(
    api: Api, stack: Stack, tiny_inputs: tuple[Path, Path], own_workers: None
) -> None:
    """``rdmesh worker --max-jobs 2`` runs two jobs, then exits 0 for its supervisor to start a fresh
    process; a third job stays queued for that process (here canceled, so later tests start clean)."""
    w = stack.start_worker(args=["--max-jobs", "2"])
    stack.wait_worker_ready(w)
    # the worker yields the CPU to the API on a shared machine (WorkerSettings.nice, default 10)
    assert psutil.Process(w.popen.pid).nice() >= psutil.Process().nice() + 10
    ids = [api.submit(*tiny_inputs, params={**TINY, "seed": i}).json()["id"] for i in range(3)]
    for jid in ids[:2]:
        job = api.wait_status(jid, TERMINAL, 120)
        assert job["status"] == "succeeded" and stack.rq_job(jid).worker_name == w.name, job
    assert w.wait(30) == 0, w.tail()
    assert "restarting" not in w.log_path.read_text(errors="replace"), w.tail()
    assert api.job(ids[2])["status"] == "queued"
    assert api.client.delete(f"/jobs/{ids[2]}").status_code == 200
    assert api.wait_status(ids[2], TERMINAL, 10)["status"] == "canceled"
    _registries_empty(stack)


class Supervisor:
    """Starts ``rdmesh worker --max-jobs N`` again whenever it exits, as compose's ``restart:
    unless-stopped`` does in production. (``rdmesh serve`` also restarts a worker that exits, but it
    starts its own Redis and API and passes no ``--max-jobs``, so the test plays the supervisor.)
    It stops after ``generations`` workers, so that no fifth one loads the model for nothing."""

    def __init__(self, stack: Stack, max_jobs: int, generations: int) -> None:
        self.stack = stack
        self.max_jobs = max_jobs
        self.limit = generations
        self.generations: list[Proc] = []
        self.exit_codes: list[int] = []
        self.ready_rss: list[int] = []
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="supervisor", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        try:
            while not self._stop.is_set() and len(self.generations) < self.limit:
                w = self.stack.start_worker(warmup=True, args=["--max-jobs", str(self.max_jobs)])
                self.generations.append(w)
                self.stack.wait_worker_ready(w)
                self.ready_rss.append(psutil.Process(w.pid).memory_info().rss)
                while w.alive() and not self._stop.is_set():
                    time.sleep(0.05)
                if not w.alive():
                    self.exit_codes.append(w.wait(5))
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.error = exc

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=300)

    def by_name(self, name: str) -> Proc:
        return next(w for w in self.generations if w.name == name)


@pytest.mark.slow  # 200 model runs + 4 model loads: measured 22 min (6.6 s/job) on 2 cores shared with training
def test_soak_200_jobs_on_a_recycled_worker(
    api: Api, stack: Stack, tiny_inputs: tuple[Path, Path], own_workers: None
) -> None:
    """200 sequential tiny jobs on one SimpleWorker started with ``--max-jobs 50`` and restarted when it
    exits (:class:`Supervisor`). Each generation serves exactly 50 jobs and exits 0; every job id
    succeeds exactly once (one attempt, one set of outputs); nothing fails, retries or stays queued.

    Memory is the anonymous part of the RSS (heap, tensors: what a leak grows; with no swap the
    kernel cannot page it out), measured after every job; the whole RSS is printed too (its
    file-backed part, the mapped torch/numba libraries, moves with the kernel's page reclaim). Checked:
    after each recycle (a generation's first job) and after its 49th job (the last one it surely is
    still alive for), memory is at most 10 % above the first generation's; within a generation, job
    49 is at most 10 % above job 1. A generation BELOW the first is not a failure: the first one
    may hold numba's JIT (about 60 MiB anonymous when its cache is cold, measured). Without the
    worker's ``malloc_trim`` after each job (worker/memory.py) fresh processes differed by up to 16 %
    from freed heap pages glibc kept (measured: 297, 344, 343, 305 MiB after job 1 of four generations,
    each flat over its 50 jobs); with it, 259 MiB in all four.
    """
    n_gen = SOAK_JOBS // MAX_JOBS
    sup = Supervisor(stack, MAX_JOBS, n_gen)
    sup.start()
    outcomes_before = _outcomes(stack)
    ids: list[str] = []
    runner: dict[str, str] = {}
    mem: dict[str, dict[int, tuple[int, int]]] = {}  # worker -> {ordinal of its job: (RSS, anonymous RSS)}
    t0 = time.monotonic()
    try:
        for i in range(SOAK_JOBS):
            r = api.submit(*tiny_inputs, params={**TINY, "seed": i})
            assert r.status_code == 202, r.text
            jid = r.json()["id"]
            ids.append(jid)
            job = api.wait_status(jid, TERMINAL, 300)
            assert job["status"] == "succeeded", (i, job["error"])
            name = stack.rq_job(jid).worker_name
            runner[jid] = name
            k = sum(1 for j in ids if runner[j] == name)
            pid = sup.by_name(name).pid
            with contextlib.suppress(psutil.NoSuchProcess, FileNotFoundError, ProcessLookupError):
                # after its 50th job the worker exits: nothing to measure then
                mem.setdefault(name, {})[k] = (psutil.Process(pid).memory_info().rss, rss_bytes(pid, "RssAnon"))
            assert sup.error is None, sup.error
        elapsed = time.monotonic() - t0
        wait_until(lambda: len(sup.exit_codes) >= n_gen, 120, "the last generation to exit")
    finally:
        sup.stop()
    assert sup.error is None, sup.error
    gens = [w.name for w in sup.generations]

    def mib(values: list[int]) -> list[int]:
        return [v >> 20 for v in values]

    first = [mem[g][1] for g in gens]
    late = [mem[g][MAX_JOBS - 1] for g in gens]
    anon = [mib([a for _, a in mem[g].values()]) for g in gens]
    print(
        f"soak: {SOAK_JOBS} jobs in {elapsed:.0f} s ({elapsed / SOAK_JOBS:.2f} s/job, {n_gen - 1} recycles); "
        f"exit codes {sup.exit_codes}\n"
        f"  RSS MiB when ready {mib(sup.ready_rss)}, after job 1 {mib([r for r, _ in first])}, "
        f"after job {MAX_JOBS - 1} {mib([r for r, _ in late])}\n"
        f"  anonymous RSS MiB after job 1 {mib([a for _, a in first])}, "
        f"after job {MAX_JOBS - 1} {mib([a for _, a in late])}, "
        f"min-max per generation {[(min(a), max(a)) for a in anon]}"
    )
    assert len(set(ids)) == SOAK_JOBS
    assert [sum(1 for j in ids if runner[j] == g) for g in gens] == [MAX_JOBS] * n_gen
    assert sup.exit_codes == [0] * n_gen
    for values in ([a for _, a in first], [a for _, a in late]):
        assert all(v <= 1.10 * values[0] for v in values), f"grew past the first generation: {mib(values)} MiB"
    for (_, a1), (_, a49), g in zip(first, late, gens, strict=True):
        assert a49 <= 1.10 * a1, f"{g} grew from {a1 >> 20} to {a49 >> 20} MiB over its jobs"
    for jid in ids:
        job = api.job(jid)
        assert job["status"] == "succeeded" and job["metrics"]["attempts"] == 1, job
        _ok_outputs(stack, jid, TINY_OUTPUTS)
    after = _outcomes(stack)
    assert after.get("succeeded", 0) - outcomes_before.get("succeeded", 0) == SOAK_JOBS
    others = {k: v for k, v in after.items() if k != "succeeded"}
    assert others == {k: v for k, v in outcomes_before.items() if k != "succeeded"}, "a soak job failed or retried"
    _registries_empty(stack)


def _outcomes(stack: Stack) -> dict[str, int]:
    from worker.jobs import metrics_key

    raw = stack.redis.client().hgetall(metrics_key("outcomes"))
    return {k.decode(): int(v) for k, v in raw.items()}
