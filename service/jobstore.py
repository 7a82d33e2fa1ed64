"""Jobs on top of RQ and storage: submit (with idempotency and admission), read, cancel, find outputs.

The job resource is built from three sources and never shows RQ's own statuses:
RQ's job hash (status, timestamps, ``meta`` with progress, errors and metrics written by the
worker), the manifest written at submit (``job.json``: params, inputs, owner) and, once terminal,
``status.json`` (completion and expiry; it outlives the Redis hash, so a job lost from Redis
after it finished is still reported truthfully). RQ statuses map as queued/deferred/scheduled/
created → queued, started → running, finished → succeeded, failed → failed (or canceled when the
job stopped on its cancel flag), stopped/canceled → canceled.
"""

from __future__ import annotations

import hashlib
import json
import time
import uuid
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from redis import Redis
from rq import Callback, Queue, Retry
from rq.exceptions import NoSuchJobError
from rq.job import Job as RQJob
from rq.job import JobStatus as RQStatus

from service.problems import ProblemError
from service.settings import Settings
from service.uploads import ReceivedForm
from worker.jobs import (
    FAILURE_CALLBACK,
    JOB_FUNCTION,
    KEY_PREFIX,
    SERIALIZER,
    cancel_key,
    iso,
    utcnow,
)
from worker.params import AnimateParams
from worker.storage import LocalStorage, valid_job_id

_QUEUED = {
    RQStatus.QUEUED,
    RQStatus.DEFERRED,
    RQStatus.SCHEDULED,
    RQStatus.CREATED,
    RQStatus.READY_TO_ENQUEUE,
    RQStatus.RATE_LIMITED,
}


def new_job_id() -> str:
    return "j_" + uuid.uuid4().hex


def owner_of(api_key: str | None) -> str:
    """A stable, non-secret id of the caller (empty without API keys)."""
    return hashlib.sha256(api_key.encode()).hexdigest()[:16] if api_key else ""


