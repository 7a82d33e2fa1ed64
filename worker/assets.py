"""Real animated assets as a clip source for the synthetic data engine (model/data).

``../shared/data/train-assets/`` holds rigged and morph-animated GLBs for training (never the dev
assets, which are for evaluation). Each asset is evaluated with our glTF animation evaluator
(:class:`worker.meshio.AnimatedAsset`; cross-checked against Blender, docs/data.md) through
:class:`BakedAsset`, which evaluates many frames at once (channels per frame, skinning for all frames
in one pass) and gives exactly ``AnimatedAsset.vertices_at`` (tested), welded, decimated to the
vertex budget where needed, and turned to face +Z.

:func:`survey_assets` says for every asset of the manifest whether it yields clips and, if not, why;
:class:`RealAssetSource` samples T-frame windows of its clips at the clip's own frame rate (with a
small speed change), re-posed with random joint rotations for variety, and a condition pose per
DESIGN's misalignment simulation.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from model.data.clips import Clip, choose_condition
from model.data.rig import axis_angle_matrix, linear_blend_skinning, rot_y
from worker.errors import RDMeshError
from worker.gltf import node_local_matrix
from worker.meshio import AnimatedAsset

__all__ = ["BakedAsset", "RealAssetSource", "default_assets_root", "load_manifest", "survey_assets"]

#: Yaw (degrees) that turns an asset facing the manifest's ``facing_guess`` toward +Z.
FACING_YAW = {"+Z": 0.0, "+X": -90.0, "-X": 90.0, "-Z": 180.0}
COMMON_FPS = (24.0, 25.0, 30.0, 48.0, 50.0, 60.0)


def default_assets_root() -> Path:
    """``../shared/data/train-assets`` beside the repository."""
    return Path(__file__).resolve().parents[1].parent / "shared" / "data" / "train-assets"


def load_manifest(root: Path) -> list[dict[str, Any]]:
    return json.loads((Path(root) / "manifest.json").read_text())


# ------------------------------------------------------------------------------------------------
# batched evaluation
# ------------------------------------------------------------------------------------------------
@dataclass
class _Prim:
    node: int
    start: int
    count: int
    base: np.ndarray  # (n, 3) POSITION
    targets: np.ndarray | None  # (K, n, 3) morph position deltas
    default_weights: np.ndarray | None
    skin: int | None
    jidx: np.ndarray | None  # (n, 4·sets)
    wts: np.ndarray | None


class BakedAsset:
    """An animated asset evaluated frame-batched; vertices welded (and decimated) for the model.

    ``frames(animation, times)`` -> (T, M, 3) in the canonical frame (facing +Z); ``faces`` (F, 3)
    index those M vertices; ``raw_frames`` gives the un-welded ``AnimatedAsset`` order.
    """

    def __init__(self, path: Path, facing_yaw: float = 0.0, max_vertices: int = 8191) -> None:
        self.path = Path(path)
        self.asset = AnimatedAsset(self.path)
        doc = self.asset.document
        self.names = self.asset.animation_names
        self.rotation = rot_y(np.radians(facing_yaw))
        j = doc.json
        self.prims: list[_Prim] = []
        for inst in self.asset.instances:
            node = j["nodes"][inst.node]
            mesh = j["meshes"][inst.mesh]
            prim = mesh["primitives"][inst.primitive]
            attrs = prim["attributes"]
            base = doc.accessor(attrs["POSITION"]).astype(np.float64)
            tg = [t for t in (prim.get("targets") or [])]
            targets = None
            if tg:
                targets = np.stack([doc.accessor(t["POSITION"]).astype(np.float64) if "POSITION" in t
                                    else np.zeros_like(base) for t in tg])
            dw = node.get("weights", mesh.get("weights"))
            skin = node.get("skin") if ("skin" in node and "JOINTS_0" in attrs and "WEIGHTS_0" in attrs) else None
            jidx = wts = None
            if skin is not None:
                js, ws, s = [], [], 0
                while f"JOINTS_{s}" in attrs and f"WEIGHTS_{s}" in attrs:
                    js.append(doc.accessor(attrs[f"JOINTS_{s}"]).astype(np.int64))
                    ws.append(doc.accessor(attrs[f"WEIGHTS_{s}"]).astype(np.float64))
                    s += 1
                jidx, wts = np.concatenate(js, axis=1), np.concatenate(ws, axis=1)
            self.prims.append(_Prim(inst.node, inst.start, inst.count, base, targets,
                                    None if dw is None else np.asarray(dw, np.float64), skin, jidx, wts))
        self.n_raw = sum(p.count for p in self.prims)
        self.skins = []
        for sk in j.get("skins", []) or []:
            joints = list(sk.get("joints", []))
            if "inverseBindMatrices" in sk:
                ibm = doc.accessor(sk["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
            else:
                ibm = np.broadcast_to(np.eye(4), (len(joints), 4, 4))
            self.skins.append((joints, np.asarray(ibm[: len(joints)])))
        self.joint_nodes = sorted({n for joints, _ in self.skins for n in joints})
        nodes = j.get("nodes", []) or []
        self._static_local = {i: node_local_matrix(n) for i, n in enumerate(nodes)}
        self._order = _traversal(j)
        self._topology(max_vertices)

    # ---- topology: weld on a few poses, then decimate to the budget ---------------------------
    def _topology(self, max_vertices: int) -> None:
        poses = [self.asset.rest_vertices()]
        for a in range(min(len(self.names), 2)):
            t0, t1 = self.asset.duration(a)
            poses.append(self.raw_frames(a, np.array([0.5 * (t0 + t1)]))[0])
        key = np.concatenate(poses, axis=1)
        _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
        inverse = inverse.reshape(-1)
        order = np.argsort(first, kind="stable")  # welded vertices in order of first occurrence
        rank = np.empty_like(order)
        rank[order] = np.arange(order.size)
        self.keep = first[order]
        faces = rank[inverse[self.asset.faces]]
        faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
        self.n_welded = int(self.keep.size)
        self.decimated = self.n_welded > max_vertices
        if self.decimated:
            rep, faces = _cluster(poses[0][self.keep], faces, max_vertices)
            self.keep = self.keep[rep]
        self.faces = faces.astype(np.int64)

    def _world(self, animation: int, times: np.ndarray, offsets: dict[int, np.ndarray] | None):
        """World matrices {node: (T, 4, 4)} and morph weights {node: (T, K)} at ``times``, all at once.

        The same sampling rules as ``worker.meshio.evaluate_channels`` (clamped ends, STEP, LINEAR with
        slerp for rotations, CUBICSPLINE), vectorised over time.
        """
        doc = self.asset.document
        nodes = doc.json.get("nodes", [])
        T = len(times)
        trs: dict[int, dict[str, np.ndarray]] = {}
        weights: dict[int, np.ndarray] = {}
        anims = doc.json.get("animations", []) or []
        if anims:
            anim = anims[animation]
            for ch in anim.get("channels", []):
                target = ch.get("target", {})
                ni, path = target.get("node"), target.get("path")
                if not isinstance(ni, int) or not 0 <= ni < len(nodes):
                    continue
                value = _sample_batch(doc, anim["samplers"][ch["sampler"]], times, path)
                if path == "weights":
                    weights[ni] = value
                elif path in ("translation", "rotation", "scale"):
                    trs.setdefault(ni, {})[path] = value
        local: dict[int, np.ndarray] = {}
        for ni, parts in trs.items():
            node = nodes[ni]
            if "matrix" in node:
                continue
            t = parts.get("translation", np.broadcast_to(np.asarray(node.get("translation", [0, 0, 0]), float), (T, 3)))
            q = parts.get("rotation", np.broadcast_to(np.asarray(node.get("rotation", [0, 0, 0, 1]), float), (T, 4)))
            sc = parts.get("scale", np.broadcast_to(np.asarray(node.get("scale", [1, 1, 1]), float), (T, 3)))
            local[ni] = _trs_batch(t, q, sc)
        for ni, rot in (offsets or {}).items():
            base = local.get(ni, np.broadcast_to(node_local_matrix(nodes[ni]), (T, 4, 4)))
            m = np.broadcast_to(np.eye(4), (T, 4, 4)).copy()
            m[:, :3, :3] = rot
            local[ni] = base @ m
        world: dict[int, np.ndarray] = {}
        for ni, parent in self._order:
            lm = local.get(ni)
            if lm is None:
                lm = self._static_local[ni]
            world[ni] = lm if parent is None else world[parent] @ lm
        return world, weights

    def raw_frames(self, animation: int, times: np.ndarray,
                   offsets: dict[int, np.ndarray] | None = None) -> np.ndarray:
        """(T, N, 3) world vertices in ``AnimatedAsset`` order; ``offsets``: node -> (T, 3, 3) local rotations."""
        times = np.asarray(times, dtype=np.float64)
        T = len(times)
        world, weights = self._world(animation, times, offsets)
        out = np.empty((T, self.n_raw, 3))
        for p in self.prims:
            pos = np.repeat(p.base[None], T, axis=0)
            if p.targets is not None:
                w = weights.get(p.node)
                if w is None:
                    w = np.broadcast_to(p.default_weights if p.default_weights is not None
                                        else np.zeros(len(p.targets)), (T, len(p.targets)))
                pos = pos + np.einsum("tk,knc->tnc", w, p.targets)
            node_w = world[p.node]
            if node_w.ndim == 2:
                node_w = np.broadcast_to(node_w, (T, 4, 4))
            if p.skin is not None:
                joints, ibm = self.skins[p.skin]
                jw = np.stack([np.broadcast_to(world.get(jn, np.eye(4)), (T, 4, 4)) for jn in joints], axis=1)
                G = np.ascontiguousarray((jw @ ibm[None])[:, :, :3, :])  # (T, J, 3, 4)
                if p.targets is None:
                    v = linear_blend_skinning(p.base, p.jidx, p.wts, G)
                else:
                    v = np.concatenate([linear_blend_skinning(pos[t], p.jidx, p.wts, G[t:t + 1]) for t in range(T)])
                lost = p.wts.sum(axis=1) <= 1e-12
                if lost.any():  # vertices without weights follow their node, as meshio does
                    v[:, lost] = np.einsum("tab,tnb->tna", node_w[:, :3, :3], pos[:, lost]) + node_w[:, None, :3, 3]
            else:
                v = np.einsum("tab,tnb->tna", node_w[:, :3, :3], pos) + node_w[:, None, :3, 3]
            out[:, p.start:p.start + p.count] = v
        return out

    def frames(self, animation: int, times: np.ndarray, offsets: dict[int, np.ndarray] | None = None) -> np.ndarray:
        """(T, M, 3) welded vertices in the canonical frame (facing +Z)."""
        v = self.raw_frames(animation, times, offsets)[:, self.keep]
        return v @ self.rotation.T

    def rest(self) -> np.ndarray:
        return self.asset.rest_vertices()[self.keep] @ self.rotation.T

    def clip_fps(self, animation: int) -> float:
        """The clip's own frame rate: the typical keyframe spacing, snapped to a common rate."""
        doc = self.asset.document
        anim = doc.json["animations"][animation]
        steps = []
        for s in anim.get("samplers", []):
            t = doc.accessor(s["input"])[:, 0]
            d = np.diff(t)
            d = d[d > 1e-6]
            if d.size:
                steps.append(float(np.median(d)))
        if not steps:
            return 30.0
        fps = 1.0 / float(np.median(steps))
        near = min(COMMON_FPS, key=lambda c: abs(c - fps))
        return near if abs(near - fps) < 0.1 * near else float(np.clip(fps, 12.0, 60.0))


