"""Articulated pose search for a single image (issue 11): rotate whole parts of the mesh, keep what fits.

From a far pose (a T-pose against a figure with its arms down, a flamingo's wings in the other half of a
flap) the silhouette refinement of :mod:`worker.refine` ends in a local minimum: its point terms pull a
limb that lies outside the mask towards the *nearest* mask pixels, not round its joint onto the limb's
place (docs/windows.md). This module takes large discrete steps instead, and the refinement then fits
the outline from there.

**Parts.** ``nodes`` control nodes by farthest point sampling on the rest mesh, geodesic (mesh-graph)
distances from each. For every node ``j`` and each of its ``neighbours`` geodesically nearest nodes
``k``, the part is the side of the mesh nearer to ``k`` than to ``j`` (a geodesic bisector), with a soft
edge: weight ``sigmoid((d_j − d_k) / (softness · spacing))``. Only the smaller side is kept (rotating
the larger side is the same move up to a rotation of the whole subject). Its pivot is the centroid of
the current pose's vertices on the bisector (weight 0.35–0.65): the joint between the two nodes. A
limb's nodes give the limb beyond each of its joints; a torso node and a head node give the head. Pairs
that are no joint (two nodes on either side of a thin part split it lengthwise) stay in the list: no
move of them raises the IoU much.

**Moves.** A part turned about its pivot by ±30°, ±60° or ±90° about the camera's x, y or z axis; each
vertex moves by its weight times the turn's displacement (linear blend at the bisector).

**Search.** Greedy: every round scores all moves of the current pose and takes the best, while it
raises the silhouette IoU by at least ``min_gain``, for at most ``rounds`` rounds. Screening renders all
candidates in batches through one camera: the job's camera of the current pose on a canvas twice as wide
and high (same focal length, so the same perspective, and room for a part turned out of view), the
subject at twice the framed size, each candidate framed by its own box. The few best are then scored by
the job's own IoU function (the exact framing of DESIGN.md §3), which decides. The batched screen is why
this does not call :func:`model.silhouette.render_framed_silhouettes` per candidate: that costs about
9 ms per call for a 2k-vertex mesh (camera fit, argument checks, one-frame dispatch), the batch about
2 ms per candidate (measured on the dev robot, 2 cores).

Measured through the job (``rdmesh eval ../shared/data/dev --image --refine full``, seeds 0-2; docs/windows.md):
IoU flamingo / fox / robot / soldier 0.806 / 0.951 / 0.821 / 0.900 on average over the seeds (session 12),
against 0.691 / 0.942 / 0.693 / 0.897 with the restarts alone; with the softer refinements after the search
(:func:`worker.refine.after_search`, session 13) 0.823 / 0.952 / 0.850 / 0.908, every clip ≥ 0.8 at each seed.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from model.camera import Camera, fit_camera
from model.silhouette import frame, render_silhouettes, silhouette_iou
from worker.refine import control_nodes, geodesic_distances, mesh_edges

__all__ = ["ANGLES_DEG", "Parts", "SearchResult", "mesh_parts", "move_rotations", "search_pose"]

#: Turns tried for every part (degrees, about each camera axis). ±15° and ±120…150° as well were worse on
#: the dev flamingo (0.703 against 0.768 after the refinement) and twice as slow.
ANGLES_DEG: tuple[float, ...] = (-90.0, -60.0, -30.0, 30.0, 60.0, 90.0)


@dataclass(frozen=True)
class Parts:
    """The movable parts of a mesh: soft membership weights and each part's bisector vertices."""

    weights: np.ndarray = field(repr=False)  # (R, N) in [0, 1]
    bands: tuple[np.ndarray, ...] = field(repr=False)  # R index arrays: the vertices at the part's joint
    pairs: tuple[tuple[int, int], ...] = ()  # (pivot node, part node) indices into the FPS nodes

    def __len__(self) -> int:
        return int(self.weights.shape[0])


@dataclass
class SearchResult:
    """The pose after the search, its IoU (the job's function) and the moves taken."""

    pose: np.ndarray = field(repr=False)  # (N, 3)
    iou: float
    iou_start: float
    moves: list[dict[str, float | int]] = field(default_factory=list)
    candidates: int = 0  # poses screened
    seconds: float = 0.0


def mesh_parts(rest: np.ndarray, faces: np.ndarray, nodes: int = 16, neighbours: int = 4,
               softness: float = 0.15) -> Parts:
    """The parts of the mesh ``rest`` (N, 3) with ``faces`` (F, 3) (see the module docstring)."""
    rest = np.asarray(rest, dtype=np.float64)
    centre = rest.mean(axis=0)
    c = (rest - centre) / (float(np.abs(rest - centre).max()) or 1.0)
    edges = mesh_edges(faces)
    K = max(2, min(int(nodes), len(c)))
    idx = control_nodes(c, K)
    D = geodesic_distances(c, edges, idx) if len(edges) else np.linalg.norm(c[idx][:, None] - c[None], axis=-1)
    Dn = D[:, idx]
    spacing = float(np.sort(Dn, axis=1)[:, 1].mean()) or 1.0
    weights, bands, pairs = [], [], []
    for j in range(K):
        for k in np.argsort(Dn[j])[1:neighbours + 1]:
            diff = D[j] - D[k]  # > 0: nearer to k
            w = 0.5 * (1.0 + np.tanh(0.5 * diff / (softness * spacing)))  # the logistic, overflow-free
            if w.sum() > 0.5 * len(w):
                continue
            band = np.flatnonzero((w > 0.35) & (w < 0.65))
            if band.size < 3:
                band = np.argsort(np.abs(w - 0.5))[:10]
            if any(float(np.abs(w - u).mean()) < 0.02 for u in weights):  # the same part from another pair
                continue
            weights.append(w)
            bands.append(band)
            pairs.append((int(j), int(k)))
    W = np.stack(weights) if weights else np.zeros((0, len(c)))
    return Parts(weights=W, bands=tuple(bands), pairs=tuple(pairs))


