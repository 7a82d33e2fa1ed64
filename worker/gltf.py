"""Strict, bounded reading and writing of glTF 2.0 containers (GLB and embedded .gltf).

Why our own container code rather than pygltflib or trimesh: the files come from users, so every
length and count is checked against the real size of the file *before* anything is allocated,
and every failure becomes an :class:`~worker.errors.InvalidMesh` with a stable reason. pygltflib
reads chunk lengths and accessors without such checks and raises assorted exceptions; trimesh
reorders nodes. On output we keep the source's JSON dict verbatim (every extension and extra
survives), which a dataclass round trip does not guarantee. The GLB container itself is a
12-byte header and two chunks, so there is little code to own.
"""

from __future__ import annotations

import base64
import binascii
import io
import json
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from worker import draco, meshopt
from worker.errors import InvalidMesh, MeshTooLarge
from worker.gltf_common import APPEARANCE_EXTENSIONS, COMPONENT_DTYPES, TYPE_SIZES, accessor_bounds
from worker.gltf_prune import Compaction
from worker.gltf_schema import check_structure

GLB_MAGIC = b"glTF"
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942

#: Divisors of normalized integer accessors (glTF 2.0 §3.11).
NORMALIZE_DIV = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}
#: Extensions we can honour when a file marks them required.
SUPPORTED_REQUIRED_EXTENSIONS = {
    "KHR_mesh_quantization",
    draco.EXTENSION,  # decoded on parsing (worker/draco.py)
    meshopt.EXTENSION,  # decoded on parsing (worker/meshopt.py)
    *APPEARANCE_EXTENSIONS,
}
#: Cap on the bytes that compressed buffer views (meshopt) may decode to, checked before decoding.
MAX_DECODED_BYTES = 512 << 20
EMBEDDED_PREFIXES = ("data:application/octet-stream;base64,", "data:application/gltf-buffer;base64,")


@dataclass
class GltfDocument:
    """A parsed glTF asset: its JSON dict and the bytes of each buffer."""

    json: dict[str, Any]
    buffers: list[bytes]
    is_glb: bool
    file_size: int
    _cache: dict[int, np.ndarray] = field(default_factory=dict, repr=False)

    # ------------------------------------------------------------------ accessors
    def accessor(self, index: Any) -> np.ndarray:
        """Decode accessor ``index`` to a float64 or integer array of shape (count, components)."""
        if not isinstance(index, int) or not 0 <= index < len(self.json.get("accessors", [])):
            raise InvalidMesh("bad_reference", f"accessor index {index!r} does not exist")
        if index not in self._cache:
            self._cache[index] = _read_accessor(self, index)
        return self._cache[index]

    def accessor_count(self, index: int) -> int:
        """The element count of accessor ``index``, checked against the bytes that back it (no decoding)."""
        if not isinstance(index, int) or not 0 <= index < len(self.json.get("accessors", [])):
            raise InvalidMesh("bad_reference", f"accessor index {index!r} does not exist")
        _accessor_layout(self, index)
        return int(self.json["accessors"][index]["count"])


# ---------------------------------------------------------------------- parsing
def sniff_gltf(data: bytes) -> str | None:
    """Return "glb" or "gltf" when the bytes look like one, else None (content, not name)."""
    if data[:4] == GLB_MAGIC:
        return "glb"
    head = data[:64].lstrip()
    if head.startswith(b"{"):
        return "gltf"
    return None


