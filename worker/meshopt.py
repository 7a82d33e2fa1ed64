"""meshopt-compressed glTF buffer views (``EXT_meshopt_compression``), decoded on parsing.

gltfpack and gltf-transform (``optimize``, ``meshopt``) write this extension by default for the web.
:func:`decompress` replaces every compressed buffer view of a parsed document by its decoded bytes
(in a new buffer) and removes the extension, so the rest of the reader sees a plain glTF.

Why our own decoder: the reference implementation (meshoptimizer, C++ / WebAssembly) has no Python
wheel on PyPI, and the bitstream is small and fully specified by the extension (Appendix A: the
attribute codec, header 0xa0; the triangle codec, 0xe1; the index codec, 0xd1; Appendix B: the
octahedral, quaternion and exponential filters). The loops are numba-compiled; every read is bounds
checked (12,000 random edits of the fixtures' streams, decoded with numba's bounds checking on, raised
nothing but our error; session 22), and a stream that is too short, has trailing bytes or a wrong header is
refused with ``invalid_mesh/meshopt_decode_failed``. The tests compare the result with gltf-transform's
decoding (meshoptimizer's own decoder) of files written by gltfpack and gltf-transform: every accessor is
equal, bit for bit, with every mode and filter among them (tests/data/meshopt/).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from worker.errors import InvalidMesh, MeshTooLarge
from worker.gltf_common import drop_from, drop_from_lists

EXTENSION = "EXT_meshopt_compression"
_MODES = {"ATTRIBUTES", "TRIANGLES", "INDICES"}
_FILTERS = {"NONE", "OCTAHEDRAL", "QUATERNION", "EXPONENTIAL"}


def uses_meshopt(doc_json: dict[str, Any]) -> bool:
    """Whether any buffer view carries the extension."""
    return any(isinstance(v, dict) and EXTENSION in (v.get("extensions") or {})
               for v in doc_json.get("bufferViews", []) or [])


def fallback_buffers(doc_json: dict[str, Any]) -> set[int]:
    """Buffers that only stand in for decompressed data: marked ``fallback`` (whatever their URI: such a file
    is never read), or without data of their own (no URI, not the GLB chunk) in a file that requires the
    extension. They need no bytes."""
    required = EXTENSION in (doc_json.get("extensionsRequired") or [])
    out = set()
    for i, buf in enumerate(doc_json.get("buffers", []) or []):
        if not isinstance(buf, dict):
            continue
        ext = (buf.get("extensions") or {}).get(EXTENSION)
        if (isinstance(ext, dict) and ext.get("fallback") is True) or (required and i > 0 and "uri" not in buf):
            out.add(i)
    return out


def decompress(doc_json: dict[str, Any], buffers: list[bytes], max_bytes: int) -> int:
    """Decode every compressed buffer view in place (the decoded bytes go to a new buffer appended to
    ``buffers``). ``max_bytes`` bounds the decoded size, checked before decoding. Returns the views decoded."""
    views = doc_json.get("bufferViews", []) or []
    todo = [(i, v) for i, v in enumerate(views) if isinstance(v, dict) and EXTENSION in (v.get("extensions") or {})]
    total = 0
    specs = []
    for i, view in todo:
        spec = _spec(view["extensions"][EXTENSION], i, len(buffers))
        total += spec["byteStride"] * spec["count"]
        specs.append(spec)
    if total > max_bytes:
        raise MeshTooLarge("file_too_large", f"the meshopt data decodes to {total} bytes (limit {max_bytes})")
    out = bytearray()
    new_buffer = len(buffers)
    for (i, view), spec in zip(todo, specs, strict=True):
        src = buffers[spec["buffer"]]
        start, length = spec["byteOffset"], spec["byteLength"]
        if start + length > len(src):
            raise InvalidMesh("accessor_out_of_bounds", f"bufferView {i}: the compressed data runs past its buffer")
        data = np.frombuffer(src, dtype=np.uint8, count=length, offset=start)
        decoded = decode_view(data, spec["count"], spec["byteStride"], spec["mode"], spec["filter"], f"bufferView {i}")
        if isinstance(view.get("byteLength"), int) and view["byteLength"] != decoded.size:
            raise InvalidMesh("malformed", f"bufferView {i}: byteLength {view['byteLength']} but {decoded.size} "
                              "bytes decoded (byteStride x count)")
        out.extend(b"\x00" * (-len(out) % 16))
        view["buffer"], view["byteOffset"], view["byteLength"] = new_buffer, len(out), int(decoded.size)
        out.extend(decoded.tobytes())
        drop_from(view, EXTENSION)
    if todo:
        doc_json.setdefault("buffers", []).append({"byteLength": len(out)})
        buffers.append(bytes(out))
    for buf in doc_json.get("buffers", []) or []:
        if isinstance(buf, dict):
            drop_from(buf, EXTENSION)
    drop_from_lists(doc_json, EXTENSION)
    return len(todo)


def _spec(ext: Any, i: int, n_buffers: int) -> dict[str, Any]:
    where = f"bufferView {i}: {EXTENSION}"
    if not isinstance(ext, dict):
        raise InvalidMesh("malformed", f"{where} is not an object")
    spec = {"byteOffset": ext.get("byteOffset", 0), "filter": ext.get("filter", "NONE")}
    for key in ("buffer", "byteLength", "byteStride", "count", "mode"):
        spec[key] = ext.get(key)
    for key in ("buffer", "byteOffset", "byteLength", "byteStride", "count"):
        if not isinstance(spec[key], int) or isinstance(spec[key], bool) or spec[key] < 0:
            raise InvalidMesh("malformed", f"{where}: {key} must be a non-negative integer")
    if spec["buffer"] >= n_buffers:
        raise InvalidMesh("bad_reference", f"{where}: buffer {spec['buffer']} does not exist")
    mode, filt, stride, count = spec["mode"], spec["filter"], spec["byteStride"], spec["count"]
    ok = mode in _MODES and filt in _FILTERS
    if mode == "ATTRIBUTES":
        ok &= 0 < stride <= 256 and stride % 4 == 0
        ok &= {"NONE": True, "OCTAHEDRAL": stride in (4, 8), "QUATERNION": stride == 8,
               "EXPONENTIAL": stride % 4 == 0}.get(filt, False)
    else:
        ok &= stride in (2, 4) and filt == "NONE" and (mode != "TRIANGLES" or count % 3 == 0)
    if not ok:
        raise InvalidMesh("malformed", f"{where}: invalid mode {mode!r} / filter {filt!r} / byteStride {stride}")
    return spec


#: what the error codes of the stream kernels (worker/meshopt_kernels.py, Appendix A) mean
_VERTEX_ERRORS = {1: "bad header", 2: "the stream ends inside a block", 3: "bytes left before the tail"}
_INDEX_ERRORS = {1: "bad header or too short", 2: "the data runs out", 3: "bytes left over", 4: "bad lookup table"}


def decode_view(data: np.ndarray, count: int, stride: int, mode: str, filt: str, where: str) -> np.ndarray:
    """The decoded bytes (count · stride, uint8) of one compressed buffer view."""
    from worker import meshopt_kernels as kernels  # numba, imported when a compressed file arrives

    if mode == "ATTRIBUTES":
        out = np.zeros(count * stride, np.uint8)
        code, errors = kernels.vertex(data, count, stride, out), _VERTEX_ERRORS
    else:
        indices = np.zeros(count, np.uint32)
        kernel = kernels.triangles if mode == "TRIANGLES" else kernels.indices
        code, errors = kernel(data, count, indices), _INDEX_ERRORS
        out = indices.astype("<u2" if stride == 2 else "<u4").view(np.uint8)
    if code:
        why = errors.get(code, f"error {code}")
        raise InvalidMesh("meshopt_decode_failed", f"{where}: the meshopt {mode.lower()} stream is malformed ({why})")
    if filt != "NONE":
        out = _FILTER_FUNCS[filt](out, count, stride)
    return np.ascontiguousarray(out)


# ---------------------------------------------------------------------- filters (Appendix B)
def _octahedral(raw: np.ndarray, count: int, stride: int) -> np.ndarray:
    dtype, top = (np.int8, 127.0) if stride == 4 else (np.dtype("<i2"), 32767.0)
    v = raw.view(dtype).reshape(count, 4).astype(np.float32)
    one = v[:, 2].copy()
    one[one == 0] = 1.0  # invalid input (unspecified by the extension): avoid a division by zero
    x, y = v[:, 0] / one, v[:, 1] / one
    z = 1.0 - np.abs(x) - np.abs(y)
    t = np.minimum(z, 0.0)
    x = x - np.copysign(t, x)
    y = y - np.copysign(t, y)
    length = np.sqrt(x * x + y * y + z * z)
    length[length == 0] = 1.0
    res = raw.view(dtype).reshape(count, 4).copy()
    for c, comp in enumerate((x, y, z)):
        res[:, c] = np.rint(comp / length * np.float32(top)).astype(dtype)
    return res.reshape(-1).view(np.uint8)


def _quaternion(raw: np.ndarray, count: int, stride: int) -> np.ndarray:
    v = raw.view("<i2").reshape(count, 4)
    one = (v[:, 3].astype(np.int32) | 3).astype(np.float32)
    scale = np.float32(1.0 / np.sqrt(2.0))
    x, y, z = (v[:, c].astype(np.float32) / one * scale for c in range(3))
    w = np.sqrt(np.maximum(0.0, 1.0 - x * x - y * y - z * z))
    maxcomp = (v[:, 3] & 3).astype(np.int64)
    res = np.zeros((count, 4), "<i2")
    rows = np.arange(count)
    for off, comp in ((1, x), (2, y), (3, z), (0, w)):
        res[rows, (maxcomp + off) % 4] = np.rint(comp * np.float32(32767.0)).astype("<i2")
    return res.reshape(-1).view(np.uint8)


def _exponential(raw: np.ndarray, count: int, stride: int) -> np.ndarray:
    v = raw.view("<i4")
    e = v >> 24
    m = (v << 8) >> 8
    with np.errstate(over="ignore"):  # exponents beyond the extension's [-100, 100] give inf (unspecified there)
        return np.ldexp(m.astype(np.float32), e.astype(np.int32)).astype("<f4").view(np.uint8)


_FILTER_FUNCS: dict[str, Callable[[np.ndarray, int, int], np.ndarray]] = {
    "OCTAHEDRAL": _octahedral,
    "QUATERNION": _quaternion,
    "EXPONENTIAL": _exponential,
}
