"""A pool of warm validation child processes (``python -m worker.validation``), one request at a time each.

The children import the worker's mesh and video readers (torch, numba, FFmpeg) so the API process
does not. A child is started ahead of need, answers one JSON line per request, and is killed and
replaced when it crashes, hangs past ``timeout_s`` or breaks the protocol; such a request gets a
typed error instead of taking the API down.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import queue
import subprocess
import sys
import threading
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from service.problems import ProblemError
from worker.validation import UploadLimits

log = logging.getLogger("rdmesh.validator")
REPO_ROOT = Path(__file__).resolve().parents[1]


class _Child:
    """One validation process and its pipes."""

    def __init__(self, env: dict[str, str]) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "worker.validation"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=None,  # the child's logs go to the API's stderr
            text=True,
            bufsize=1,
            env=env,
        )
        self.ready = False

    def alive(self) -> bool:
        return self.proc.poll() is None

    def read_line(self, timeout_s: float) -> str:
        """One line from the child, or '' when it died or ``timeout_s`` passed (it is then killed)."""
        timer = threading.Timer(timeout_s, self.kill)
        timer.daemon = True
        timer.start()
        try:
            assert self.proc.stdout is not None
            return self.proc.stdout.readline()
        finally:
            timer.cancel()

    def wait_ready(self, timeout_s: float) -> bool:
        if not self.ready:
            line = self.read_line(timeout_s)
            self.ready = bool(line) and json.loads(line).get("ready") is True
        return self.ready

    def kill(self) -> None:
        if self.alive():
            self.proc.kill()

    def close(self) -> None:
        try:
            if self.proc.stdin:
                self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=5)
        for f in (self.proc.stdout,):
            if f:
                f.close()


class ValidatorPool:
    """``size`` warm children; :meth:`validate` borrows one, sends a request, returns the answer."""

    def __init__(self, size: int = 1, *, timeout_s: float = 30.0, startup_s: float = 180.0) -> None:
        self.size = max(1, size)
        self.timeout_s = timeout_s
        self.startup_s = startup_s
        self.env = dict(os.environ)
        self.env.setdefault("PYTHONUNBUFFERED", "1")
        path = self.env.get("PYTHONPATH", "")
        self.env["PYTHONPATH"] = str(REPO_ROOT) + (os.pathsep + path if path else "")
        self.idle: queue.Queue[_Child] = queue.Queue()
        self.all: list[_Child] = []
        self.lock = threading.Lock()
        self.closed = False
        self.crashes = 0
        self.timeouts = 0

    def start(self) -> None:
        for _ in range(self.size):
            self.idle.put(self._spawn())

    def _spawn(self) -> _Child:
        child = _Child(self.env)
        with self.lock:
            self.all.append(child)
        return child

    def _retire(self, child: _Child) -> None:
        child.kill()
        with contextlib.suppress(Exception):
            child.close()
        with self.lock:
            if child in self.all:
                self.all.remove(child)
        if not self.closed:
            self.idle.put(self._spawn())

    def alive(self) -> int:
        with self.lock:
            return sum(1 for c in self.all if c.alive())

    def validate(
        self, mesh: Path, video: Path, params: dict[str, Any], limits: UploadLimits
    ) -> dict[str, Any]:
        """Validate one upload; return the child's description of it or raise :class:`ProblemError`."""
        try:
            child = self.idle.get(timeout=self.startup_s)
        except queue.Empty:
            raise ProblemError(
                "queue_unavailable",
                "validator_busy",
                "upload validation is saturated; retry later",
                headers={"Retry-After": "5"},
            ) from None
        healthy = False
        try:
            if not child.wait_ready(self.startup_s):
                raise ProblemError(
                    "queue_unavailable",
                    "validator_unavailable",
                    "upload validation did not start",
                    headers={"Retry-After": "5"},
                )
            request = {"mesh": str(mesh), "video": str(video), "params": params, "limits": asdict(limits)}
            t0 = time.monotonic()
            assert child.proc.stdin is not None
            try:
                child.proc.stdin.write(json.dumps(request) + "\n")
                child.proc.stdin.flush()
            except (BrokenPipeError, OSError):
                raise ProblemError(
                    "queue_unavailable",
                    "validator_unavailable",
                    "upload validation restarted",
                    headers={"Retry-After": "1"},
                ) from None
            line = child.read_line(self.timeout_s)
            if not line:
                took = time.monotonic() - t0
                if took >= self.timeout_s * 0.95:
                    self.timeouts += 1
                    raise ProblemError(
                        "invalid_video",
                        "probe_timeout",
                        f"checking the upload took longer than {self.timeout_s:g} s",
                    )
                self.crashes += 1
                raise ProblemError("invalid_video", "probe_crashed", "the upload made its checker crash")
            answer = json.loads(line)
            healthy = True
        finally:
            if healthy:
                self.idle.put(child)
            else:
                self._retire(child)
        if answer.get("ok"):
            return {k: v for k, v in answer.items() if k != "ok"}
        err = answer.get("error") or {}
        code = str(err.get("code", "internal_error"))
        if code == "internal_error":
            log.error("validation failed unexpectedly: %s", err)
        raise ProblemError(code, err.get("reason"), err.get("message"))

    def close(self) -> None:
        self.closed = True
        with self.lock:
            children = list(self.all)
            self.all.clear()
        for c in children:
            try:
                c.close()
            except Exception:  # noqa: BLE001
                c.kill()
