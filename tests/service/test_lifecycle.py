"""Jobs end to end with real ``rdmesh worker`` processes: the happy path, many jobs at once, and the
reliability checks of service-anchors.md §7 that apply without Docker (SIGTERM, cancel, kill -9,
timeout, Redis restart).

Tests run in file order on one stack (redis-server with AOF, one API with a 1 s reaper and 3 s
heartbeat TTL); each starts the workers it needs. Slow stages come from the workers' test-only
``RDMESH_STAGE_DELAY_S`` (a sleep at every stage boundary), never from a loaded machine.
Measured figures are printed (``pytest -s``).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from tests.service.stack import Api, Stack, fault_tolerant_stack, wait_until
from worker.pipeline import STAGES
from worker.storage import VIDEO_OUTPUTS

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "examples" / "robot_dance"
HEARTBEAT_TTL_S = 3
TINY = {"steps": 2, "preview": False}
STAGE_ORDER = list(STAGES)


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory, model_weights: Path) -> Iterator[Stack]:
    s = fault_tolerant_stack(tmp_path_factory.mktemp("lifecycle"), model_weights, HEARTBEAT_TTL_S)
    yield s
    s.close()


@pytest.fixture(scope="module")
def api(stack: Stack) -> Api:
    api = stack.start_api()
    api.wait_ready(need_worker=False)
    return api


@pytest.fixture(scope="module")
def strict_api(stack: Stack) -> Api:
    """A second API on the same queue: no retries and a 3 s job timeout."""
    a = stack.start_api(retries=0, job_timeout_s=3)
    a.wait_ready(need_worker=False)
    return a


def _ok_outputs(stack: Stack, job_id: str, expected: tuple[str, ...]) -> None:
    out = stack.job_dir(job_id) / "output"
    assert sorted(p.name for p in out.iterdir()) == sorted(expected)
    assert not (stack.job_dir(job_id) / "work").exists(), "work files of an attempt were left behind"


def _wait_running(api: Api, job_id: str, stage: str, timeout_s: float = 120) -> dict:
    """Until the job runs and has reached ``stage`` (or a later one)."""
    want = STAGE_ORDER.index(stage)

    def reached() -> dict | None:
        j = api.job(job_id)
        s = j["progress"]["stage"]
        ok = j["status"] == "running" and s in STAGE_ORDER and STAGE_ORDER.index(s) >= want
        return j if ok else None

    return wait_until(reached, timeout_s, f"{job_id} running at {stage}")


def _ensure_worker(stack: Stack) -> None:
    """A listening worker for a test that needs one but starts none of its own: the happy path's when it is
    still running, else a new one (a test selected alone, for example by ``-m slow``, runs without the
    happy path before it)."""
    if not any(p.name.startswith("worker") and p.alive() for p in stack.procs):
        stack.wait_worker_ready(stack.start_worker())


# ---------------------------------------------------------------------- happy path
def test_happy_path_bundled_example(api: Api, stack: Stack, gltf_validator) -> None:
    w = stack.start_worker(warmup=True)
    stack.wait_worker_ready(w)
    api.wait_ready()
    r = api.submit(EXAMPLE / "mesh.glb", EXAMPLE / "video.mp4", params={"steps": 2, "preview": False})
    assert r.status_code == 202, r.text
    jid = r.json()["id"]
    job = api.wait_status(jid, ("succeeded", "failed"), 300)
    assert job["status"] == "succeeded", job["error"]
    assert job["outputs"]["preview"] is None and job["expires_at"] and job["completed_at"]
    glb = api.client.get(job["outputs"]["animation"])
    assert glb.status_code == 200 and glb.headers["content-type"] == "model/gltf-binary"
    path = stack.root / "result.glb"
    path.write_bytes(glb.content)
    (report,) = gltf_validator.validate(path)
    assert report["errors"] == 0, [m for m in report["messages"] if m["severity"] == 0]
    rep = api.client.get(job["outputs"]["report"]).json()
    assert rep["output"]["frames"] == 64 and "silhouette_iou" in rep
    part = api.client.get(job["outputs"]["animation"], headers={"Range": "bytes=0-11"})
    assert part.status_code == 206 and part.content == glb.content[:12] and part.content[:4] == b"glTF"
    assert api.client.get(f"/jobs/{jid}/preview.mp4").json()["code"] == "output_not_found"
    m = job["metrics"]
    print(
        f"bundled example: run {m['run_time_s']:.2f} s, compute {m['compute_s']:.2f} s, "
        f"job overhead {m['job_overhead_s'] * 1000:.1f} ms, attempts {m['attempts']}"
    )
    assert m["attempts"] == 1 and m["run_time_s"] - m["compute_s"] < 0.5
    _ok_outputs(stack, jid, ("animation.glb", "report.json"))


@pytest.mark.parametrize(
    "n", [pytest.param(12, id="12-jobs"), pytest.param(50, id="50-jobs", marks=pytest.mark.slow)]
)
def test_many_concurrent_jobs_all_finish(
    api: Api, stack: Stack, tiny_inputs: tuple[Path, Path], n: int
) -> None:
    """Submitted at once, every job reaches a terminal state; none lost, none duplicated."""
    _ensure_worker(stack)
    mesh, video = tiny_inputs
    files = {"mesh": ("m.glb", mesh.read_bytes()), "video": ("v.mp4", video.read_bytes())}
    import httpx

    def post(i: int) -> str:
        with httpx.Client(base_url=api.base_url, timeout=120) as c:
            r = c.post("/animate", files=files, data={"steps": "2", "preview": "false", "seed": str(i)})
            assert r.status_code == 202, r.text
            return r.json()["id"]

    with ThreadPoolExecutor(min(n, 16)) as pool:
        ids = list(pool.map(post, range(n)))
    assert len(set(ids)) == n
    deadline = time.monotonic() + 60 + 15 * n
    final = {}
    while len(final) < n and time.monotonic() < deadline:
        for jid in ids:
            if jid not in final:
                j = api.job(jid)
                if j["status"] in ("succeeded", "failed", "canceled"):
                    final[jid] = j
        time.sleep(0.5)
    assert len(final) == n, f"{n - len(final)} jobs never finished"
    assert [j["status"] for j in final.values()] == ["succeeded"] * n, [j["error"] for j in final.values()]
    gaps = sorted(j["metrics"]["run_time_s"] - j["metrics"]["compute_s"] for j in final.values())
    overhead = sorted(j["metrics"]["job_overhead_s"] for j in final.values())
    print(
        f"{n} jobs: run-compute gap median {gaps[n // 2] * 1000:.1f} ms, max {gaps[-1] * 1000:.1f} ms; "
        f"job-function overhead median {overhead[n // 2] * 1000:.1f} ms"
    )
    assert gaps[-1] < 0.5
    for jid in ids:
        _ok_outputs(stack, jid, ("animation.glb", "report.json"))
    metrics = api.client.get("/metrics").text
    assert (
        'rdmesh_jobs_total{outcome="succeeded"}' in metrics
        and 'rdmesh_stage_duration_seconds_bucket{stage="model"' in metrics
    )


def test_idle_worker_stops_on_sigterm(stack: Stack) -> None:
    for w in [p for p in stack.procs if p.name.startswith("worker") and p.alive()]:
        w.signal(15)
        assert w.wait(30) == 0, w.tail()


# ---------------------------------------------------------------------- SIGTERM, cancel
def test_sigterm_mid_job_finishes_the_job_then_exits_0(
    api: Api, stack: Stack, tiny_inputs: tuple[Path, Path]
) -> None:
    w = stack.start_worker(stage_delay_s=0.4)
    stack.wait_worker_ready(w)
    jid = api.submit(*tiny_inputs, params={"steps": 2}).json()["id"]
    seen: list[tuple[str, float]] = []
    _wait_running(api, jid, "decode_video")
    w.signal(15)  # warm shutdown: finish the current job
    job = api.wait_status(
        jid,
        ("succeeded", "failed", "canceled"),
        120,
        on_poll=lambda j: seen.append((j["progress"]["stage"], j["progress"]["fraction"])),
    )
    assert job["status"] == "succeeded", job["error"]
    assert w.wait(60) == 0, w.tail()
    fractions = [f for _, f in seen]
    stages = [s for s, _ in seen if s in STAGE_ORDER]
    assert fractions == sorted(fractions), "progress went backwards"
    assert [STAGE_ORDER.index(s) for s in stages] == sorted(STAGE_ORDER.index(s) for s in stages)
    assert len(set(stages)) >= 4, set(stages)
    _ok_outputs(stack, jid, VIDEO_OUTPUTS)


def test_cancel_a_running_job_frees_the_worker(
    api: Api, stack: Stack, tiny_inputs: tuple[Path, Path]
) -> None:
    w = stack.start_worker(stage_delay_s=0.4)
    stack.wait_worker_ready(w)
    jid = api.submit(*tiny_inputs, params=TINY).json()["id"]
    _wait_running(api, jid, "decode_video")
    t0 = time.monotonic()
    assert api.client.delete(f"/jobs/{jid}").status_code == 200
    job = api.wait_status(jid, ("canceled", "failed", "succeeded"), 30)
    took = time.monotonic() - t0
    print(f"running job canceled in {took:.2f} s")
    assert job["status"] == "canceled" and job["error"]["code"] == "canceled" and took < 5.0
    assert job["outputs"] is None and not (stack.job_dir(jid) / "output").exists()
    nxt = api.submit(*tiny_inputs, params=TINY).json()["id"]  # the worker takes the next job
    assert api.wait_status(nxt, ("succeeded", "failed"), 120)["status"] == "succeeded"


# ---------------------------------------------------------------------- kill -9
def test_kill9_worker_mid_job_is_retried_on_another_and_succeeds(
    api: Api, stack: Stack, tiny_inputs: tuple[Path, Path]
) -> None:
    other = stack.start_worker(stage_delay_s=0.4)
    stack.wait_worker_ready(other)
    jid = api.submit(*tiny_inputs, params={"steps": 2}).json()["id"]
    _wait_running(api, jid, "segment")
    victim = stack.runner_of(jid)
    victim.kill9()
    t_kill = time.monotonic()
    statuses = []

    def left_running(j: dict) -> bool:
        statuses.append(j["status"])
        return j["status"] != "running" or j["metrics"]["attempts"] >= 2

    wait_until(lambda: left_running(api.job(jid)), 30, "the lost job to leave running")
    detected = time.monotonic() - t_kill
    job = api.wait_status(jid, ("succeeded", "failed"), 120)
    print(
        f"kill -9 mid-job: job left 'running' {detected:.1f} s after the kill "
        f"(heartbeat TTL {HEARTBEAT_TTL_S} s, reaper 1 s); retried -> {job['status']}"
    )
    assert detected < HEARTBEAT_TTL_S + 10
    assert job["status"] == "succeeded" and job["metrics"]["attempts"] == 2, job
    assert stack.rq_job(jid).meta["errors"][0]["code"] == "worker_lost"
    _ok_outputs(stack, jid, VIDEO_OUTPUTS)  # exactly one set of results, no debris of the killed attempt


def test_kill9_without_retries_ends_failed_worker_lost(
    strict_api: Api, stack: Stack, tiny_inputs: tuple[Path, Path]
) -> None:
    _ensure_worker(stack)
    jid = strict_api.submit(*tiny_inputs, params=TINY).json()["id"]
    _wait_running(strict_api, jid, "decode_video")
    stack.runner_of(jid).kill9()
    t_kill = time.monotonic()
    job = strict_api.wait_status(jid, ("failed", "succeeded", "canceled"), 30)
    took = time.monotonic() - t_kill
    print(f"kill -9 with no retry left: failed/{job['error']['code']} {took:.1f} s after the kill")
    assert job["status"] == "failed" and job["error"]["code"] == "worker_lost" and took < HEARTBEAT_TTL_S + 10


# ---------------------------------------------------------------------- timeout
def test_job_timeout_ends_failed_timeout(
    strict_api: Api, api: Api, stack: Stack, tiny_inputs: tuple[Path, Path]
) -> None:
    w = stack.start_worker(stage_delay_s=1.0)
    stack.wait_worker_ready(w)
    jid = strict_api.submit(*tiny_inputs, params=TINY).json()["id"]  # 8 stages x 1 s > 3 s timeout
    job = strict_api.wait_status(jid, ("failed", "succeeded"), 60)
    assert job["status"] == "failed" and job["error"]["code"] == "timeout", job
    assert job["metrics"]["run_time_s"] < 3 + 2
    w.signal(15)
    assert w.wait(30) == 0


def test_job_stuck_past_its_timeout_in_a_c_call_is_killed_and_fails_timeout(
    strict_api: Api, stack: Stack, tiny_inputs: tuple[Path, Path]
) -> None:
    """SIGALRM cannot interrupt it (blocked, as during a long C call): the worker's watchdog kills the
    worker at timeout + grace, and the reaper records ``timeout`` without a retry."""
    w = stack.start_worker(stage_delay_s=30, stage_delay_blocks_alarm=True, hard_timeout_grace_s=2)
    stack.wait_worker_ready(w)
    jid = strict_api.submit(*tiny_inputs, params=TINY).json()["id"]
    wait_until(lambda: strict_api.job(jid)["status"] == "running", 60, "the job to start")
    t0 = time.monotonic()
    job = strict_api.wait_status(jid, ("failed", "succeeded"), 60)
    took = time.monotonic() - t0
    print(
        f"stuck job: failed/{job['error']['code']}/{job['error']['reason']} {took:.1f} s after it started "
        f"(timeout 3 s + grace 2 s + heartbeat TTL {HEARTBEAT_TTL_S} s)"
    )
    assert (job["error"]["code"], job["error"]["reason"]) == ("timeout", "hard_timeout")
    assert took < 3 + 2 + HEARTBEAT_TTL_S + 8
    assert w.wait(10) == -9  # the watchdog killed its own process; a supervisor starts a fresh one


# ---------------------------------------------------------------------- Redis restart
def test_job_finishing_while_redis_is_down_succeeds_and_the_worker_lives(
    api: Api, stack: Stack, tiny_inputs: tuple[Path, Path]
) -> None:
    """The job's last meta write meets a stopped Redis: it waits for the restart instead of failing
    (before: a ConnectionError there took RQ's loop, hence the worker, down)."""
    w = stack.start_worker(stage_delay_s=0.4)
    stack.wait_worker_ready(w)
    jid = api.submit(*tiny_inputs, params=TINY).json()["id"]
    _wait_running(api, jid, "export")
    stack.redis.stop()
    out = stack.storage / "jobs" / jid / "output"
    published = wait_until(lambda: out.is_dir() and any(out.iterdir()), 60, "outputs published with Redis down")
    assert published
    time.sleep(1.5)  # the job is now in its final meta write, retrying
    assert w.alive(), w.tail()
    stack.redis.start()
    job = api.wait_status(jid, ("succeeded", "failed"), 60)
    assert job["status"] == "succeeded", job["error"]
    assert job["metrics"]["attempts"] == 1  # finished by its own attempt, not retried by the reaper
    assert w.alive(), "the worker died with the Redis outage"
    jid2 = api.submit(*tiny_inputs, params={**TINY, "seed": 1}).json()["id"]
    assert api.wait_status(jid2, ("succeeded", "failed"), 120)["status"] == "succeeded"


def test_redis_restart_keeps_queued_and_running_jobs(
    api: Api, stack: Stack, tiny_inputs: tuple[Path, Path]
) -> None:
    workers = [stack.start_worker(), stack.start_worker()]
    for w in workers:
        stack.wait_worker_ready(w)
    ids = [api.submit(*tiny_inputs, params={**TINY, "seed": i}).json()["id"] for i in range(11)]
    wait_until(lambda: any(api.job(i)["status"] == "running" for i in ids), 60, "a job to run")
    stack.redis.stop()
    down_codes = {api.client.get(f"/jobs/{ids[-1]}").status_code for _ in range(5)}
    time.sleep(2)
    stack.redis.start()
    t_up = time.monotonic()
    assert down_codes == {503}
    readable = wait_until(
        lambda: all(api.client.get(f"/jobs/{i}").status_code == 200 for i in ids),
        15,
        "every job readable after the restart",
    )
    assert readable
    first_progress = wait_until(
        lambda: any(api.job(i)["status"] == "succeeded" for i in ids[3:]), 60, "workers to consume again"
    )
    assert first_progress
    consumed_after = time.monotonic() - t_up
    final = [api.wait_status(i, ("succeeded", "failed", "canceled"), 180) for i in ids]
    print(
        f"Redis restart: workers consumed again within {consumed_after:.1f} s; "
        f"{sum(j['status'] == 'succeeded' for j in final)}/11 succeeded, attempts "
        f"{sorted(j['metrics']['attempts'] for j in final)}"
    )
    assert [j["status"] for j in final] == ["succeeded"] * 11, [j["error"] for j in final]
    assert consumed_after < 30
    assert all(w.alive() for w in workers), "a worker died with the Redis restart"
