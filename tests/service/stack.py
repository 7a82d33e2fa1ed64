"""Real processes for the service tests: a private redis-server, uvicorn with the API, ``rdmesh worker``s.

Everything listens on loopback ports chosen by the kernel (never 6379), runs in its own session
(so a test can kill -9 a whole process group), logs to files under the test's directory, and is
torn down by :meth:`Stack.close` (SIGTERM, then SIGKILL after a bound). Waits are bounded.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import httpx

REPO = Path(__file__).resolve().parents[2]
REDIS_SERVER = "/usr/bin/redis-server"


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_until(predicate: Callable[[], Any], timeout_s: float, what: str, interval_s: float = 0.1) -> Any:
    """Poll ``predicate`` until it returns a truthy value; fail the test after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    last_exc: Exception | None = None
    while time.monotonic() < deadline:
        try:
            value = predicate()
            if value:
                return value
        except Exception as exc:  # noqa: BLE001 - keep polling
            last_exc = exc
        time.sleep(interval_s)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what} (last error: {last_exc!r})")


def rss_bytes(pid: int, field: str = "VmRSS") -> int:
    """Resident set size of a process (Linux /proc); ``field="RssAnon"``: its anonymous part only."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError(f"no {field} for pid {pid}")


class Proc:
    """A child process in its own session, logging to a file."""

    def __init__(self, name: str, cmd: list[str], env: dict[str, str], log_dir: Path) -> None:
        self.name = name
        self.log_path = log_dir / f"{name}.log"
        self.log = open(self.log_path, "ab")  # noqa: SIM115 - closed in stop()
        self.popen = subprocess.Popen(
            cmd, env=env, stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True, cwd=str(REPO)
        )

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def signal(self, sig: int) -> None:
        if self.alive():
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.popen.pid, sig)

    def kill9(self) -> None:
        """SIGKILL the whole process group (the process and any child it started)."""
        self.signal(signal.SIGKILL)
        self.popen.wait(timeout=10)

    def wait(self, timeout_s: float) -> int:
        return self.popen.wait(timeout=timeout_s)

    def stop(self, timeout_s: float = 15.0) -> int | None:
        self.signal(signal.SIGTERM)
        try:
            self.popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.signal(signal.SIGKILL)
            self.popen.wait(timeout=10)
        self.log.close()
        return self.popen.returncode

    def tail(self, n: int = 40) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except FileNotFoundError:
            return ""


class RedisServer:
    """A private redis-server; ``appendonly`` keeps its state across :meth:`restart`."""

    def __init__(self, directory: Path, *, appendonly: bool = False, appendfsync: str = "everysec") -> None:
        self.dir = directory
        self.dir.mkdir(parents=True, exist_ok=True)
        self.port = free_port()
        self.appendonly = appendonly
        self.appendfsync = appendfsync
        self.proc: Proc | None = None
        self.start()

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> None:
        cmd = [
            REDIS_SERVER,
            "--port",
            str(self.port),
            "--bind",
            "127.0.0.1",
            "--dir",
            str(self.dir),
            "--save",
            "",
            "--appendonly",
            "yes" if self.appendonly else "no",
            "--appendfsync",
            self.appendfsync,
            "--maxmemory-policy",
            "noeviction",
        ]
        self.proc = Proc(f"redis-{self.port}", cmd, dict(os.environ), self.dir)
        from redis import Redis

        wait_until(lambda: Redis.from_url(self.url, socket_connect_timeout=0.5).ping(), 15, "redis-server")

    def stop(self, kill: bool = False) -> None:
        assert self.proc is not None
        if kill:
            self.proc.kill9()
        else:
            self.proc.stop()

    def restart(self) -> None:
        self.stop()
        self.start()

    def client(self) -> Any:
        from redis import Redis

        return Redis.from_url(self.url)


class Stack:
    """Redis + storage + any number of API and worker processes sharing them."""

    def __init__(self, root: Path, weights: Path, *, appendonly: bool = True, **settings: Any) -> None:
        self.root = root
        self.logs = root / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.storage = root / "storage"
        self.weights = weights
        self.redis = RedisServer(root / "redis", appendonly=appendonly)
        self.settings = {
            "heartbeat_interval_s": 0.5,
            "heartbeat_ttl_s": 3,
            "reaper_interval_s": 1.0,
            "retention_s": 3600,
            **settings,
        }
        self.procs: list[Proc] = []
        self.clients: list[httpx.Client] = []
        self._n = 0

    def env(self, **settings: Any) -> dict[str, str]:
        env = dict(os.environ)
        merged = {**self.settings, **settings}
        env.update({f"RDMESH_{k.upper()}": str(v) for k, v in merged.items()})
        env["RDMESH_REDIS_URL"] = self.redis.url
        env["RDMESH_STORAGE_ROOT"] = str(self.storage)
        env["RDMESH_WEIGHTS"] = str(self.weights)
        env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        env.setdefault("OMP_NUM_THREADS", "2")
        return env

    def _name(self, kind: str) -> str:
        self._n += 1
        return f"{kind}{self._n}"

    def start_api(self, **settings: Any) -> Api:
        port = free_port()
        cmd = [
            sys.executable,
            "-m",
            "uvicorn",
            "service.app:app",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--log-level",
            "warning",
        ]
        proc = Proc(self._name("api"), cmd, self.env(**settings), self.logs)
        self.procs.append(proc)
        api = Api(proc, f"http://127.0.0.1:{port}")
        self.clients.append(api.client)
        wait_until(lambda: api.client.get("/healthz").status_code == 200 or not proc.alive(), 60, "API start")
        assert proc.alive(), proc.tail()
        return api

    def start_worker(self, *, warmup: bool = False, args: Sequence[str] = (), **settings: Any) -> Proc:
        """An ``rdmesh worker`` named like its log file (a job's RQ ``worker_name`` says who runs it).

        ``args``: more command-line options of ``rdmesh worker`` (``["--max-jobs", "50"]``).
        """
        name = self._name("worker")
        cmd = [
            sys.executable,
            "-c",
            "from worker.cli import main; main()",
            "worker",
            "--log-level",
            "INFO",
            "--name",
            name,
            *args,
        ]
        proc = Proc(name, cmd, self.env(warmup=str(warmup).lower(), **settings), self.logs)
        self.procs.append(proc)
        return proc

    def wait_worker_ready(self, worker: Proc, timeout_s: float = 240.0) -> None:
        """Until the worker has loaded its model and listens on its queue."""
        wait_until(
            lambda: "Listening on" in worker.log_path.read_text(errors="replace") or not worker.alive(),
            timeout_s,
            f"{worker.name} ready",
        )
        assert worker.alive(), worker.tail()

    def job_dir(self, job_id: str) -> Path:
        return self.storage / "jobs" / job_id

    def rq_job(self, job_id: str) -> Any:
        from rq.job import Job

        return Job.fetch(job_id, connection=self.redis.client(), serializer="rq.serializers.JSONSerializer")

    def runner_of(self, job_id: str) -> Proc:
        """The worker process running ``job_id`` now."""
        name = self.rq_job(job_id).worker_name
        return next(p for p in self.procs if p.name == name)

    def close(self) -> None:
        for c in self.clients:
            c.close()
        for p in reversed(self.procs):
            p.stop(timeout_s=20)
        if self.redis.proc is not None and self.redis.proc.alive():
            self.redis.stop(kill=True)


class Api:
    """An API process and an HTTP client for it."""

    def __init__(self, proc: Proc, base_url: str) -> None:
        self.proc = proc
        self.base_url = base_url
        self.client = httpx.Client(base_url=base_url, timeout=60.0)

    def wait_ready(self, timeout_s: float = 240.0, need_worker: bool = True) -> dict[str, Any]:
        def ready() -> dict[str, Any] | None:
            r = self.client.get("/readyz")
            body = r.json()
            checks = body.get("checks", {})
            ok = checks.get("validator", {}).get("ok") and checks.get("redis", {}).get("ok")
            if need_worker:
                ok = ok and checks.get("workers", {}).get("ok")
            return body if ok else None

        return wait_until(ready, timeout_s, "API ready", interval_s=0.25)

    def submit(
        self,
        mesh: Path,
        video: Path,
        params: dict[str, Any] | None = None,
        headers: dict[str, str] | None = None,
        **fields: str,
    ) -> httpx.Response:
        files = {"mesh": ("mesh.glb", mesh.read_bytes()), "video": ("video.mp4", video.read_bytes())}
        data = dict(fields)
        if params is not None:
            data["params"] = json.dumps(params)
        return self.client.post("/animate", files=files, data=data, headers=headers or {})

    def job(self, job_id: str) -> dict[str, Any]:
        r = self.client.get(f"/jobs/{job_id}")
        assert r.status_code == 200, r.text
        return r.json()

    def wait_status(
        self,
        job_id: str,
        statuses: tuple[str, ...],
        timeout_s: float,
        on_poll: Callable[[dict[str, Any]], None] | None = None,
    ) -> dict[str, Any]:
        def poll() -> dict[str, Any] | None:
            j = self.job(job_id)
            if on_poll is not None:
                on_poll(j)
            return j if j["status"] in statuses else None

        return wait_until(poll, timeout_s, f"job {job_id} in {statuses}", interval_s=0.1)


def fault_tolerant_stack(root: Path, model_weights: Path, heartbeat_ttl_s: float = 3) -> Stack:
    """The stack of the lifecycle and reliability tests: AOF on, a short heartbeat TTL, a fast reaper,
    120 s job timeout. Skips the test when ``redis-server`` is not installed."""
    import pytest

    if not Path("/usr/bin/redis-server").exists():
        pytest.skip("redis-server is not installed")
    return Stack(
        root,
        model_weights,
        appendonly=True,
        heartbeat_ttl_s=heartbeat_ttl_s,
        heartbeat_interval_s=0.5,
        reaper_interval_s=1.0,
        job_timeout_s=120,
    )
