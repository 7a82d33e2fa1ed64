"""Draco-compressed glTF meshes (``KHR_draco_mesh_compression``), decoded with DracoPy.

Exporters and web pipelines (Blender's glTF exporter, gltf-pipeline, gltf-transform) often compress
meshes with Draco, so users upload such files. :func:`decompress` turns every compressed primitive of
a parsed document into an ordinary one: its decoded attributes and indices are written to a new buffer,
its accessors point at them, and the extension is removed from the primitive and from
``extensionsUsed`` / ``extensionsRequired``. Reading, the model and the export then see a plain glTF;
the animated GLB we write is uncompressed (the morph targets it adds are not Draco-compressed either).

The decoding itself is Google's Draco library through DracoPy: 9,000 random byte edits and truncations
of a compressed grid gave decoded meshes or DracoPy's exceptions, never a crash (session 22). The JSON
side follows the extension's specification: the extension's ``attributes`` map glTF semantics to Draco
attribute ids, and the primitive's accessors give the type, the count and the component type of the
decoded data. A primitive whose accessors already hold uncompressed data (the
extension used as an optional alternative) keeps that data and is not decoded.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from worker.errors import InvalidMesh, MeshTooLarge
from worker.gltf_common import COMPONENT_DTYPES, TYPE_SIZES, accessor_bounds, drop_from, drop_from_lists

EXTENSION = "KHR_draco_mesh_compression"


def uses_draco(doc_json: dict[str, Any]) -> bool:
    """Whether any primitive of the document carries the extension."""
    return any(EXTENSION in (p.get("extensions") or {}) for _, p in _primitives(doc_json))


def decompress(
    doc_json: dict[str, Any],
    buffers: list[bytes],
    view_bytes: Callable[[Any], bytes | memoryview],
    max_vertices: int | None = None,
) -> int:
    """Decode every Draco primitive of ``doc_json`` in place (a new buffer is appended to ``buffers``).

    ``view_bytes(i)``: the checked bytes of bufferView ``i``. Returns the number of primitives decoded.
    Before decoding, the vertex counts the compressed primitives declare are held to ``max_vertices``
    (the decoded data must then match what they declare, so it cannot be larger)."""
    todo = [(mi, pi, p) for (mi, pi), p in _primitives(doc_json) if EXTENSION in (p.get("extensions") or {})]
    todo = [(mi, pi, p) for mi, pi, p in todo if _needs_decoding(doc_json, p)]
    if max_vertices is not None:
        declared = sum(_declared_count(doc_json, p, mi, pi) for mi, pi, p in todo)
        if declared > max_vertices:
            raise MeshTooLarge(
                "too_many_vertices", f"the Draco-compressed meshes declare {declared} vertices (limit {max_vertices})"
            )
    out = bytearray()
    views = doc_json.setdefault("bufferViews", [])
    new_buffer = len(buffers)

    def add_view(arr: np.ndarray, target: int) -> int:
        out.extend(b"\x00" * (-len(out) % 4))
        views.append({"buffer": new_buffer, "byteOffset": len(out), "byteLength": arr.nbytes, "target": target})
        out.extend(arr.tobytes())
        return len(views) - 1

    for mi, pi, prim in todo:
        ext = prim["extensions"][EXTENSION]
        where = f"mesh {mi} primitive {pi}"
        if not isinstance(ext, dict) or not isinstance(ext.get("attributes"), dict):
            raise InvalidMesh("malformed", f"{where}: {EXTENSION} needs a bufferView and an attributes map")
        decoded = _decode(bytes(view_bytes(ext.get("bufferView"))), where)
        by_id = {a["unique_id"]: a["data"] for a in decoded.attributes}
        attributes = prim.get("attributes") or {}
        for semantic, uid in ext["attributes"].items():
            if semantic not in attributes:
                raise InvalidMesh("malformed", f"{where}: Draco attribute {semantic} has no accessor in the primitive")
            if uid not in by_id:
                raise InvalidMesh("malformed", f"{where}: the Draco data has no attribute with id {uid!r} ({semantic})")
            acc = _accessor(doc_json, attributes[semantic], where)
            if "bufferView" in acc:
                continue
            data = np.asarray(by_id[uid])
            data = data.reshape(len(data), -1)
            _check_shape(acc, data.shape, f"{where} {semantic}")
            typed = _as(data, acc, where)
            acc["bufferView"] = add_view(typed, 34962)
            acc.pop("byteOffset", None)
            if semantic == "POSITION" or "min" in acc or "max" in acc:
                # the bounds encoders declare are those before quantisation; the data is now the decoded values
                acc["min"], acc["max"] = accessor_bounds(typed)
        faces = getattr(decoded, "faces", None)
        if faces is not None and len(faces):
            flat = np.asarray(faces).reshape(-1)
            if "indices" in prim:
                acc = _accessor(doc_json, prim["indices"], where)
                if "bufferView" not in acc:
                    if int(acc.get("count", -1)) != flat.size:
                        raise InvalidMesh(
                            "malformed", f"{where}: Draco decoded {flat.size} indices, the accessor declares "
                            f"{acc.get('count')}")
                    acc["bufferView"] = add_view(_as(flat[:, None], acc, where), 34963)
                    acc.pop("byteOffset", None)
            else:
                doc_json.setdefault("accessors", []).append(
                    {"componentType": 5125, "type": "SCALAR", "count": int(flat.size)})
                doc_json["accessors"][-1]["bufferView"] = add_view(flat.astype("<u4"), 34963)
                prim["indices"] = len(doc_json["accessors"]) - 1
        drop_from(prim, EXTENSION)
    if todo:
        doc_json.setdefault("buffers", []).append({"byteLength": len(out)})
        buffers.append(bytes(out))
    if not uses_draco(doc_json):
        drop_from_lists(doc_json, EXTENSION)
    return len(todo)


def _primitives(doc_json: dict[str, Any]) -> list[tuple[tuple[int, int], dict[str, Any]]]:
    out = []
    for mi, mesh in enumerate(doc_json.get("meshes", []) or []):
        prims = mesh.get("primitives", []) if isinstance(mesh, dict) else []
        for pi, prim in enumerate(prims if isinstance(prims, list) else []):
            if isinstance(prim, dict):
                out.append(((mi, pi), prim))
    return out


def _accessor(doc_json: dict[str, Any], index: Any, where: str) -> dict[str, Any]:
    accessors = doc_json.get("accessors", []) or []
    if not isinstance(index, int) or not 0 <= index < len(accessors) or not isinstance(accessors[index], dict):
        raise InvalidMesh("bad_reference", f"{where}: accessor {index!r} does not exist")
    return accessors[index]


def _needs_decoding(doc_json: dict[str, Any], prim: dict[str, Any]) -> bool:
    """False when every accessor the primitive reads already has uncompressed data (a fallback)."""
    attributes = prim.get("attributes") or {}
    refs = [*attributes.values(), *([prim["indices"]] if "indices" in prim else [])]
    accessors = doc_json.get("accessors", []) or []
    return any(not (isinstance(r, int) and 0 <= r < len(accessors) and "bufferView" in (accessors[r] or {}))
               for r in refs)


def _declared_count(doc_json: dict[str, Any], prim: dict[str, Any], mi: int, pi: int) -> int:
    pos = (prim.get("attributes") or {}).get("POSITION")
    count = _accessor(doc_json, pos, f"mesh {mi} primitive {pi}").get("count") if pos is not None else 0
    return count if isinstance(count, int) and count >= 0 else 0


def _decode(data: bytes, where: str) -> Any:
    try:
        import DracoPy
    except ImportError:  # the package is a dependency; a stripped install says what is missing
        raise InvalidMesh("unsupported_extension", f"{where} is Draco-compressed; DracoPy is not installed") from None
    try:
        return DracoPy.decode(data)
    except Exception as exc:  # DracoPy raises its own exception types (FileTypeException, ValueError, ...)
        raise InvalidMesh("draco_decode_failed", f"{where}: the Draco data cannot be decoded ({exc})") from None


def _check_shape(acc: dict[str, Any], shape: tuple[int, ...], where: str) -> None:
    ncomp = TYPE_SIZES.get(acc.get("type"), -1)
    if shape[1] != ncomp or int(acc.get("count", -1)) != shape[0]:
        raise InvalidMesh(
            "malformed", f"{where}: Draco decoded {shape[0]} x {shape[1]} values, the accessor declares "
            f"{acc.get('count')} x {ncomp}")


def _as(data: np.ndarray, acc: dict[str, Any], where: str) -> np.ndarray:
    dtype = COMPONENT_DTYPES.get(acc.get("componentType"))
    if dtype is None:
        raise InvalidMesh("malformed", f"{where}: accessor has an invalid componentType")
    if dtype.kind != "f" and data.dtype.kind == "f":
        raise InvalidMesh("malformed", f"{where}: Draco decoded floats for an integer accessor")
    return np.ascontiguousarray(data.astype(dtype))
