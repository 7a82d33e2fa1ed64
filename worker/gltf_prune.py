"""Drop what an exported glTF document no longer references: accessors, bufferViews and their bytes.

An export starts from a copy of the user's document and its whole binary buffer (worker/meshio.py
``rewrite_glb``), then drops the animations and skins, replaces morph targets and skinning attributes,
and decodes compressed data. What those used stays in the copy: on a rigged character with 20 clips
(train-assets ``q_mech_george.glb``) that was 1,906 unreferenced accessors and 0.46 MB in every result,
each accessor an ``UNUSED_OBJECT`` note of the Khronos validator. Neither trimesh nor pygltflib prunes
a document and keeps the rest of it verbatim (trimesh re-exports its own scene; pygltflib has no such
operation), so this module does, for the one-buffer documents the export writes.

Accessors are referenced by index from known places only (glTF 2.0 core: primitives, morph targets,
animation samplers, skins). An extension could hold an index too, so a document using an extension
outside :data:`SAFE_EXTENSIONS` is left as it is.
"""

from __future__ import annotations

import bisect
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from worker.gltf_common import APPEARANCE_EXTENSIONS

#: Extensions known to hold no accessor or bufferView index: those of appearance the export keeps, and
#: others of textures, materials, quantisation and metadata. Images, which may sit in a bufferView, are core
#: and handled.
SAFE_EXTENSIONS = APPEARANCE_EXTENSIONS | {
    "KHR_texture_basisu",
    "KHR_materials_pbrSpecularGlossiness",
    "KHR_materials_variants",
    "KHR_mesh_quantization",
    "KHR_xmp_json_ld",
}
#: New starts of the kept byte ranges keep their old start modulo this (every component and stride
#: alignment glTF asks for divides it).
ALIGN = 16


@dataclass(frozen=True)
class Compaction:
    """How to write the pruned buffer: copy ``ranges`` (old start, length, new start; ascending) of the old
    buffer, zeros between them; the new buffer has ``size`` bytes."""

    ranges: tuple[tuple[int, int, int], ...]
    size: int
    dropped_accessors: int
    dropped_views: int
    dropped_bytes: int


def _extension_names(obj: Any) -> Iterator[str]:
    if isinstance(obj, dict):
        for key, value in obj.items():
            if key == "extensions" and isinstance(value, dict):
                yield from value.keys()
            if key != "extras":
                yield from _extension_names(value)
    elif isinstance(obj, list):
        for value in obj:
            yield from _extension_names(value)


def _accessor_slots(doc: dict[str, Any]) -> Iterator[tuple[dict[str, Any], str]]:
    """Every (object, key) whose value is an accessor index."""
    for mesh in doc.get("meshes", []) or []:
        for prim in mesh.get("primitives", []) or []:
            attrs = prim.get("attributes") or {}
            yield from ((attrs, k) for k in attrs)
            if "indices" in prim:
                yield prim, "indices"
            for target in prim.get("targets", []) or []:
                yield from ((target, k) for k in target)
    for anim in doc.get("animations", []) or []:
        for sampler in anim.get("samplers", []) or []:
            yield from ((sampler, k) for k in ("input", "output") if k in sampler)
    for skin in doc.get("skins", []) or []:
        if "inverseBindMatrices" in skin:
            yield skin, "inverseBindMatrices"


def _view_slots(doc: dict[str, Any]) -> Iterator[tuple[dict[str, Any], str]]:
    """Every (object, key) whose value is a bufferView index (of the accessors kept, and of the images)."""
    for acc in doc.get("accessors", []) or []:
        if "bufferView" in acc:
            yield acc, "bufferView"
        sparse = acc.get("sparse")
        if isinstance(sparse, dict):
            yield from ((sparse[k], "bufferView") for k in ("indices", "values") if isinstance(sparse.get(k), dict))
    for image in doc.get("images", []) or []:
        if "bufferView" in image:
            yield image, "bufferView"


def _renumber(items: list[Any], slots: list[tuple[dict[str, Any], str]]) -> tuple[list[Any], int]:
    """Keep the items some slot names, in their order, and point the slots at the new indices."""
    used = sorted({int(obj[key]) for obj, key in slots})
    new = {old: i for i, old in enumerate(used)}
    for obj, key in slots:
        obj[key] = new[int(obj[key])]
    return [items[i] for i in used], len(items) - len(used)


def compact(doc: dict[str, Any], buffer_size: int) -> Compaction | None:
    """Prune ``doc`` in place (every bufferView in buffer 0, of ``buffer_size`` bytes) and return how to copy
    its bytes, or ``None`` (``doc`` untouched) where that is not known to be safe: an extension outside
    :data:`SAFE_EXTENSIONS`, a view in another buffer, or a malformed reference."""
    if set(_extension_names(doc)) - SAFE_EXTENSIONS:
        return None
    accessors, views = doc.get("accessors", []) or [], doc.get("bufferViews", []) or []
    if any(v.get("buffer", 0) != 0 for v in views):  # the export has merged every buffer into buffer 0
        return None
    # Every check before the first change, so that None leaves the document as it was.
    acc_slots, n_acc, n_views = list(_accessor_slots(doc)), len(accessors), len(views)
    if any(not isinstance(o[k], int) or not 0 <= o[k] < n_acc for o, k in acc_slots):
        return None
    if any(not isinstance(o[k], int) or not 0 <= o[k] < n_views for o, k in _view_slots(doc)):
        return None
    if any(int(v.get("byteOffset", 0)) + int(v["byteLength"]) > buffer_size for v in views):
        return None
    kept_acc, dropped_acc = _renumber(accessors, acc_slots)
    view_slots = list(_view_slots({"accessors": kept_acc, "images": doc.get("images")}))
    kept_views, dropped_views = _renumber(views, view_slots)
    # Lay the kept views' byte ranges out again: overlapping or shared ranges are merged and copied once.
    spans = sorted((int(v.get("byteOffset", 0)), int(v.get("byteOffset", 0)) + int(v["byteLength"]))
                   for v in kept_views)
    merged: list[list[int]] = []
    for lo, hi in spans:
        if merged and lo <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], hi)
        else:
            merged.append([lo, hi])
    ranges, cursor = [], 0
    for lo, hi in merged:
        start = cursor + (lo - cursor) % ALIGN
        ranges.append((lo, hi - lo, start))
        cursor = start + hi - lo
    starts = [r[0] for r in ranges]
    for view in kept_views:
        off = int(view.get("byteOffset", 0))
        lo, _, start = ranges[bisect.bisect_right(starts, off) - 1]
        view["byteOffset"] = off - lo + start
        view["buffer"] = 0
    doc["accessors"], doc["bufferViews"] = kept_acc, kept_views
    for key in ("accessors", "bufferViews"):
        if not doc[key]:
            del doc[key]
    return Compaction(tuple(ranges), cursor, dropped_acc, dropped_views, buffer_size - sum(r[1] for r in ranges))