def parse_gltf(data: bytes, *, max_json_bytes: int = 64 << 20, max_vertices: int | None = None) -> GltfDocument:
    """Parse GLB or .gltf bytes; every chunk length and buffer size is checked against the data.

    Compressed data is decoded here, meshopt buffer views (:func:`worker.meshopt.decompress`) first, then
    Draco primitives (:func:`worker.draco.decompress`), so the document returned is uncompressed;
    ``max_vertices`` bounds the vertices the Draco primitives declare before decoding."""
    kind = sniff_gltf(data)
    if kind is None:
        raise InvalidMesh("not_gltf", "the file is neither a GLB nor a glTF JSON document")
    if kind == "glb":
        doc_json, bin_chunk = _parse_glb(data, max_json_bytes)
    else:
        if len(data) > max_json_bytes:
            raise MeshTooLarge("file_too_large", f"glTF JSON larger than {max_json_bytes} bytes")
        doc_json = _parse_json(data)
        bin_chunk = None
    _check_asset(doc_json)
    check_structure(doc_json)
    uses_meshopt = meshopt.uses_meshopt(doc_json)
    placeholders = meshopt.fallback_buffers(doc_json) if uses_meshopt else set()
    buffers = _resolve_buffers(doc_json, bin_chunk, is_glb=kind == "glb", placeholders=placeholders)
    _check_images(doc_json)
    doc = GltfDocument(json=doc_json, buffers=buffers, is_glb=kind == "glb", file_size=len(data))
    if uses_meshopt:  # buffer views first: Draco data may sit in one
        meshopt.decompress(doc_json, buffers, MAX_DECODED_BYTES)
    if draco.uses_draco(doc_json):
        draco.decompress(doc_json, buffers, lambda i: _buffer_view(doc, i)[0], max_vertices=max_vertices)
    return doc


def _parse_glb(data: bytes, max_json_bytes: int) -> tuple[dict[str, Any], bytes | None]:
    if len(data) < 20:
        raise InvalidMesh("truncated", "GLB shorter than its 12-byte header and first chunk header")
    _, version, length = struct.unpack_from("<4sII", data, 0)
    if version != 2:
        raise InvalidMesh("unsupported_version", f"GLB version {version}; only glTF 2.0 is supported")
    if length > len(data):
        raise InvalidMesh("truncated", f"GLB header says {length} bytes, the file has {len(data)}")
    offset = 12
    json_chunk: bytes | None = None
    bin_chunk: bytes | None = None
    index = 0
    while offset + 8 <= length:
        chunk_len, chunk_type = struct.unpack_from("<II", data, offset)
        start = offset + 8
        end = start + chunk_len
        if end > length:
            raise InvalidMesh("truncated", f"GLB chunk {index} runs past the end of the file")
        if index == 0:
            if chunk_type != CHUNK_JSON:
                raise InvalidMesh("malformed", "the first GLB chunk is not JSON")
            if chunk_len > max_json_bytes:
                raise MeshTooLarge("file_too_large", f"GLB JSON chunk larger than {max_json_bytes} bytes")
            json_chunk = data[start:end]
        elif index == 1 and chunk_type == CHUNK_BIN:
            bin_chunk = data[start:end]
        offset = end + (-chunk_len % 4)  # chunks are 4-byte aligned by the spec; be lenient
        index += 1
    if json_chunk is None:
        raise InvalidMesh("truncated", "GLB has no JSON chunk")
    return _parse_json(json_chunk), bin_chunk