def move_rotations(angles_deg: tuple[float, ...] = ANGLES_DEG) -> np.ndarray:
    """(3 · len(angles), 3, 3): rotations by each angle about the x, y and z axes."""
    out = []
    for axis in range(3):
        for a in np.radians(np.asarray(angles_deg, dtype=np.float64)):
            c, s = np.cos(a), np.sin(a)
            i, j = [(1, 2), (2, 0), (0, 1)][axis]
            R = np.eye(3)
            R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
            out.append(R)
    return np.stack(out)


def _screen(poses: np.ndarray, faces: np.ndarray, fg: np.ndarray, size: int, around: np.ndarray) -> np.ndarray:
    """Approximate framed IoU (C,) of ``poses`` (C, N, 3) with the mask ``fg`` (S, S): one camera for all,
    the job's camera of the pose ``around`` (so the same perspective) on a canvas twice as wide and high
    (same focal length), so that a part turned outside the job's view is still seen."""
    r = 2 * size
    cam = fit_camera(around, size=(r, r))
    wide = Camera(position=cam.position, look_at=cam.look_at, up=cam.up, width=2 * r, height=2 * r,
                  yfov_deg=2.0 * math.degrees(math.atan(2.0 * math.tan(math.radians(cam.yfov_deg) / 2.0))))
    sil = render_silhouettes(poses, faces, wide)  # (C, 2r, 2r)
    out = np.zeros(len(poses))
    for i in range(len(poses)):
        try:
            out[i] = silhouette_iou(frame(sil[i:i + 1], size).masks, fg[None])[0]
        except ValueError:  # nothing in view
            out[i] = 0.0
    return out


def search_pose(pose: np.ndarray, faces: np.ndarray, parts: Parts, mask: np.ndarray,
                iou_fn: Callable[[np.ndarray], float], *, rounds: int = 12, min_gain: float = 0.005,
                angles_deg: tuple[float, ...] = ANGLES_DEG, verify: int = 4, batch: int = 64,
                progress: Callable[[float], None] | None = None) -> SearchResult:
    """Greedy part rotations of ``pose`` (N, 3) onto the framed ``mask`` (S, S) (see the module docstring).

    ``iou_fn(pose) -> float`` is the job's IoU, which decides; the batched screen only ranks. ``verify``:
    how many of the best-screened moves ``iou_fn`` scores each round. Deterministic.
    """
    t0 = time.perf_counter()
    x = np.asarray(pose, dtype=np.float64).copy()
    fg = np.asarray(mask) > 0.5
    S = fg.shape[-1]
    rots = move_rotations(angles_deg)
    cur = start = float(iou_fn(x))
    moves: list[dict[str, float | int]] = []
    screened = 0
    labels = [(p, q) for p in range(len(parts)) for q in range(len(rots))]
    for rnd in range(rounds):
        if progress is not None:
            progress(rnd / rounds)
        if not labels:
            break
        scores = np.zeros(len(labels))
        for b0 in range(0, len(labels), batch):
            chunk = labels[b0:b0 + batch]
            cand = np.empty((len(chunk), *x.shape))
            for n, (p, q) in enumerate(chunk):
                cand[n] = _turn(x, parts, p, rots[q])
            scores[b0:b0 + len(chunk)] = _screen(cand, faces, fg, S, x)
            screened += len(chunk)
        best_iou, best = cur, None
        for n in np.argsort(-scores, kind="stable")[:verify]:
            p, q = labels[n]
            y = _turn(x, parts, p, rots[q])
            i = float(iou_fn(y))
            if i > best_iou:
                best_iou, best = i, (p, q, y)
        if best is None or best_iou < cur + min_gain:
            break
        p, q, x = best
        moves.append({"part": int(p), "axis": int(q // len(angles_deg)),
                      "degrees": float(angles_deg[q % len(angles_deg)]), "iou": round(best_iou, 4)})
        cur = best_iou
    if progress is not None:
        progress(1.0)
    return SearchResult(pose=x, iou=cur, iou_start=start, moves=moves, candidates=screened,
                        seconds=time.perf_counter() - t0)


def _turn(x: np.ndarray, parts: Parts, p: int, R: np.ndarray) -> np.ndarray:
    """``x`` (N, 3) with part ``p`` turned by ``R`` about its pivot (the current centroid of its joint band);
    each vertex moves by its weight times the turn's displacement (a linear blend at the joint). Turning
    each vertex by its weight times the angle instead (a bend) screened better but ended lower after the
    refinement on the dev clips (flamingo 0.673 against 0.735, robot 0.788 against 0.844; session 12)."""
    w = parts.weights[p]
    pivot = x[parts.bands[p]].mean(axis=0)
    y = (x - pivot) @ R.T + pivot
    return x + w[:, None] * (y - x)
