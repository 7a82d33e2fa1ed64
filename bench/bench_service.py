"""Service benchmarks: the worker's overhead per job, and GET /jobs/{id} latency under 50 pollers.

    python bench/bench_service.py overhead [--jobs 8]      # SimpleWorker (ours) vs RQ's forking Worker
    python bench/bench_service.py polling [--seconds 10]   # p50/p99 of GET /jobs/{id}, worker busy

``overhead``: N tiny jobs are queued directly (no API) and one worker drains them in burst mode;
overhead per job = (worker wall time − Σ pipeline compute) / N, i.e. dequeue, RQ bookkeeping, our
heartbeat, meta writes, storage renames and, for the forking worker, the fork and first-call costs
of each work horse. Both variants load the model before taking jobs; the forking one runs no
inference in its parent (torch's fork rule), so each horse pays its first inference. Measured on
the 2-core dev machine (OMP_NUM_THREADS=1, 8 jobs of ~1 s): SimpleWorker 33 ms/job, forking
Worker 91 ms/job; with OpenMP threads the forking worker's horse deadlocks.

``polling``: a real stack (redis-server, uvicorn, one worker kept busy by slow jobs) and 50 threads
polling one job each for ``--seconds``. Uses the untrained bundle unless model/weights exists.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _weights(tmp: Path) -> Path:
    bundled = REPO / "model" / "weights" / "small.safetensors"
    if bundled.is_file():
        return bundled
    import torch

    from model.config import preset
    from model.dit import RDMeshDiT
    from model.flow import LatentStats
    from model.train.bundle import save_bundle
    from model.vae import RDMeshVAE
    from model.video import SilhouetteEncoder, silhouette_encoder_config

    torch.manual_seed(0)
    cfg = preset("small")
    return save_bundle(
        tmp / "untrained.safetensors",
        cfg,
        RDMeshVAE(cfg.vae),
        RDMeshDiT(cfg.dit),
        SilhouetteEncoder(silhouette_encoder_config(cfg)),
        LatentStats.identity(cfg.vae.latent_dim, cfg.vae.latent_dim_x1),
    )


def _queue_jobs(settings, n: int, mesh: Path, video: Path) -> list[str]:
    """Write n job directories and enqueue them the way the API does (JobService.submit, no HTTP)."""
    import shutil

    from redis import Redis

    from service.jobstore import JobService
    from service.uploads import ReceivedFile, ReceivedForm
    from worker.params import AnimateParams

    svc = JobService(settings, Redis.from_url(settings.redis_url), settings.storage())
    ids = []
    for i in range(n):
        up = svc.storage.new_upload_dir()
        shutil.copy(mesh, up / "mesh.glb")
        shutil.copy(video, up / "video.mp4")
        form = ReceivedForm(
            files={
                "mesh": ReceivedFile(up / "mesh.glb", 1, b"", f"m{i}"),
                "video": ReceivedFile(up / "video.mp4", 1, b"", f"v{i}"),
            }
        )
        res, _ = svc.submit(
            up,
            form,
            AnimateParams(steps=2, preview=False, seed=i),
            {
                "mesh": {"bytes": 1, "sha256": "", "format": "glb"},
                "video": {"bytes": 1, "sha256": "", "format": "mov"},
            },
            idempotency_key=None,
            owner="",
        )
        ids.append(res["id"])
    return ids


def overhead(args: argparse.Namespace) -> None:
    from redis import Redis
    from rq import Worker
    from rq.job import Job

    from service.settings import Settings
    from tests.service.stack import RedisServer
    from worker import jobs, pipeline
    from worker.rqworker import AnimationWorker, load_model, write_sample_inputs

    with tempfile.TemporaryDirectory(prefix="rdmesh-bench-") as d:
        tmp = Path(d)
        redis = RedisServer(tmp / "redis")
        try:
            weights = _weights(tmp)
            mesh, video = write_sample_inputs(tmp / "in", side=10, frames=16, size=64)
            results = {}
            for kind in args.kinds:
                settings = Settings(
                    redis_url=redis.url,
                    storage_root=tmp / f"storage-{kind}",
                    weights=weights,
                    heartbeat_interval_s=10,
                    reaper_interval_s=10,
                    job_timeout_s=60,
                    retries=0,
                )
                wsettings = jobs.WorkerSettings(
                    **settings.model_dump(include=set(jobs.QueueSettings.model_fields)),
                    weights=weights,
                    warmup=(kind == "simple"),
                )
                jobs.configure_worker(wsettings)
                pipeline._RUNNERS.clear()
                load_model(wsettings)
                ids = _queue_jobs(settings, args.jobs, mesh, video)
                conn = Redis.from_url(redis.url)
                queue = settings.queue_name("small")
                if kind == "simple":
                    w = AnimationWorker([queue], connection=conn, settings=wsettings)
                else:
                    w = Worker([queue], connection=conn, serializer=jobs.SERIALIZER)
                t0 = time.perf_counter()
                w.work(burst=True, logging_level="WARNING")
                wall = time.perf_counter() - t0
                metas = [Job.fetch(i, connection=conn, serializer=jobs.SERIALIZER).meta for i in ids]
                if not all(m.get("outcome") == "succeeded" for m in metas):
                    ok = sum(m.get("outcome") == "succeeded" for m in metas)
                    print(
                        f"{kind:6s} worker: only {ok}/{args.jobs} jobs succeeded in {wall:.0f} s "
                        "(a work horse that hangs is killed at the job timeout)"
                    )
                    continue
                compute = sum(m["metrics"]["compute_s"] for m in metas)
                per_job = (wall - compute) / args.jobs
                results[kind] = per_job
                print(
                    f"{kind:6s} worker: {args.jobs} jobs in {wall:.2f} s, pipeline compute {compute:.2f} s, "
                    f"overhead {per_job * 1000:.0f} ms/job (mean compute {compute / args.jobs:.2f} s/job)"
                )
            print(json.dumps({"overhead_s_per_job": {k: round(v, 4) for k, v in results.items()}}))
        finally:
            redis.stop(kill=True)


def polling(args: argparse.Namespace) -> None:
    from tests.service.stack import Stack
    from worker.rqworker import write_sample_inputs

    with tempfile.TemporaryDirectory(prefix="rdmesh-bench-") as d:
        tmp = Path(d)
        stack = Stack(tmp / "stack", _weights(tmp))
        try:
            api = stack.start_api()
            worker = stack.start_worker(stage_delay_s=2.0)  # keeps the worker busy for the whole run
            stack.wait_worker_ready(worker)
            api.wait_ready()
            mesh, video = write_sample_inputs(tmp / "in", side=10, frames=16, size=64)
            ids = [
                api.submit(mesh, video, params={"steps": 2, "preview": False, "seed": i}).json()["id"]
                for i in range(5)
            ]
            for interval in (1.0, 0.0):  # each poller once a second (Retry-After: 1), then back to back
                _poll_run(api, ids, args.pollers, args.seconds, interval)
        finally:
            stack.close()


def _poll_run(api, ids: list[str], pollers: int, seconds: float, interval: float) -> None:
    import httpx

    lat: list[float] = []
    errors = [0]
    lock = threading.Lock()
    start = time.monotonic() + 1.0  # the first second (threads and connections starting) is not counted
    end = start + seconds
    server0 = _server_histogram(api)

    def poll(k: int) -> None:
        time.sleep(interval * k / pollers)  # spread the pollers over the interval
        with httpx.Client(base_url=api.base_url, timeout=10) as c:
            while time.monotonic() < end:
                t0 = time.perf_counter()
                r = c.get(f"/jobs/{ids[k % len(ids)]}")
                dt = time.perf_counter() - t0
                if time.monotonic() >= start:
                    with lock:
                        lat.append(dt)
                        errors[0] += r.status_code != 200
                if interval:
                    time.sleep(max(0.0, interval - dt))

    threads = [threading.Thread(target=poll, args=(k,)) for k in range(pollers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    lat.sort()
    p = statistics.quantiles(lat, n=100)
    mode = f"each every {interval:g} s" if interval else "back to back"
    statuses = sorted({api.job(i)["status"] for i in ids})
    server = {b: n - server0.get(b, 0) for b, n in _server_histogram(api).items()}
    total = server.get(float("inf"), 0)
    s50 = next((b for b, n in sorted(server.items()) if n >= 0.5 * total), float("nan"))
    s99 = next((b for b, n in sorted(server.items()) if n >= 0.99 * total), float("nan"))
    print(
        f"GET /jobs/{{id}}, {pollers} pollers {mode}: {len(lat)} requests ({len(lat) / seconds:.0f}/s), "
        f"client p50 {p[49] * 1000:.1f} ms, p99 {p[98] * 1000:.1f} ms, max {lat[-1] * 1000:.1f} ms, "
        f"non-200 {errors[0]}; in the API: p50 <= {s50 * 1000:g} ms, p99 <= {s99 * 1000:g} ms (histogram "
        f"buckets); jobs {statuses}"
    )


def _server_histogram(api) -> dict[float, int]:
    """Cumulative bucket counts of the API's own latency histogram for GET /jobs/{job_id}."""
    out: dict[float, int] = {}
    prefix = 'rdmesh_http_request_duration_seconds_bucket{method="GET",route="/jobs/{job_id}"'
    for line in api.client.get("/metrics").text.splitlines():
        if line.startswith(prefix):
            le = line.split('le="')[1].split('"')[0]
            out[float("inf") if le == "+Inf" else float(le)] = int(float(line.rsplit(" ", 1)[1]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    o = sub.add_parser("overhead")
    o.add_argument("--jobs", type=int, default=8)
    o.add_argument(
        "--worker",
        dest="kinds",
        action="append",
        choices=["simple", "fork"],
        help="which worker (repeatable); default: each in its own process",
    )
    p = sub.add_parser("polling")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--pollers", type=int, default=50)
    args = ap.parse_args()
    if args.cmd == "overhead" and not args.kinds:
        # A fresh process each, both single-threaded: with torch's OpenMP pool started in the parent
        # (model construction runs parallel ops), a forked work horse deadlocks in its first parallel
        # op (gomp_team_barrier_wait_end); `--worker fork` alone reproduces that.
        import os
        import subprocess

        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        for kind in ("simple", "fork"):
            cmd = [sys.executable, __file__, "overhead", "--jobs", str(args.jobs), "--worker", kind]
            try:
                subprocess.run(cmd, timeout=600, check=False, env=env)
            except subprocess.TimeoutExpired:
                print(f"{kind} worker: did not finish {args.jobs} jobs within 600 s")
        return
    {"overhead": overhead, "polling": polling}[args.cmd](args)


if __name__ == "__main__":
    main()
