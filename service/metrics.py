"""Prometheus text exposition for ``GET /metrics``: HTTP requests of this process, jobs from Redis.

Request counts and latencies are kept in this process (one series per route template). Job
outcomes and job/stage duration histograms are written to Redis by whichever process ends a job
(worker.jobs), so every API replica reports the same totals; queue depth, running jobs and live
workers are read from RQ at scrape time.
"""

from __future__ import annotations

import threading
import time
from collections import defaultdict
from typing import Any

from worker.jobs import DURATION_BUCKETS, metrics_key

LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class RequestMetrics:
    """Counters and a latency histogram per (method, route)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.count: dict[tuple[str, str, int], int] = defaultdict(int)
        self.latency: dict[tuple[str, str], list[float]] = {}
        self.latency_sum: dict[tuple[str, str], float] = defaultdict(float)

    def observe(self, method: str, route: str, status: int, seconds: float) -> None:
        with self.lock:
            self.count[(method, route, status)] += 1
            buckets = self.latency.setdefault((method, route), [0] * (len(LATENCY_BUCKETS) + 1))
            for i, b in enumerate(LATENCY_BUCKETS):
                if seconds <= b:
                    buckets[i] += 1
            buckets[-1] += 1
            self.latency_sum[(method, route)] += seconds

    def render(self) -> list[str]:
        out = [
            "# HELP rdmesh_http_requests_total HTTP requests answered by this API process.",
            "# TYPE rdmesh_http_requests_total counter",
        ]
        with self.lock:
            for (m, r, s), n in sorted(self.count.items()):
                out.append(f'rdmesh_http_requests_total{{method="{m}",route="{_esc(r)}",status="{s}"}} {n}')
            out += [
                "# HELP rdmesh_http_request_duration_seconds Latency of HTTP requests.",
                "# TYPE rdmesh_http_request_duration_seconds histogram",
            ]
            for (m, r), buckets in sorted(self.latency.items()):
                labels = f'method="{m}",route="{_esc(r)}"'
                for b, n in zip(LATENCY_BUCKETS, buckets, strict=False):
                    out.append(f'rdmesh_http_request_duration_seconds_bucket{{{labels},le="{b}"}} {n}')
                out.append(f'rdmesh_http_request_duration_seconds_bucket{{{labels},le="+Inf"}} {buckets[-1]}')
                out.append(
                    f"rdmesh_http_request_duration_seconds_sum{{{labels}}} {self.latency_sum[(m, r)]:.6f}"
                )
                out.append(f"rdmesh_http_request_duration_seconds_count{{{labels}}} {buckets[-1]}")
        return out


class RequestMetricsMiddleware:
    """Pure ASGI: time every HTTP request and count it under its route template."""

    def __init__(self, app: Any, metrics: RequestMetrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = 500

        async def send_wrapper(message: dict[str, Any]) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            self.metrics.observe(scope["method"], template, status, time.perf_counter() - t0)


def _esc(s: str) -> str:
    return s.replace("\\", "\\\\").replace('"', '\\"')


def job_metrics(redis: Any, queues: list[str], workers_alive: int) -> list[str]:
    """Job series read from Redis (raises on a Redis error: the caller reports ``rdmesh_redis_up 0``)."""
    from rq import Queue
    from rq.registry import StartedJobRegistry

    from worker.jobs import SERIALIZER

    out = ["# HELP rdmesh_queue_depth Jobs waiting in each queue.", "# TYPE rdmesh_queue_depth gauge"]
    running = []
    for q in queues:
        out.append(
            f'rdmesh_queue_depth{{queue="{q}"}} {Queue(q, connection=redis, serializer=SERIALIZER).count}'
        )
        n_running = StartedJobRegistry(q, connection=redis).get_job_count(cleanup=False)  # no cleanup here
        running.append(f'rdmesh_jobs_running{{queue="{q}"}} {n_running}')
    out += [
        "# HELP rdmesh_jobs_running Jobs being run by a worker.",
        "# TYPE rdmesh_jobs_running gauge",
        *running,
    ]
    out += [
        "# HELP rdmesh_workers Workers with a fresh heartbeat.",
        "# TYPE rdmesh_workers gauge",
        f"rdmesh_workers {workers_alive}",
    ]
    outcomes = {k.decode(): int(v) for k, v in (redis.hgetall(metrics_key("outcomes")) or {}).items()}
    out += [
        "# HELP rdmesh_jobs_total Job attempts by outcome (succeeded, failed_<code>, retried_<code>, ...).",
        "# TYPE rdmesh_jobs_total counter",
    ]
    out += [f'rdmesh_jobs_total{{outcome="{_esc(k)}"}} {v}' for k, v in sorted(outcomes.items())]
    out += _histogram(redis, "rdmesh_job_duration_seconds", "Duration of succeeded jobs.", "job", "")
    stage_keys = sorted(k.decode() for k in redis.scan_iter(match=metrics_key("hist:stage:*"), count=100))
    out += [
        "# HELP rdmesh_stage_duration_seconds Duration of pipeline stages of succeeded jobs.",
        "# TYPE rdmesh_stage_duration_seconds histogram",
    ]
    for key in stage_keys:
        stage = key.rsplit(":", 1)[-1]
        out += _histogram(
            redis, "rdmesh_stage_duration_seconds", None, f"stage:{stage}", f'stage="{_esc(stage)}"'
        )
    return out


def _histogram(redis: Any, name: str, help_text: str | None, key: str, labels: str) -> list[str]:
    h = {k.decode(): v.decode() for k, v in (redis.hgetall(metrics_key(f"hist:{key}")) or {}).items()}
    out = [] if help_text is None else [f"# HELP {name} {help_text}", f"# TYPE {name} histogram"]
    sep = "," if labels else ""
    count = int(h.get("count", 0))
    for b in DURATION_BUCKETS:
        out.append(f'{name}_bucket{{{labels}{sep}le="{b}"}} {int(h.get(f"le:{b}", 0))}')
    out.append(f'{name}_bucket{{{labels}{sep}le="+Inf"}} {count}')
    lab = f"{{{labels}}}" if labels else ""
    out.append(f"{name}_sum{lab} {float(h.get('sum', 0.0)):.6f}")
    out.append(f"{name}_count{lab} {count}")
    return out