def _parse_json(raw: bytes) -> dict[str, Any]:
    try:
        doc = json.loads(raw.decode("utf-8").rstrip(" \x00"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise InvalidMesh("malformed", f"glTF JSON cannot be parsed: {exc}") from None
    if not isinstance(doc, dict):
        raise InvalidMesh("malformed", "glTF JSON is not an object")
    return doc


def _check_asset(doc: dict[str, Any]) -> None:
    asset = doc.get("asset")
    if not isinstance(asset, dict) or not str(asset.get("version", "")).startswith("2."):
        raise InvalidMesh("unsupported_version", "asset.version must be 2.x (glTF 2.0)")
    required = set(doc.get("extensionsRequired", []) or [])
    unsupported = sorted(required - SUPPORTED_REQUIRED_EXTENSIONS)
    if unsupported:
        raise InvalidMesh(
            "unsupported_extension",
            f"required glTF extensions not supported: {', '.join(unsupported)} (decompress the file first)",
        )
    for key in ("accessors", "bufferViews", "buffers", "meshes", "nodes", "scenes", "animations"):
        if key in doc and not isinstance(doc[key], list):
            raise InvalidMesh("malformed", f"'{key}' must be a list")


def _resolve_buffers(
    doc: dict[str, Any], bin_chunk: bytes | None, *, is_glb: bool, placeholders: set[int] | frozenset = frozenset()
) -> list[bytes]:
    """The bytes of every buffer; ``placeholders`` (meshopt fallback buffers) hold none."""
    out: list[bytes] = []
    for i, buf in enumerate(doc.get("buffers", [])):
        if not isinstance(buf, dict):
            raise InvalidMesh("malformed", f"buffer {i} is not an object")
        byte_length = buf.get("byteLength")
        if not isinstance(byte_length, int) or byte_length < 0:
            raise InvalidMesh("malformed", f"buffer {i} has no valid byteLength")
        uri = buf.get("uri")
        if i in placeholders and not (uri is None and is_glb and i == 0 and bin_chunk is not None):
            # stands in for decompressed views, which meshopt.decompress repoints: its data (a fallback
            # file beside a .gltf, or none at all) is never read
            out.append(b"")
            continue
        if uri is None:
            if not is_glb or i != 0 or bin_chunk is None:
                raise InvalidMesh("missing_buffer", f"buffer {i} has no data (no uri and no GLB BIN chunk)")
            data = bin_chunk
        elif not isinstance(uri, str):
            raise InvalidMesh("malformed", f"buffer {i} uri is not a string")
        elif uri.startswith("data:"):
            if is_glb:
                raise InvalidMesh("data_uri", f"buffer {i} of a GLB uses a data URI; GLB data belongs in the BIN chunk")
            prefix = next((p for p in EMBEDDED_PREFIXES if uri.startswith(p)), None)
            if prefix is None:
                raise InvalidMesh("data_uri", f"buffer {i} data URI is not base64 application/octet-stream")
            try:
                data = base64.b64decode(uri[len(prefix) :], validate=True)
            except (binascii.Error, ValueError):
                raise InvalidMesh("malformed", f"buffer {i} data URI is not valid base64") from None
        else:
            raise InvalidMesh("external_uri", f"buffer {i} refers to an external file ({uri[:60]!r}); embed it")
        if byte_length > len(data):
            raise InvalidMesh("truncated", f"buffer {i} claims {byte_length} bytes, only {len(data)} present")
        out.append(data)
    return out


def _check_images(doc: dict[str, Any]) -> None:
    for i, img in enumerate(doc.get("images", []) or []):
        uri = img.get("uri") if isinstance(img, dict) else None
        if isinstance(uri, str) and not uri.startswith("data:"):
            raise InvalidMesh("external_uri", f"image {i} refers to an external file ({uri[:60]!r}); embed it")


def _accessor_layout(doc: GltfDocument, index: int) -> tuple[np.dtype, int, int, bytes | memoryview | None, int, int]:
    """Validate accessor ``index`` against its buffer view: (dtype, ncomp, count, data, offset, stride)."""
    acc = doc.json["accessors"][index]
    if not isinstance(acc, dict):
        raise InvalidMesh("malformed", f"accessor {index} is not an object")
    ctype = acc.get("componentType")
    atype = acc.get("type")
    count = acc.get("count")
    if ctype not in COMPONENT_DTYPES or atype not in TYPE_SIZES or not isinstance(count, int) or count < 0:
        raise InvalidMesh("malformed", f"accessor {index} has an invalid componentType, type or count")
    dtype = COMPONENT_DTYPES[ctype]
    ncomp = TYPE_SIZES[atype]
    elem = dtype.itemsize * ncomp
    if "bufferView" not in acc:
        if count > doc.file_size * 4 + 1024:
            # Nothing backs a zero-filled accessor; a huge count is a memory attack, not a mesh.
            raise InvalidMesh("accessor_out_of_bounds", f"accessor {index} claims {count} elements with no data")
        return dtype, ncomp, count, None, 0, elem
    data, stride = _buffer_view(doc, acc["bufferView"])
    stride = stride or elem
    offset = acc.get("byteOffset", 0)
    if not isinstance(offset, int) or offset < 0:
        raise InvalidMesh("malformed", f"accessor {index} byteOffset is invalid")
    needed = 0 if count == 0 else offset + stride * (count - 1) + elem
    if needed > len(data):
        raise InvalidMesh(
            "accessor_out_of_bounds",
            f"accessor {index} claims {count} elements ({needed} bytes) but its buffer view has {len(data)} bytes",
        )
    return dtype, ncomp, count, data, offset, stride


def _read_accessor(doc: GltfDocument, index: int) -> np.ndarray:
    acc = doc.json["accessors"][index]
    dtype, ncomp, count, data, offset, stride = _accessor_layout(doc, index)
    ctype = acc["componentType"]
    elem = dtype.itemsize * ncomp
    if data is not None:
        needed = 0 if count == 0 else offset + stride * (count - 1) + elem
        if count == 0:
            arr = np.zeros((0, ncomp), dtype=dtype)
        else:
            raw = np.frombuffer(data, dtype=np.uint8, count=needed - offset, offset=offset)
            rows = np.lib.stride_tricks.as_strided(raw, shape=(count, elem), strides=(stride, 1))
            arr = np.ascontiguousarray(rows).view(dtype).reshape(count, ncomp)
    else:
        arr = np.zeros((count, ncomp), dtype=dtype)
    sparse = acc.get("sparse")
    if sparse is not None:
        arr = _apply_sparse(doc, index, arr, sparse, dtype, ncomp)
    if acc.get("normalized") and ctype in NORMALIZE_DIV:
        return np.maximum(arr.astype(np.float64) / NORMALIZE_DIV[ctype], -1.0)
    if ctype == 5126:
        return arr.astype(np.float64)
    return arr


def _buffer_view(doc: GltfDocument, view_index: Any) -> tuple[bytes | memoryview, int | None]:
    views = doc.json.get("bufferViews", [])
    if not isinstance(view_index, int) or not 0 <= view_index < len(views):
        raise InvalidMesh("bad_reference", f"bufferView {view_index!r} does not exist")
    view = views[view_index]
    buf_index = view.get("buffer")
    if not isinstance(buf_index, int) or not 0 <= buf_index < len(doc.buffers):
        raise InvalidMesh("bad_reference", f"bufferView {view_index} refers to a missing buffer")
    offset = view.get("byteOffset", 0)
    length = view.get("byteLength")
    if not isinstance(offset, int) or not isinstance(length, int) or offset < 0 or length < 0:
        raise InvalidMesh("malformed", f"bufferView {view_index} has an invalid byteOffset or byteLength")
    buf = doc.buffers[buf_index]
    if offset + length > len(buf):
        raise InvalidMesh("accessor_out_of_bounds", f"bufferView {view_index} runs past the end of its buffer")
    stride = view.get("byteStride")
    if stride is not None and (not isinstance(stride, int) or not 4 <= stride <= 252):
        raise InvalidMesh("malformed", f"bufferView {view_index} has an invalid byteStride")
    return memoryview(buf)[offset : offset + length], stride


def _apply_sparse(
    doc: GltfDocument, index: int, arr: np.ndarray, sparse: dict[str, Any], dtype: np.dtype, ncomp: int
) -> np.ndarray:
    try:
        count = int(sparse["count"])
        idx_spec, val_spec = sparse["indices"], sparse["values"]
        idx_dtype = COMPONENT_DTYPES[idx_spec["componentType"]]
        idx_data, _ = _buffer_view(doc, idx_spec["bufferView"])
        val_data, _ = _buffer_view(doc, val_spec["bufferView"])
        io, vo = int(idx_spec.get("byteOffset", 0)), int(val_spec.get("byteOffset", 0))
    except (KeyError, TypeError, ValueError):
        raise InvalidMesh("malformed", f"accessor {index} has a malformed sparse section") from None
    if (
        count < 0
        or io + count * idx_dtype.itemsize > len(idx_data)
        or vo + count * dtype.itemsize * ncomp > len(val_data)
    ):
        raise InvalidMesh("accessor_out_of_bounds", f"accessor {index} sparse data runs past its buffer view")
    idx = np.frombuffer(idx_data, dtype=idx_dtype, count=count, offset=io).astype(np.int64)
    vals = np.frombuffer(val_data, dtype=dtype, count=count * ncomp, offset=vo).reshape(count, ncomp)
    if count and (idx.min() < 0 or idx.max() >= len(arr)):
        raise InvalidMesh("accessor_out_of_bounds", f"accessor {index} sparse indices out of range")
    arr = arr.copy()
    arr[idx] = vals
    return arr


# ---------------------------------------------------------------------- scene graph
def node_local_matrix(node: dict[str, Any]) -> np.ndarray:
    """4×4 local transform of a node: its ``matrix`` (column-major) or T·R·S."""
    if "matrix" in node:
        m = np.asarray(node["matrix"], dtype=np.float64)
        if m.shape != (16,):
            raise InvalidMesh("malformed", "node.matrix must have 16 numbers")
        m = m.reshape(4, 4).T
        if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
            raise InvalidMesh("malformed", "node.matrix is not an affine transform (last row must be 0 0 0 1)")
        return m
    return trs_matrix(
        np.asarray(node.get("translation", [0.0, 0.0, 0.0]), dtype=np.float64),
        np.asarray(node.get("rotation", [0.0, 0.0, 0.0, 1.0]), dtype=np.float64),
        np.asarray(node.get("scale", [1.0, 1.0, 1.0]), dtype=np.float64),
    )


def trs_matrix(t: np.ndarray, q: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Compose translation, unit quaternion (x, y, z, w) and scale into a 4×4 matrix."""
    if t.shape != (3,) or q.shape != (4,) or s.shape != (3,):
        raise InvalidMesh("malformed", "node translation/rotation/scale have the wrong length")
    n = np.linalg.norm(q)
    x, y, z, w = q / n if n > 0 else (0.0, 0.0, 0.0, 1.0)
    rot = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    m = np.eye(4)
    m[:3, :3] = rot * s[None, :]
    m[:3, 3] = t
    return m


def scene_world_matrices(doc: dict[str, Any], local: dict[int, np.ndarray] | None = None) -> dict[int, np.ndarray]:
    """World matrix of every node reachable from the default scene (cycles refused).

    ``local`` overrides the local matrices of some nodes (used when evaluating animations).
    """
    nodes = doc.get("nodes", []) or []
    scenes = doc.get("scenes", []) or []
    if scenes:
        scene_index = doc.get("scene", 0)
        if not isinstance(scene_index, int) or not 0 <= scene_index < len(scenes):
            raise InvalidMesh("bad_reference", f"default scene {scene_index!r} does not exist")
        roots = list(scenes[scene_index].get("nodes", []) or [])
    else:
        children = {c for n in nodes for c in (n.get("children", []) or [])}
        roots = [i for i in range(len(nodes)) if i not in children]
    world: dict[int, np.ndarray] = {}
    stack: list[tuple[int, np.ndarray]] = [(r, np.eye(4)) for r in reversed(roots)]
    while stack:
        idx, parent = stack.pop()
        if not isinstance(idx, int) or not 0 <= idx < len(nodes):
            raise InvalidMesh("bad_reference", f"node {idx!r} does not exist")
        if idx in world:
            raise InvalidMesh("malformed", f"node {idx} appears twice in the scene graph (cycle or shared child)")
        node = nodes[idx]
        m = parent @ (local[idx] if local is not None and idx in local else node_local_matrix(node))
        world[idx] = m
        for c in reversed(node.get("children", []) or []):
            stack.append((c, m))
    return world


# ---------------------------------------------------------------------- writing
def write_glb(doc_json: dict[str, Any], bin_data: bytes) -> bytes:
    """Serialise a JSON dict and one binary buffer as a GLB (4-byte aligned chunks)."""
    raw = json.dumps(doc_json, separators=(",", ":"), allow_nan=False).encode("utf-8")
    raw += b" " * (-len(raw) % 4)
    bin_data = bin_data + b"\x00" * (-len(bin_data) % 4)
    total = 12 + 8 + len(raw) + (8 + len(bin_data) if bin_data else 0)
    out = bytearray(struct.pack("<4sII", GLB_MAGIC, 2, total))
    out += struct.pack("<II", len(raw), CHUNK_JSON) + raw
    if bin_data:
        out += struct.pack("<II", len(bin_data), CHUNK_BIN) + bin_data
    return bytes(out)


class BinaryBuilder:
    """Appends typed arrays to one binary buffer, creating bufferViews and accessors in a JSON doc."""

    def __init__(self, doc_json: dict[str, Any], initial: bytes = b"", *, spool: BinaryIO | None = None) -> None:
        """``spool``: a binary file the buffer is written to as it grows instead of being held in memory
        (a long animation's morph targets); :func:`write_glb_file` then copies it into the GLB."""
        self.doc = doc_json
        self.spool = spool
        self.parts: list[bytes] = []
        self.size = 0
        self._append(initial)
        self.doc.setdefault("bufferViews", [])
        self.doc.setdefault("accessors", [])

    def _append(self, payload: bytes) -> None:
        if self.spool is not None:
            self.spool.write(payload)
        else:
            self.parts.append(payload)
        self.size += len(payload)

    def add_view(self, payload: bytes, target: int | None = None) -> int:
        pad = -self.size % 4
        if pad:
            self._append(b"\x00" * pad)
        view: dict[str, Any] = {"buffer": 0, "byteOffset": self.size, "byteLength": len(payload)}
        if target is not None:
            view["target"] = target
        self._append(payload)
        self.doc["bufferViews"].append(view)
        return len(self.doc["bufferViews"]) - 1

    def add_accessor(
        self,
        array: np.ndarray,
        atype: str,
        *,
        normalized: bool = False,
        with_bounds: bool = False,
        target: int | None = None,
    ) -> int:
        ctype = next(k for k, v in COMPONENT_DTYPES.items() if v == array.dtype.newbyteorder("<"))
        arr = np.ascontiguousarray(array.astype(array.dtype.newbyteorder("<")))
        rows = arr.reshape(arr.shape[0], -1)
        row_bytes = rows.shape[1] * arr.dtype.itemsize
        stride = None
        if target == 34962 and row_bytes % 4:
            # Vertex attributes must be 4-byte aligned per element: pad each row (e.g. SHORT VEC3 → 8 bytes).
            stride = row_bytes + (-row_bytes % 4)
            padded = np.zeros((rows.shape[0], stride), dtype=np.uint8)
            padded[:, :row_bytes] = rows.view(np.uint8).reshape(rows.shape[0], row_bytes)
            payload = padded.tobytes()
        else:
            payload = arr.tobytes()
        view = self.add_view(payload, target)
        if stride is not None:
            self.doc["bufferViews"][view]["byteStride"] = stride
        acc: dict[str, Any] = {
            "bufferView": view,
            "componentType": ctype,
            "count": int(arr.shape[0]),
            "type": atype,
        }
        if normalized:
            acc["normalized"] = True
        if with_bounds:
            acc["min"], acc["max"] = accessor_bounds(rows)
        self.doc["accessors"].append(acc)
        return len(self.doc["accessors"]) - 1

    def data(self) -> bytes:
        if self.spool is not None:
            raise RuntimeError("a spooled buffer is written with write_glb_file")
        return b"".join(self.parts)


def write_glb_file(path: str | Path, doc_json: dict[str, Any], builder: BinaryBuilder,
                   compaction: Compaction | None = None) -> int:
    """Write ``doc_json`` and ``builder``'s buffer as a GLB file at ``path`` without joining the buffer
    in memory (a spooled buffer is copied from its file in blocks); returns the file's size in bytes.

    ``compaction`` (:func:`worker.gltf_prune.compact` of ``doc_json``): write only its byte ranges of the
    buffer, at their new offsets. The buffer entry of ``doc_json`` (``buffers[0].byteLength``) must already
    be set, to the compacted size where there is a compaction.
    """
    raw = json.dumps(doc_json, separators=(",", ":"), allow_nan=False).encode("utf-8")
    raw += b" " * (-len(raw) % 4)
    size = builder.size if compaction is None else compaction.size
    pad = -size % 4
    total = 12 + 8 + len(raw) + (8 + size + pad if size else 0)
    with open(path, "wb") as f:
        f.write(struct.pack("<4sII", GLB_MAGIC, 2, total))
        f.write(struct.pack("<II", len(raw), CHUNK_JSON) + raw)
        if size:
            f.write(struct.pack("<II", size + pad, CHUNK_BIN))
            written = 0
            if compaction is None and builder.spool is None:  # in memory, written as it is
                for part in builder.parts:
                    f.write(part)
                written = size
            else:
                if builder.spool is not None:
                    builder.spool.flush()
                source = builder.spool if builder.spool is not None else io.BytesIO(b"".join(builder.parts))
                for old, length, new in ((0, size, 0),) if compaction is None else compaction.ranges:
                    f.write(b"\x00" * (new - written))
                    source.seek(old)
                    _copy_exactly(source, f, length)
                    written = new + length
            f.write(b"\x00" * (size - written + pad))
    return total


def _copy_exactly(src: BinaryIO, dst: BinaryIO, length: int, block: int = 1 << 20) -> None:
    while length > 0:
        chunk = src.read(min(block, length))
        if not chunk:
            raise OSError("the spooled buffer ended early")
        dst.write(chunk)
        length -= len(chunk)