class JobService:
    """Submit, read and cancel jobs."""

    def __init__(self, settings: Settings, redis: Redis, storage: LocalStorage) -> None:
        self.settings = settings
        self.redis = redis
        self.storage = storage
        self._manifests: dict[str, dict[str, Any]] = {}

    def queue(self, preset: str) -> Queue:
        return Queue(self.settings.queue_name(preset), connection=self.redis, serializer=SERIALIZER)

    # ------------------------------------------------------------------ admission
    def queue_depth(self) -> int:
        return sum(self.queue(p).count for p in ("small", "official"))

    def check_capacity(self) -> None:
        """503 with Retry-After when the queues hold ``max_queue_depth`` jobs already."""
        depth = self.queue_depth()
        if depth >= self.settings.max_queue_depth:
            raise ProblemError(
                "queue_unavailable",
                "queue_full",
                f"{depth} jobs are waiting (limit {self.settings.max_queue_depth}); retry later",
                headers={"Retry-After": str(self.settings.retry_after_s)},
            )

    # ------------------------------------------------------------------ submit
    def submit(
        self,
        upload_dir: Path,
        form: ReceivedForm,
        params: AnimateParams,
        inputs: dict[str, Any],
        *,
        idempotency_key: str | None,
        owner: str,
    ) -> tuple[dict[str, Any], bool]:
        """Queue a validated upload; return ``(job resource, replayed)``.

        With an ``Idempotency-Key``, the first request with that key (per owner) creates the job and
        every later one with the same payload gets that job back (``replayed``); a different payload
        under the same key is refused (422).
        """
        params_json = json.dumps(params.model_dump(mode="json"), sort_keys=True)
        fingerprint = hashlib.sha256(
            "\n".join([form.files["mesh"].sha256, form.files["video"].sha256, params_json]).encode()
        ).hexdigest()
        job_id = new_job_id()
        idem_key = None
        if idempotency_key is not None:
            idem_key = (
                f"{KEY_PREFIX}:idem:" + hashlib.sha256(f"{owner}\0{idempotency_key}".encode()).hexdigest()
            )
            record = json.dumps({"job_id": job_id, "fingerprint": fingerprint})
            if not self.redis.set(idem_key, record, nx=True, ex=self.settings.retention_s):
                return self._replay(idem_key, fingerprint, owner), True

        created = utcnow()
        manifest = {
            "id": job_id,
            "created_at": iso(created),
            "params": params.model_dump(mode="json"),
            "inputs": inputs,
            "owner": owner,
            "fingerprint": fingerprint,
        }
        try:
            self.storage.accept_upload(upload_dir, job_id, manifest)
            s = self.settings
            self.queue(params.preset).enqueue(
                JOB_FUNCTION,
                job_id,
                job_id=job_id,
                job_timeout=s.job_timeout_s,
                result_ttl=s.retention_s,
                failure_ttl=s.retention_s,
                retry=Retry(max=s.retries) if s.retries > 0 else None,
                on_failure=Callback(FAILURE_CALLBACK),
                meta={"attempts": 0},
                description=f"animate {job_id}",
            )
        except BaseException:
            self.storage.discard_job(job_id)
            if idem_key is not None:
                self.redis.delete(idem_key)
            raise
        return self.resource(job_id, owner), False

    def _replay(self, idem_key: str, fingerprint: str, owner: str) -> dict[str, Any]:
        deadline = time.monotonic() + self.settings.idempotency_wait_s
        while True:
            raw = self.redis.get(idem_key)
            if raw is None:
                raise ProblemError(
                    "queue_unavailable",
                    "idempotency_in_flight",
                    "the first request with this Idempotency-Key did not complete; retry",
                    headers={"Retry-After": "1"},
                )
            record = json.loads(raw)
            if record["fingerprint"] != fingerprint:
                raise ProblemError(
                    "invalid_parameters",
                    "idempotency_key_reused",
                    "this Idempotency-Key was used with a different request",
                )
            job_id = record["job_id"]
            if RQJob.exists(job_id, connection=self.redis):
                return self.resource(job_id, owner)
            if time.monotonic() > deadline:
                raise ProblemError(
                    "queue_unavailable",
                    "idempotency_in_flight",
                    "the first request with this Idempotency-Key is still being processed",
                    headers={"Retry-After": "1"},
                )
            time.sleep(0.05)

    # ------------------------------------------------------------------ read
    def _fetch(self, job_id: str) -> RQJob | None:
        try:
            return RQJob.fetch(job_id, connection=self.redis, serializer=SERIALIZER)
        except NoSuchJobError:
            return None

    def _manifest(self, job_id: str, owner: str) -> dict[str, Any]:
        manifest = self._manifests.get(job_id)
        if manifest is None and valid_job_id(job_id):
            manifest = self.storage.read_manifest(job_id)
            if manifest is not None:  # written once before the job is queued, never changed: cacheable
                if len(self._manifests) >= 4096:
                    self._manifests.pop(next(iter(self._manifests)))
                self._manifests[job_id] = manifest
        if manifest is None or manifest.get("owner", "") != owner:
            raise ProblemError("job_not_found", "unknown_id", f"no job {job_id!r}")
        return manifest

    def resource(self, job_id: str, owner: str) -> dict[str, Any]:
        """The job resource (``service.schemas.Job``); 404 unknown, 410 expired."""
        manifest = self._manifest(job_id, owner)
        job = self._fetch(job_id)
        rq_status = job.get_status(refresh=False) if job is not None else None
        # status.json exists once the job is terminal; a queued or running job has none to read
        status_doc = (
            None
            if rq_status in _QUEUED or rq_status == RQStatus.STARTED
            else self.storage.read_status(job_id)
        )
        if status_doc and time.time() >= float(status_doc.get("expires_at_unix", float("inf"))):
            raise ProblemError(
                "job_expired",
                "retention",
                f"job {job_id} expired at {status_doc.get('expires_at')}",
                expires_at=status_doc.get("expires_at"),
            )
        base = {
            "id": job_id,
            "created_at": manifest["created_at"],
            "params": manifest["params"],
            "inputs": manifest["inputs"],
            "urls": {"get": f"/jobs/{job_id}", "cancel": f"/jobs/{job_id}"},
            "queue_position": None,
        }
        if job is None:
            return {**base, **self._from_status_doc(status_doc, manifest)}
        meta = job.meta or {}
        status = _map_status(rq_status, meta)
        planned = (manifest.get("inputs", {}).get("video") or {}).get("windows")
        progress = meta.get("progress") or {"stage": "queued", "fraction": 0.0, "updated_at": None}
        progress = {"windows": planned, **progress}
        if status == "queued":
            progress = {"stage": "queued", "fraction": 0.0, "updated_at": progress.get("updated_at"),
                        "windows": planned}
            try:
                pos = job.get_position()
            except Exception:  # noqa: BLE001 - scheduled for retry: not in the list
                pos = None
            base["queue_position"] = pos
        elif status == "succeeded":
            progress = {**progress, "stage": "done", "fraction": 1.0}
        started = job.started_at
        ended = job.ended_at if status in ("succeeded", "failed", "canceled") else None
        metrics = dict(meta.get("metrics") or {})
        metrics["attempts"] = int(meta.get("attempts", 0))
        created = _parse_iso(manifest["created_at"])
        if started is not None and created is not None:
            metrics["queue_time_s"] = round(max(0.0, (_aware(started) - created).total_seconds()), 4)
        if started is not None and ended is not None:
            metrics["run_time_s"] = round(max(0.0, (_aware(ended) - _aware(started)).total_seconds()), 4)
        error = None
        if status in ("failed", "canceled"):
            error = meta.get("error") or (
                {"code": "canceled", "reason": "requested", "message": "the job was canceled"}
                if status == "canceled"
                else {"code": "internal_error", "reason": None, "message": "the job failed"}
            )
        return {
            **base,
            "status": status,
            "progress": progress,
            "started_at": iso(started) if status != "queued" else None,
            "completed_at": (status_doc or {}).get("completed_at") or iso(ended),
            "expires_at": (status_doc or {}).get("expires_at"),
            "error": error,
            "outputs": self._outputs(job_id, meta.get("outputs")) if status == "succeeded" else None,
            "metrics": metrics,
        }

    def _from_status_doc(self, doc: dict[str, Any] | None, manifest: dict[str, Any]) -> dict[str, Any]:
        if doc is None:  # accepted, but Redis lost it before it finished (e.g. restarted without its AOF)
            return {
                "status": "failed",
                "progress": {"stage": "queued", "fraction": 0.0, "updated_at": None},
                "error": {
                    "code": "job_lost",
                    "reason": "queue_state_lost",
                    "message": "the queue lost this job before it finished; submit it again",
                },
                "outputs": None,
                "metrics": {"attempts": 0},
            }
        status = doc.get("status", "failed")
        return {
            "status": status,
            "progress": {
                "stage": "done" if status == "succeeded" else "stopped",
                "fraction": 1.0 if status == "succeeded" else 0.0,
                "updated_at": doc.get("completed_at"),
                "windows": (doc.get("metrics") or {}).get("windows")
                or (manifest.get("inputs", {}).get("video") or {}).get("windows"),
            },
            "completed_at": doc.get("completed_at"),
            "expires_at": doc.get("expires_at"),
            "error": doc.get("error"),
            "outputs": self._outputs(manifest["id"], doc.get("outputs")) if status == "succeeded" else None,
            "metrics": doc.get("metrics") or {"attempts": 0},
        }

    def _outputs(self, job_id: str, names: list[str] | None) -> dict[str, Any]:
        names = names or []
        return {
            "animation": f"/jobs/{job_id}/animation.glb",
            "posed": f"/jobs/{job_id}/posed.glb" if "posed.glb" in names else None,
            "preview": f"/jobs/{job_id}/preview.mp4" if "preview.mp4" in names else None,
            "report": f"/jobs/{job_id}/report.json",
        }

    def output_path(self, job_id: str, name: str, owner: str) -> Path:
        """The file of a succeeded job's output; 409 before success, 410 after expiry."""
        res = self.resource(job_id, owner)
        if res["status"] != "succeeded":
            raise ProblemError(
                "job_not_finished",
                res["status"],
                f"job {job_id} is {res['status']}; outputs exist once it succeeded",
                job_status=res["status"],
            )
        path = self.storage.job(job_id).output_file(name)
        if not path.is_file():
            raise ProblemError("output_not_found", name, f"job {job_id} has no {name}")
        return path

    # ------------------------------------------------------------------ cancel
    def cancel(self, job_id: str, owner: str) -> dict[str, Any]:
        """Cancel: a queued job never starts; a running one stops at its next stage boundary; else no-op."""
        res = self.resource(job_id, owner)
        if res["status"] in ("succeeded", "failed", "canceled"):
            return res
        self.redis.set(cancel_key(job_id), "1", ex=self.settings.retention_s)
        job = self._fetch(job_id)
        if job is not None and job.get_status() in _QUEUED:
            job.meta.update(
                {
                    "outcome": "canceled",
                    "error": {"code": "canceled", "reason": "requested", "message": "the job was canceled"},
                }
            )
            job.save_meta()
            job.cancel()
            self.redis.expire(job.key, self.settings.retention_s)
            from worker.jobs import status_record

            self.storage.write_status(
                job_id, status_record("canceled", utcnow(), self.settings, error=job.meta["error"])
            )
        return self.resource(job_id, owner)


def _map_status(rq_status: Any, meta: dict[str, Any]) -> str:
    if rq_status == RQStatus.FINISHED:
        return "succeeded"
    if rq_status == RQStatus.FAILED:
        return "canceled" if meta.get("outcome") == "canceled" else "failed"
    if rq_status in (RQStatus.STOPPED, RQStatus.CANCELED):
        return "canceled"
    if rq_status == RQStatus.STARTED:
        return "running"
    return "queued"


def _aware(dt: datetime) -> datetime:
    return dt if dt.tzinfo is not None else dt.replace(tzinfo=UTC)


def _parse_iso(s: str | None) -> datetime | None:
    if not s:
        return None
    return datetime.fromisoformat(s.replace("Z", "+00:00"))
