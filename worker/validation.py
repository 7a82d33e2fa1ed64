"""Upload validation before a job is queued, run in a separate process (``python -m worker.validation``).

The API never imports torch and never lets FFmpeg or a crafted glTF run inside its own process:
it keeps a few of these child processes warm (service/validator.py) and sends each one request
per line on stdin; the answer is one JSON line on stdout. A child that crashes or runs past its
time is killed and replaced; the request gets a typed error.

The checks are the worker's own, so an accepted upload never fails later for a reason found here:
:func:`worker.meshio.load_mesh` with the vertex and byte limits (structure, accessor bounds,
triangles, finite positions, welding), :func:`worker.video.probe_video` with the video limits, and
the decode of the frames of the job's first window (at most T, from ``start``/``span``) at a reduced
size, which is what catches a stream that only breaks after its first frame; a longer video's frames
are counted from its packets (no decoding) to plan its windows. A still image (PNG, JPEG, WebP, AVIF) is
decoded and segmented as the job will (one frame is cheap), so an image without a subject is refused
here.

Request: ``{"mesh": path, "video": path, "params": {...AnimateParams}, "limits": {...}}``.
Answer: ``{"ok": true, "mesh": {...}, "video": {...}}`` or
``{"ok": false, "error": {"code", "reason", "message"}}``.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import asdict, dataclass
from typing import Any

from worker.errors import RDMeshError

#: Side of the frames decoded to prove the stream decodes (small: the pixels are not used).
PROBE_SIDE = 64


@dataclass(frozen=True)
class UploadLimits:
    """Limits an upload is checked against (the service's settings)."""

    max_vertices: int = 1_000_000
    max_mesh_bytes: int = 64 << 20
    max_video_duration_s: float = 60.0
    max_video_frames: int = 3600
    max_video_pixels: int = 1920 * 1080
    max_video_side: int = 4096


def validate(mesh_path: str, video_path: str, params: dict[str, Any], limits: UploadLimits) -> dict[str, Any]:
    """Check a mesh and a video for a job with ``params``; return what the job resource shows of them."""
    import numpy as np

    from model.config import preset as model_preset
    from worker.media import probe_media
    from worker.meshio import load_mesh
    from worker.params import AnimateParams
    from worker.pipeline import overlap_of, plan_frames
    from worker.video import VideoLimits, read_frames
    from worker.windows import window_count

    p = AnimateParams(**params)
    mesh = load_mesh(mesh_path, max_vertices=limits.max_vertices, max_file_bytes=limits.max_mesh_bytes)
    vlimits = VideoLimits(
        max_duration_s=limits.max_video_duration_s,
        max_frames=limits.max_video_frames,
        max_pixels=limits.max_video_pixels,
        max_side=limits.max_video_side,
    )
    media = probe_media(video_path, vlimits)
    mesh_info = {
        "format": "glb" if mesh.document.is_glb else "gltf",
        "vertices": int(mesh.n_vertices),
        "welded_vertices": int(mesh.n_welded),
        "faces": int(mesh.faces.shape[0]),
    }
    if media.kind == "image":
        from worker.image import read_image, segment_image

        im = media.image
        segment_image(read_image(video_path, vlimits), p.segmentation, chroma_rgb=p.chroma)
        return {"mesh": mesh_info, "video": {
            "kind": "image", "container": im.format, "codec": im.format, "width": int(im.width),
            "height": int(im.height), "fps": 0.0, "duration_s": None, "has_alpha": bool(im.has_alpha),
            "frames_used": 1, "windows": 1,
        }}
    info = media.video
    T = model_preset(p.preset).T
    num = T if p.span is not None or p.max_frames is None else min(T, p.max_frames)
    clip = read_frames(
        video_path, num_frames=num, start_s=p.start, span_s=p.span, limits=vlimits, max_output_side=PROBE_SIDE
    )
    n_chain = plan_frames(video_path, p, T, vlimits)
    return {
        "mesh": mesh_info,
        "video": {
            "kind": "video",
            "container": info.container,
            "codec": info.codec,
            "width": int(info.width),
            "height": int(info.height),
            "fps": float(info.fps),
            "duration_s": None if info.duration_s is None else float(info.duration_s),
            "has_alpha": bool(info.has_alpha),
            "frames_used": int(n_chain or len(np.unique(clip.indices))),
            "windows": 1 if n_chain is None else window_count(n_chain, T, overlap_of(p, T)),
        },
    }


def handle(request: dict[str, Any]) -> dict[str, Any]:
    """One request → one answer; typed errors become ``ok: false``."""
    try:
        limits = UploadLimits(**request.get("limits", {}))
        out = validate(str(request["mesh"]), str(request["video"]), dict(request.get("params", {})), limits)
        return {"ok": True, **out}
    except RDMeshError as exc:
        return {"ok": False, "error": {"code": exc.code, "reason": exc.reason, "message": exc.message}}
    except FileNotFoundError as exc:
        return {
            "ok": False,
            "error": {"code": "invalid_parameters", "reason": "missing_upload", "message": str(exc)},
        }
    except Exception as exc:  # noqa: BLE001 - pydantic errors of params were caught by the API already
        return {
            "ok": False,
            "error": {"code": "internal_error", "reason": type(exc).__name__, "message": "validation failed"},
        }


def serve() -> None:
    """The child loop: import everything, say ``ready``, then answer one JSON line per request line."""
    out = os.fdopen(os.dup(1), "w", buffering=1, encoding="utf-8")
    os.dup2(2, 1)  # anything a library prints goes to stderr, never into the protocol
    import worker.meshio  # noqa: F401 - pay the imports (torch, numba, av) before the first request
    import worker.video  # noqa: F401

    out.write(json.dumps({"ready": True, "pid": os.getpid()}) + "\n")
    for line in sys.stdin:
        if not line.strip():
            continue
        try:
            request = json.loads(line)
        except json.JSONDecodeError:
            answer = {
                "ok": False,
                "error": {"code": "internal_error", "reason": "bad_request", "message": ""},
            }
        else:
            answer = handle(request)
        out.write(json.dumps(answer) + "\n")


def limits_dict(limits: UploadLimits) -> dict[str, Any]:
    return asdict(limits)


if __name__ == "__main__":
    serve()