def _traversal(doc: dict[str, Any]) -> list[tuple[int, int | None]]:
    """(node, parent) pairs of the default scene, parents first (the order of ``scene_world_matrices``)."""
    nodes = doc.get("nodes", []) or []
    scenes = doc.get("scenes", []) or []
    if scenes:
        roots = list(scenes[doc.get("scene", 0)].get("nodes", []) or [])
    else:
        children = {c for n in nodes for c in (n.get("children", []) or [])}
        roots = [i for i in range(len(nodes)) if i not in children]
    out: list[tuple[int, int | None]] = []
    stack: list[tuple[int, int | None]] = [(r, None) for r in reversed(roots)]
    while stack:
        idx, parent = stack.pop()
        out.append((idx, parent))
        for c in reversed(nodes[idx].get("children", []) or []):
            stack.append((c, idx))
    return out


def _trs_batch(t: np.ndarray, q: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(T, 3), (T, 4) xyzw, (T, 3) -> (T, 4, 4), as ``worker.gltf.trs_matrix`` frame by frame."""
    n = np.linalg.norm(q, axis=1, keepdims=True)
    q = np.where(n > 0, q / np.where(n > 0, n, 1.0), np.array([0.0, 0.0, 0.0, 1.0]))
    x, y, z, w = q.T
    rot = np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)
    m = np.broadcast_to(np.eye(4), (len(t), 4, 4)).copy()
    m[:, :3, :3] = rot * s[:, None, :]
    m[:, :3, 3] = t
    return m


def _sample_batch(doc: Any, sampler: dict[str, Any], times: np.ndarray, path: str) -> np.ndarray:
    """``worker.meshio._sample`` at every time of ``times`` -> (T, width)."""
    keys = doc.accessor(sampler["input"])[:, 0].astype(np.float64)
    values = doc.accessor(sampler["output"]).astype(np.float64)
    interp = sampler.get("interpolation", "LINEAR")
    n = keys.shape[0]
    cubic = interp == "CUBICSPLINE"
    per_key = values.reshape(n, -1)
    if cubic:
        per_key = per_key.reshape(n, 3, -1)
    val = per_key[:, 1] if cubic else per_key  # (n, width) key values
    T = times.shape[0]
    out = np.empty((T, val.shape[1]))
    lo = (times <= keys[0]) | (n == 1)
    hi = (times >= keys[-1]) & ~lo
    mid = ~(lo | hi)
    out[lo] = val[0]
    out[hi] = val[-1]
    if mid.any():
        t = times[mid]
        k = np.searchsorted(keys, t, side="right") - 1
        t0, t1 = keys[k], keys[k + 1]
        dt = t1 - t0
        a = ((t - t0) / dt)[:, None]
        if interp == "STEP":
            out[mid] = per_key[k]
        elif cubic:
            p0, m0 = per_key[k, 1], per_key[k, 2] * dt[:, None]
            p1, m1 = per_key[k + 1, 1], per_key[k + 1, 0] * dt[:, None]
            a2, a3 = a * a, a * a * a
            out[mid] = (2 * a3 - 3 * a2 + 1) * p0 + (a3 - 2 * a2 + a) * m0 + (-2 * a3 + 3 * a2) * p1 + (a3 - a2) * m1
        elif path == "rotation":
            out[mid] = _slerp_batch(val[k], val[k + 1], a[:, 0])
        else:
            out[mid] = (1 - a) * val[k] + a * val[k + 1]
    if path == "rotation":  # normalised; a zero quaternion means identity (meshio._finish)
        n = np.linalg.norm(out, axis=1, keepdims=True)
        out = np.where(n > 0, out / np.where(n > 0, n, 1.0), np.array([0.0, 0.0, 0.0, 1.0]))
    return out


def _slerp_batch(q0: np.ndarray, q1: np.ndarray, a: np.ndarray) -> np.ndarray:
    """``worker.meshio._slerp`` row by row: shortest arc, nlerp when nearly parallel."""
    q0 = q0 / np.linalg.norm(q0, axis=1, keepdims=True)
    q1 = q1 / np.linalg.norm(q1, axis=1, keepdims=True)
    dot = np.einsum("ij,ij->i", q0, q1)
    q1 = np.where((dot < 0)[:, None], -q1, q1)
    dot = np.abs(dot)
    a = a[:, None]
    near = (dot > 0.9995)[:, None]
    lin = (1 - a) * q0 + a * q1
    lin = lin / np.linalg.norm(lin, axis=1, keepdims=True)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))[:, None]
    sin_t = np.where(near, 1.0, np.sin(theta))
    sl = (np.sin((1 - a) * theta) * q0 + np.sin(a * theta) * q1) / sin_t
    return np.where(near, lin, sl)


def _cluster(v: np.ndarray, faces: np.ndarray, max_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering to at most ``max_vertices``: (kept vertex indices (M,), faces into them)."""
    lo, ext = v.min(axis=0), float(np.ptp(v, axis=0).max())
    a, b = 8, 4096
    best = None
    while a <= b:  # the finest grid whose occupied cells fit the budget
        g = (a + b) // 2
        cell = np.floor((v - lo) / (ext / g)).astype(np.int64)
        _, labels = np.unique(cell, axis=0, return_inverse=True)
        n = int(labels.max()) + 1
        if n <= max_vertices:
            best, a = labels.reshape(-1), g + 1
        else:
            b = g - 1
    labels = best
    n = int(labels.max()) + 1
    centre = np.zeros((n, 3))
    np.add.at(centre, labels, v)
    centre /= np.bincount(labels, minlength=n)[:, None]
    d = np.linalg.norm(v - centre[labels], axis=1)
    order = np.lexsort((d, labels))  # per cluster, the vertex closest to its centre first
    first = np.ones(order.size, dtype=bool)
    first[1:] = labels[order][1:] != labels[order][:-1]
    rep = order[first]  # rep[c] = representative of cluster c
    f = labels[faces]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    _, uniq = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    f = f[np.sort(uniq)]
    used = np.zeros(n, dtype=bool)
    used[f.ravel()] = True
    remap = np.cumsum(used) - 1
    return rep[used], remap[f]


# ------------------------------------------------------------------------------------------------
# survey
# ------------------------------------------------------------------------------------------------
def survey_assets(root: Path, max_vertices: int = 8191, min_displacement: float = 0.01,
                  samples: int = 5) -> list[dict[str, Any]]:
    """For every manifest asset: usable clips (index, name, range, fps, cyclic) or why it is skipped.

    A clip is static when no vertex moves by ``min_displacement`` of the rest bounding-box diagonal
    at ``samples`` times over its range (the paper drops clips with displacement < 0.01).
    """
    root = Path(root)
    report = []
    for entry in load_manifest(root):
        row: dict[str, Any] = {"id": entry["id"], "file": entry["file"], "category": entry.get("category"),
                               "facing_yaw": FACING_YAW.get(entry.get("facing_guess", ""), 0.0), "clips": [],
                               "skipped_clips": {}}
        try:
            baked = BakedAsset(root / entry["file"], row["facing_yaw"], max_vertices)
        except (RDMeshError, ValueError, KeyError, IndexError) as exc:
            row.update(status="skipped", reason=f"does not load: {exc}"[:200])
            report.append(row)
            continue
        row.update(vertices_raw=baked.n_raw, vertices_welded=baked.n_welded, vertices=int(baked.keep.size),
                   faces=int(baked.faces.shape[0]), decimated=baked.decimated)
        if baked.faces.shape[0] / max(baked.keep.size, 1) >= 2.5:
            row.update(status="skipped", reason="face/vertex ratio >= 2.5")
            report.append(row)
            continue
        rest = baked.rest()
        diag = float(np.linalg.norm(np.ptp(rest, axis=0)))
        for a, name in enumerate(baked.names):
            t0, t1 = baked.asset.duration(a)
            if t1 - t0 <= 1e-6:
                row["skipped_clips"][name] = "no time range"
                continue
            v = baked.frames(a, np.linspace(t0, t1, samples))
            disp = float(np.linalg.norm(v - v[:1], axis=-1).max()) / max(diag, 1e-12)
            if not np.isfinite(v).all():
                row["skipped_clips"][name] = "non-finite vertices"
                continue
            if disp < min_displacement:
                row["skipped_clips"][name] = f"static (max displacement {disp:.4f} of the bbox diagonal)"
                continue
            cyclic = float(np.linalg.norm(v[-1] - v[0], axis=-1).mean()) / max(diag, 1e-12) < 0.01
            row["clips"].append({"index": a, "name": name, "t0": t0, "t1": t1, "fps": baked.clip_fps(a),
                                 "cyclic": cyclic, "displacement": round(disp, 4)})
        if row["clips"]:
            row.update(status="ok")
        else:
            row.update(status="skipped", reason="no clip moves the mesh")
        report.append(row)
    return report


# ------------------------------------------------------------------------------------------------
# the clip source
# ------------------------------------------------------------------------------------------------
@dataclass
class RealAssetSource:
    """Windows of the real assets' clips (a :class:`model.data.clips.ClipSource`).

    Assets are drawn uniformly over model groups (the KayKit and Mixamo libraries share one mesh over
    many files), then a file of the group, then a clip. ``repose`` is the share of clips re-posed by
    smooth random rotations (at most ``repose_deg``) of a random subset of the skin joints.
    """

    root: Path
    survey: list[dict[str, Any]]
    max_vertices: int = 8191
    repose: float = 0.4
    repose_deg: float = 20.0
    clips_per_asset: tuple[int, int] = (2, 4)
    condition_probs: dict[str, float] | None = None
    name: str = "real"
    _cache: dict[str, BakedAsset] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        manifest = {e["id"]: e for e in load_manifest(self.root)}
        groups: dict[str, list[dict[str, Any]]] = {}
        for row in self.survey:
            if row.get("status") == "ok":
                g = manifest.get(row["id"], {}).get("model_group") or row["id"]
                groups.setdefault(g, []).append(row)
        self._groups = [groups[g] for g in sorted(groups)]
        if not self._groups:
            raise ValueError("no usable real asset")

    def _asset(self, row: dict[str, Any]) -> BakedAsset:
        if row["id"] not in self._cache:
            if len(self._cache) >= 64:  # keep memory bounded
                self._cache.pop(next(iter(self._cache)))
            self._cache[row["id"]] = BakedAsset(Path(self.root) / row["file"], row["facing_yaw"], self.max_vertices)
        return self._cache[row["id"]]

    def _offsets(self, baked: BakedAsset, rng: np.random.Generator, times: np.ndarray) -> dict[int, np.ndarray]:
        nodes = baked.joint_nodes
        if not nodes:
            return {}
        chosen = rng.choice(nodes, size=max(1, int(len(nodes) * rng.uniform(0.2, 0.6))), replace=False)
        out = {}
        for n in chosen:
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            a0 = rng.uniform(-1, 1) * np.radians(self.repose_deg)
            a1 = rng.uniform(0, 0.5) * np.radians(self.repose_deg)
            f, ph = rng.uniform(0.2, 1.0), rng.uniform(0, 2 * np.pi)
            ang = a0 + a1 * np.sin(2 * np.pi * f * times + ph)
            out[int(n)] = axis_angle_matrix(ang[:, None] * axis)
        return out

    def clips(self, rng: np.random.Generator, n_frames: int, fps: float) -> list[Clip]:
        group = self._groups[int(rng.integers(len(self._groups)))]
        row = group[int(rng.integers(len(group)))]
        baked = self._asset(row)
        usable = row["clips"]
        out = []
        for _ in range(int(rng.integers(self.clips_per_asset[0], self.clips_per_asset[1] + 1))):
            c = usable[int(rng.integers(len(usable)))]
            speed = float(rng.uniform(0.8, 1.25))
            step = speed / c["fps"]
            span = (n_frames - 1) * step
            dur = c["t1"] - c["t0"]
            start = c["t0"] + (rng.uniform(0, dur - span) if dur > span else 0.0)
            times = start + step * np.arange(n_frames)
            if c["cyclic"] and dur > 0:
                times = c["t0"] + np.mod(times - c["t0"], dur)
            repose = bool(rng.random() < self.repose)
            kinds = ("first", "frame", "rest", "other_motion") if len(usable) > 1 else ("first", "frame", "rest")
            condition = choose_condition(rng, self.condition_probs, kinds)
            t_cond = None
            other = None
            if condition == "frame":
                t_cond = float(rng.uniform(c["t0"], c["t1"]))
            elif condition == "other_motion":
                other = [o for o in usable if o["index"] != c["index"]][int(rng.integers(len(usable) - 1))]
                t_cond = float(rng.uniform(other["t0"], other["t1"]))
            all_t = times if t_cond is None else np.append(times, t_cond)
            offsets = self._offsets(baked, rng, all_t) if repose else None
            if other is not None:
                head = None if offsets is None else {k: v[:-1] for k, v in offsets.items()}
                seq = baked.frames(c["index"], times, head)
                cond = baked.frames(other["index"], np.array([t_cond]),
                                    None if offsets is None else {k: v[-1:] for k, v in offsets.items()})[0]
            else:
                v = baked.frames(c["index"], all_t, offsets)
                seq = v[:n_frames]
                cond = v[-1] if condition == "frame" else (seq[0] if condition == "first" else baked.rest())
            meta = {"asset": row["id"], "clip_fps": c["fps"], "speed": round(speed, 4), "t_start": round(start, 4),
                    "reposed": repose, "decimated": baked.decimated}
            if other is not None:
                meta["cond_motion"] = other["name"]
            out.append(Clip(seq=seq, cond=cond, faces=baked.faces, family="real", kind=str(row.get("category")),
                            motion=c["name"], condition=condition, meta=meta))
        return out


def real_and_procedural_sources(root: str, survey: list[dict[str, Any]]) -> dict[str, Any]:
    """The generation factory: every procedural family plus ``real`` (module level, so it pickles)."""
    from model.data.procedural import procedural_sources

    sources: dict[str, Any] = dict(procedural_sources())
    sources["real"] = RealAssetSource(Path(root), survey)
    return sources
