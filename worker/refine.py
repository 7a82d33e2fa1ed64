"""Test-time silhouette refinement (issue 9): pull an animated sequence onto the video's framed silhouettes.

The deformation is low-dimensional: per-frame rotations and translations of ``K`` control nodes chosen
by farthest point sampling on the condition mesh, blended to the vertices with smooth weights over
geodesic (mesh-graph) distance (embedded deformation), coarse to fine (passes with fewer nodes first,
each from the previous pass's result), a per-frame roll and shift of the whole subject in the image plane,
and one global image similarity (scale, translation) between the camera of DESIGN.md §3 and the video's
framing, first estimated in closed form from the per-frame bounding boxes.

Losses (no mesh rasteriser in the gradient path):

- *outside*: surface samples projected into the framed image look up the distance transform of the
  mask's background (bilinear): samples outside the mask are pulled in;
- *coverage*: every mask pixel the current mesh does not cover (the numba rasteriser says which, with
  no gradient) pulls its nearest projected sample towards it: the mask is filled;
- *rigidity*: edge lengths against the condition mesh and as-rigid-as-possible node transforms;
- *smoothness*: acceleration of the node trajectories;
- *depth*: node depth (along the camera axis, which silhouettes do not see) stays near the start.

Everything runs on CPU in float32 with torch autograd; geometry is normalised by the condition mesh's
scale (largest absolute centred coordinate) so the weights do not depend on the asset's units.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from model.camera import fit_camera
from model.silhouette import FOREGROUND_THRESHOLD, FRAME_MARGIN, rasterise_sequence

__all__ = ["AFTER_SEARCH_SOFTER", "MODES", "RefineResult", "RefineSettings", "acceleration", "after_search",
           "contact_edges", "edge_distortion", "jitter", "mesh_edges", "part_separation", "refine_sequence"]


@dataclass(frozen=True)
class RefineSettings:
    """Sizes, iteration counts and loss weights of one refinement mode."""

    nodes: int = 96  # control nodes (FPS on the condition mesh)
    blend: int = 6  # nodes blended into each vertex
    node_neighbours: int = 8  # ARAP neighbours of each node
    samples: int = 1000  # surface samples projected for the silhouette terms
    iters_global: int = 40  # first stage: similarity + per-frame rigid motion only
    iters: int = 160  # second stage: everything
    lr_rot: float = 0.03  # rad per step (Adam)
    lr_trans: float = 0.01  # normalised units per step
    # The rigid motion of the whole subject: a per-frame roll about the camera axis (the silhouettes see it)
    # and one rotation for the clip, off (lr 0): the mesh's frame is the video's up to ``view``, and a free
    # rotation turned subjects to fit outlines at the cost of 3D. On 16 engine clips (real train-assets,
    # `rdmesh data generate --count 16 --seed 7 --real-share 1.0`), `fast` from the static mesh (static EucD
    # 0.184): EucD 0.226 / IoU 0.800 with both free, 0.156 / 0.814 with the roll only.
    lr_global_rot: float = 0.0
    lr_global_roll: float = 0.05
    lr_global_trans: float = 0.04
    # The framing's scale (log) when the view is fixed (``refine_sequence(context=...)``): the fixed view is the
    # clip's as it starts, and while frames not refined yet stand in their start pose its box is not the video's.
    lr_zoom: float = 0.01
    w_out: float = 1.0
    w_cov: float = 1.0
    w_edge: float = 60.0
    w_arap: float = 10.0
    w_acc: float = 5.0
    # Acceleration of the deformed surface points. ``w_acc`` sees the node positions only, so node rotations
    # were free to change from frame to frame. On 16 engine clips (static start, `fast`): weight 0 / 10 / 30 /
    # 100 gave IoU 0.813 / 0.820 / 0.800 / 0.768, EucD 0.157 / 0.156 / 0.157 / 0.157, acceleration 2.44 /
    # 1.84 / 1.10 / 0.95 × the clips' own; `full` on 6 of them: IoU 0.940 with 0, 0.931 with 10 (docs/refine.md).
    w_acc_points: float = 0.0
    w_depth: float = 0.5
    # The depth term holds node depths to the job's start (``True``) rather than to the start of each pass.
    # Held to each pass's start, depth drifted from pass to pass: from the bind pose, the dev soldier's arms
    # ended 0.30 of its size behind the body (the truth: 0.01), as the outside term shrinks a part by moving it
    # away from the camera. `fast` from the static mesh, GT-rendered masks (bench/refine_sweep.py), EucD / IoU
    # on data/engine16 and data/engine48 (48 clips of 15 real assets, `--count 48 --seed 11 --real-share 1.0`):
    # per pass 0.148 / 0.904 and 0.213 / 0.930; to the start 0.148 / 0.909 and 0.211 / 0.930; with ``w_depth``
    # 2, 0.157 / 0.901 and 0.208 / 0.931 (the same pooled EucD and IoU, acceleration 3.77 against 4.67 × the
    # clips'); 8, 0.158 / 0.904 and 0.208 / 0.929 (session 29, docs/refine.md). On in `fast` only: in `full`'s
    # own settings the tuning clips lost EucD (engine16, `--mode full`: 0.155 -> 0.161), and on the dev videos
    # the IoU fell below 0.9; `full` has it through its `fast` stages.
    depth_to_start: bool = False
    # Frames pinned to given positions (``refine_sequence(anchor=...)``: a chained window's shared frames, which
    # the previous window has already animated), per frame times that frame's anchor weight in [0, 1].
    w_anchor: float = 100.0
    # Separate parts that touch (a head on a neck, armour on a body: connected components of the welded mesh, in
    # 79 of 117 train-asset families) are joined by contact edges, each vertex to its nearest vertex of another
    # part within ``contact_radius`` (normalised units, the mesh spans [-1, 1]): the blend weights reach across
    # them and the edge term holds up to ``contact_subset`` of them to their rest length with the mesh's edges.
    # Without them a part moved on its own nodes, or on nodes of the body far away, and came off it (session 30).
    # `fast` from the static mesh, GT-rendered masks (bench/refine_sweep.py), data/engine16 + data/engine48 pooled
    # (64 clips), EucD / IoU / jitter / part separation (:func:`part_separation`): radius 0 (off) 0.196 / 0.924 /
    # 3.60 / 0.059; 0.02 0.195 / 0.925 / 4.27 / 0.001; 0.05 0.194 / 0.922 / 4.11 / 0.001 with more edge distortion
    # (0.033 against 0.028). On in both modes with 0.02 (`full` not tuned on its own).
    contact_radius: float = 0.0
    contact_subset: int = 200
    cover_tol_px: float = 0.75  # uncovered pixels closer than this to a sample cost nothing
    cover_every: int = 4  # iterations between coverage renders (nearest-sample assignments are kept)
    edge_subset: int = 400  # random mesh edges in the edge-length term
    max_seconds: float | None = None  # safety net only: stop early past this wall time
    # Coarse-to-fine: (nodes, iterations) passes run first, each from the previous pass's result, the
    # rigid stage in the first pass only; then this level (``nodes``, ``iters``) from their result.
    coarse: tuple[tuple[int, int], ...] = ()
    # Outline term (session 25; 10 in both modes, `full`'s last pass cut from 200 to 120 iterations for it):
    # points on the render's outer outline, each pushed out where the float mask there is above 0.5 and in where
    # below: the first variation of the area term ∫ (0.5 − mask) over the silhouette, whose minimum is the mask's
    # own outline. The point terms above have their minimum off the truth: from the truth of the dev clips `fast`
    # ended at IoU 0.914 without it, 0.953 with it. On 16 engine clips, `fast` from the static mesh (with
    # ``frame_grad``): weight 0 / 5 / 10 / 30 gave IoU 0.832 / 0.873 / 0.889 / 0.864, EucD 0.157 / 0.151 / 0.153 /
    # 0.203 (one seed; rounding alone moves that mean by 0.02). Over 3 seeds, this `fast` against session 24's:
    # IoU 0.880 / 0.810, EucD 0.151 / 0.155. `full` on 8 of them: IoU 0.940 / EucD 0.146 at 18.8 s per clip,
    # against 0.902 / 0.144 at 18.4 s before (docs/refine.md).
    w_boundary: float = 0.0
    boundary_step_px: float = 1.0  # outline points per framed pixel of contour edge
    # The framing (union box of the projections, DESIGN.md §3) as a differentiable function of the four extreme
    # points, between refits (session 25; on in `fast`, off in `full`). Refitted without gradient only, it hid a
    # shift of the whole sequence: moving every frame moves the union box with it, so the framed image did not
    # change and the fit kept a fixed offset (the dev fox: 3 px sideways, IoU 0.61 with the outline term on).
    frame_grad: bool = False
    # Return each level's best state at a refit rather than its last (session 27, ``_refine_level``).
    keep_best: bool = True


#: After the restarts of a part-searched frame (``articulate``): up to this many rounds of a search from the
#: best pose and a refinement after it, while a round raises the IoU by at least ``POLISH_MIN_GAIN``.
POLISH_ROUNDS = 3
POLISH_MIN_GAIN = 0.005
#: The refinements after the part search (the restarts and the polish of ``articulate``) start from a pose
#: already near the image: they skip the mode's coarsest pass and keep edges and nodes rigid this many times
#: more softly. The searched pose's turned joints are stretched (linear blend), and the full rigidity pulled
#: those limbs back off the outline. From the dev robot's searched pose (IoU 0.760), six sample seeds of
#: ``full`` ended at 0.661-0.821 (mean 0.738), of this setting at 0.812-0.839 (mean 0.822); from the fox's
#: (0.898), means 0.828 and 0.908 (session 13, docs/windows.md).
AFTER_SEARCH_SOFTER = {"w_edge": 6.0, "w_arap": 5.0}


def after_search(cfg: RefineSettings) -> RefineSettings:
    """The settings of a refinement that starts from a part-searched pose (:data:`AFTER_SEARCH_SOFTER`)."""
    soft = {k: getattr(cfg, k) / f for k, f in AFTER_SEARCH_SOFTER.items()}
    return replace(cfg, coarse=cfg.coarse[1:], **soft)


MODES: dict[str, RefineSettings] = {
    "fast": RefineSettings(nodes=64, samples=1000, iters_global=30, iters=90, coarse=((16, 60),), cover_every=6,
                           w_acc_points=3.0, w_boundary=10.0, frame_grad=True, w_depth=2.0, depth_to_start=True,
                           contact_radius=0.02),
    "full": RefineSettings(nodes=128, samples=2000, edge_subset=1000, iters_global=50, iters=120,
                           coarse=((16, 100), (48, 100)), w_boundary=10.0, contact_radius=0.02),
}


@dataclass
class RefineResult:
    """A refined sequence and what the refinement saw."""

    frames: np.ndarray = field(repr=False)  # (T, N, 3) in the input's units and frame
    iou_start: np.ndarray = field(repr=False)  # (T,) IoU of the start at the mask resolution (internal camera)
    iou_end: np.ndarray = field(repr=False)  # (T,) same for the result
    iterations: int = 0
    seconds: float = 0.0
    losses: dict[str, float] = field(default_factory=dict)


# ------------------------------------------------------------------------------------ geometry helpers
def _half_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every triangle side of ``faces`` (F, 3) as a sorted vertex pair (H, 2), and its face (H,); degenerate
    sides (both ends the same vertex) left out."""
    f = np.asarray(faces, dtype=np.int64)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    fid = np.tile(np.arange(len(f)), 3)
    ok = e[:, 0] != e[:, 1]
    return e[ok], fid[ok]


def mesh_edges(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges (E, 2) int64 of triangles ``faces`` (F, 3)."""
    return np.unique(_half_edges(faces)[0], axis=0)


def edge_distortion(seq: np.ndarray, cond: np.ndarray, faces: np.ndarray) -> float:
    """Mean relative edge-length change |l_t − l_0| / l_0 of ``seq`` (T, N, 3) against ``cond`` (N, 3)."""
    e = mesh_edges(faces)
    l0 = np.linalg.norm(cond[e[:, 0]] - cond[e[:, 1]], axis=-1)
    ok = l0 > 1e-12 * max(float(l0.max(initial=0.0)), 1e-30)
    if not ok.any():
        return 0.0
    e, l0 = e[ok], l0[ok]
    lt = np.linalg.norm(seq[:, e[:, 0]] - seq[:, e[:, 1]], axis=-1)  # (T, E)
    return float(np.mean(np.abs(lt - l0) / l0))


#: Contact pairs of :func:`part_separation`: vertices of two parts closer than this at rest (normalised units).
SEPARATION_RADIUS = 0.02


def part_separation(seq: np.ndarray, rest: np.ndarray, faces: np.ndarray, radius: float = SEPARATION_RADIUS) -> float:
    """How far separate parts that touch in ``rest`` (N, 3) come apart in ``seq`` (T, N, 3): the mean over the
    :func:`contact_edges` of ``rest`` (``radius`` in units of its size, the largest coordinate about its centroid)
    of each pair's largest distance growth over the frames, in the same units; 0 for a mesh of one part. The mesh
    is welded first (:func:`model.weld.weld`), so a seam's copies are one vertex, not two parts."""
    return _separation_of(rest, faces, radius)(seq)


def _separation_of(rest: np.ndarray, faces: np.ndarray, radius: float = SEPARATION_RADIUS) -> Any:
    """:func:`part_separation` of ``rest`` and ``faces`` as a function of ``seq``: the weld and the contact pairs
    are found once for all the sequences scored against the same mesh."""
    from model.weld import weld

    wv, wf, inv = weld(np.asarray(rest, np.float64), faces)
    first = np.unique(inv, return_index=True)[1]  # each welded vertex's first copy
    size = float(np.abs(wv - wv.mean(axis=0)).max()) or 1.0
    pairs = contact_edges(wv / size, mesh_edges(wf), radius)
    g0 = np.linalg.norm(wv[pairs[:, 0]] - wv[pairs[:, 1]], axis=-1)

    def of(seq: np.ndarray) -> float:
        if not len(pairs):
            return 0.0
        x = np.asarray(seq, np.float64)[:, first[pairs]]  # (T, C, 2, 3)
        g = np.linalg.norm(x[:, :, 0] - x[:, :, 1], axis=-1)  # (T, C)
        return float(np.mean((g - g0).max(axis=0)) / size)

    return of


def acceleration(seq: np.ndarray) -> float:
    """Mean per-vertex |x(t+1) − 2 x(t) + x(t−1)| of ``seq`` (T, N, 3); 0 for fewer than 3 frames."""
    x = np.asarray(seq, np.float64)
    return float(np.linalg.norm(x[2:] - 2 * x[1:-1] + x[:-2], axis=-1).mean()) if len(x) > 2 else 0.0


def jitter(seq: np.ndarray, truth: np.ndarray) -> float:
    """:func:`acceleration` of ``seq`` over that of ``truth`` (same shape and units): 1 when the result moves as
    smoothly as the clip; nan when the truth does not accelerate (a still clip, or fewer than 3 frames)."""
    ref = acceleration(truth)
    return acceleration(seq) / ref if ref > 0 else float("nan")


def control_nodes(cond: np.ndarray, k: int) -> np.ndarray:
    """FPS indices (k,) on the vertex positions (start at vertex 0, as model/fps.py)."""
    from model.fps import farthest_point_sampling

    pts = torch.as_tensor(cond, dtype=torch.float32)[None]
    return farthest_point_sampling(pts, None, k)[0].numpy()


def geodesic_distances(cond: np.ndarray, edges: np.ndarray, sources: np.ndarray) -> np.ndarray:
    """Graph distances (K, N) along mesh edges from ``sources``; across components: Euclidean × 4."""
    n = cond.shape[0]
    w = np.linalg.norm(cond[edges[:, 0]] - cond[edges[:, 1]], axis=-1) + 1e-12
    g = coo_matrix((w, (edges[:, 0], edges[:, 1])), shape=(n, n)).tocsr()
    d = dijkstra(g, directed=False, indices=sources)
    eu = np.linalg.norm(cond[sources][:, None] - cond[None], axis=-1)
    return np.where(np.isfinite(d), d, 4.0 * eu + (np.nanmax(np.where(np.isfinite(d), d, np.nan)) or 0.0))


def contact_edges(cond: np.ndarray, edges: np.ndarray, radius: float) -> np.ndarray:
    """Pairs (C, 2) joining the connected components of the mesh (``cond`` (N, 3), its ``edges`` (E, 2)) that
    touch: every vertex with a vertex of another component closer than ``radius``, to the nearest such vertex
    (each pair once, the smaller index first)."""
    from scipy.sparse.csgraph import connected_components

    n = len(cond)
    if n < 2:
        return np.zeros((0, 2), np.int64)
    n_parts, part = connected_components(coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])),
                                                    shape=(n, n)), directed=False)
    if n_parts < 2:
        return np.zeros((0, 2), np.int64)
    tree = cKDTree(cond)
    d = tree.sparse_distance_matrix(tree, radius, output_type="ndarray")
    a, b, dist = d["i"].astype(np.int64), d["j"].astype(np.int64), d["v"]
    cross = part[a] != part[b]
    a, b, dist = a[cross], b[cross], dist[cross]
    if not len(a):
        return np.zeros((0, 2), np.int64)
    order = np.lexsort((b, dist, a))  # per vertex a: nearest first (ties: smaller index)
    a, b = a[order], b[order]
    head = np.r_[True, a[1:] != a[:-1]]
    pairs = np.sort(np.stack([a[head], b[head]], axis=1), axis=1)
    return np.unique(pairs, axis=0)


def _blend_weights(dist: np.ndarray, k: int) -> np.ndarray:
    """Dense (N, K) embedded-deformation weights from node distances ``dist`` (K, N): the k nearest nodes,
    w = (1 − d / d_{k+1})², normalised."""
    K, n = dist.shape
    k = min(k, K)
    order = np.argsort(dist, axis=0)  # (K, N)
    near = order[:k]  # (k, N)
    d = np.take_along_axis(dist, near, axis=0)
    dmax = np.take_along_axis(dist, order[k:k + 1], axis=0) if k < K else d[-1:] * 1.5 + 1e-9
    w = np.clip(1.0 - d / np.maximum(dmax, 1e-12), 0.0, None) ** 2
    w[0] = np.maximum(w[0], 1e-6)  # the nearest node always counts
    w /= w.sum(axis=0, keepdims=True)
    W = np.zeros((n, K), dtype=np.float64)
    np.put_along_axis(W.T, near, w, axis=0)
    return W


def _surface_samples(cond: np.ndarray, faces: np.ndarray, m: int, rng: np.random.Generator) -> tuple:
    """``m`` area-weighted samples: (faces index (m, 3), barycentric weights (m, 3))."""
    tri = cond[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=-1)
    p = area / area.sum() if area.sum() > 0 else np.full(len(faces), 1.0 / len(faces))
    fi = rng.choice(len(faces), size=m, p=p)
    r1, r2 = rng.random(m), rng.random(m)
    s = np.sqrt(r1)
    bary = np.stack([1.0 - s, s * (1.0 - r2), s * r2], axis=1)
    return faces[fi], bary


def _rodrigues(w: torch.Tensor) -> torch.Tensor:
    """Axis-angle (..., 3) -> rotation matrices (..., 3, 3); smooth at 0."""
    theta = torch.sqrt((w * w).sum(-1, keepdim=True) + 1e-12)
    k = w / theta
    kx, ky, kz = k.unbind(-1)
    z = torch.zeros_like(kx)
    K = torch.stack([z, -kz, ky, kz, z, -kx, -ky, kx, z], dim=-1).reshape(*w.shape[:-1], 3, 3)
    s = torch.sin(theta)[..., None]
    c = torch.cos(theta)[..., None]
    eye = torch.eye(3, dtype=w.dtype).expand_as(K)
    # cos θ I + sin θ [k]x + (1 − cos θ) k kᵀ, written without tiny batched matmuls (slow on CPU)
    return c * eye + s * K + (1.0 - c) * (k[..., :, None] * k[..., None, :])


# ------------------------------------------------------------------------------------ image helpers
def _iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    inter = (a & b).sum(axis=(1, 2))
    union = (a | b).sum(axis=(1, 2))
    return np.where(union > 0, inter / np.maximum(union, 1), 1.0)


# ------------------------------------------------------------------------------------ the refinement
@dataclass(frozen=True)
class _Masks:
    """What the losses read of the video's framed silhouettes; the same for every coarse-to-fine pass."""

    fg: np.ndarray  # (T, S, S) bool
    fg_count: np.ndarray  # (T,) foreground pixels, at least 1
    dt: torch.Tensor  # (T, 1, S, S) distance to the mask (0 inside), sampled bilinearly at pixel centres
    soft: torch.Tensor  # (T, 1, S, S) the float masks

    @classmethod
    def of(cls, masks: np.ndarray) -> _Masks:
        fg = masks > FOREGROUND_THRESHOLD
        dt = np.stack([ndimage.distance_transform_edt(~m) for m in fg]).astype(np.float32)
        dt = np.maximum(dt - 0.5, 0.0)
        dt[~fg.any(axis=(1, 2))] = 0.0  # an empty frame says nothing
        return cls(fg=fg, fg_count=np.maximum(fg.sum(axis=(1, 2)), 1), dt=torch.as_tensor(dt)[:, None],
                   soft=torch.as_tensor(np.clip(masks, 0.0, 1.0).astype(np.float32))[:, None])


@dataclass(frozen=True)
class _View:
    """The camera and framing of a sequence (DESIGN.md §3), in the normalised units of its condition mesh."""

    R: np.ndarray  # (3, 3) world -> camera rotation
    pos: np.ndarray  # (3,) camera position
    f: float  # focal length, camera pixels
    cxy: np.ndarray  # (2,) principal point
    near: float
    a: float  # framing: framed pixel = a * camera pixel + b
    b: np.ndarray  # (2,)


def _view_of(x: np.ndarray, S: int) -> tuple[_View, np.ndarray]:
    """The camera of :func:`~model.camera.fit_camera` for the sequence ``x`` (T, N, 3), and the framing that maps
    the square box around the union bounding box of the projections (side × FRAME_MARGIN) onto the S × S frame:
    closed form from the boxes, the rule that framed the video's masks -> (the view, camera pixels (T, N, 2))."""
    cam = fit_camera(x, size=(S, S))
    v = _View(R=cam.rotation(), pos=np.asarray(cam.position), f=cam.focal[0], cxy=np.asarray(cam.principal_point),
             near=cam.near, a=1.0, b=np.zeros(2))
    pixels = _camera_pixels(v, x)
    uv = np.ascontiguousarray(pixels.reshape(-1, 2).T)  # rows reduce far faster than columns (fit_camera)
    lo, hi = uv.min(axis=1), uv.max(axis=1)
    side = max(float((hi - lo).max()) * FRAME_MARGIN, 1e-9)
    a = S / side
    return replace(v, a=a, b=-a * (0.5 * (lo + hi) - 0.5 * side)), pixels


def _zoomed(a: Any, b: Any, z: Any, S: int) -> tuple[Any, Any]:
    """The framing ``a`` (scale), ``b`` (2,) zoomed by ``z`` about the centre of the S × S frame (numpy or torch)."""
    return a * z, S / 2 + z * (b - S / 2)


def _camera_pixels(v: _View, x: np.ndarray) -> np.ndarray:
    pc = (x - v.pos) @ v.R.T
    d = np.maximum(-pc[..., 2], v.near)
    return np.stack([v.cxy[0] + v.f * pc[..., 0] / d, v.cxy[1] - v.f * pc[..., 1] / d], -1)


class _Problem:
    """The fixed data of one refinement (normalised units): nodes, weights, optimisation points, camera, masks.

    The optimisation evaluates the deformation only at P points: ``samples`` area-weighted surface samples
    (for the silhouette terms) followed by the endpoints of ``edge_subset`` mesh edges (for the edge term);
    the full vertex set is deformed without gradient for the coverage render and the result.
    """

    def __init__(self, cond: np.ndarray, faces: np.ndarray, init: np.ndarray, masks: _Masks,
                 cfg: RefineSettings, seed: int, anchor: tuple[np.ndarray, np.ndarray] | None = None,
                 depth_ref: np.ndarray | None = None, context: np.ndarray | None = None) -> None:
        self.centre = cond.mean(axis=0)
        self.scale = float(np.abs(cond - self.centre).max()) or 1.0
        c = (cond - self.centre) / self.scale
        x0 = (init - self.centre) / self.scale  # (T, N, 3)
        self.T, self.N = x0.shape[:2]
        self.faces = np.ascontiguousarray(faces, dtype=np.int64)
        self.fg, self.fg_count, self.dt, self.soft = masks.fg, masks.fg_count, masks.dt, masks.soft
        self.S = self.fg.shape[-1]
        # the outline term also needs each edge's faces
        self.edge_faces = _edge_faces(self.faces) if cfg.w_boundary else None
        edges = mesh_edges(self.faces) if self.edge_faces is None else self.edge_faces[0]
        contact = contact_edges(c, edges, cfg.contact_radius) if cfg.contact_radius > 0 else np.zeros((0, 2), np.int64)
        K = max(1, min(cfg.nodes, self.N))
        self.node_idx = control_nodes(c, K)
        graph = np.concatenate([edges, contact]) if len(contact) else edges
        dist = geodesic_distances(c, graph, self.node_idx) if len(graph) else np.linalg.norm(
            c[self.node_idx][:, None] - c[None], axis=-1)
        W = _blend_weights(dist, cfg.blend)  # (N, K)
        self.W = torch.as_tensor(W, dtype=torch.float32)
        kk = min(cfg.node_neighbours, K - 1)
        self.nbr = np.argsort(dist[:, self.node_idx], axis=1)[:, 1:kk + 1] if kk > 0 else np.zeros((K, 0), np.int64)
        rng = np.random.default_rng(seed)
        # Optimisation points: surface samples, then the endpoints of a random edge subset.
        sf, bary = _surface_samples(c, self.faces, cfg.samples, rng)
        self.M = len(sf)
        sub = edges[rng.choice(len(edges), size=min(cfg.edge_subset, len(edges)), replace=False)] if len(
            edges) else np.zeros((0, 2), np.int64)
        n_mesh = len(sub)  # the edge term's scale is the mesh edges' mean length, without the contacts
        if len(contact):  # drawn after the mesh's edges: a mesh without contacts keeps its samples
            sub = np.concatenate([sub, contact[rng.choice(len(contact), size=min(cfg.contact_subset, len(contact)),
                                                          replace=False)]])
        verts, inv = np.unique(sub.reshape(-1), return_inverse=True)
        self.e_local = torch.as_tensor(inv.reshape(-1, 2) + self.M)
        Wp = np.concatenate([np.einsum("mb,mbk->mk", bary, W[sf]), W[verts]])  # (P, K)
        xp = np.concatenate([np.einsum("mb,tmbc->tmc", bary, x0[:, sf]), x0[:, verts]], axis=1)  # (T, P, 3)
        self.Wp = torch.as_tensor(Wp, dtype=torch.float32)
        # Sparse copies where they are faster: each vertex blends at most cfg.blend nodes (_sparse_weights).
        self.W_apply, self.Wp_apply = _sparse_weights(self.W), _sparse_weights(self.Wp)
        self.xp0 = torch.as_tensor(xp, dtype=torch.float32)
        l0 = np.linalg.norm(c[sub[:, 0]] - c[sub[:, 1]], axis=-1)
        self.l0 = torch.as_tensor(l0, dtype=torch.float32)
        self.l_mean = float(l0[:n_mesh].mean()) if n_mesh else 1.0
        spacing = np.linalg.norm(c[self.node_idx][:, None] - c[self.node_idx][self.nbr], axis=-1)
        self.node_spacing = float(spacing.mean()) if spacing.size else 1.0
        self.anchor = None  # (A, P, 3) anchor positions of the optimisation points, (A,) weights
        if anchor is not None:
            xa = (np.asarray(anchor[0], dtype=np.float64) - self.centre) / self.scale  # (A, N, 3)
            ap = np.concatenate([np.einsum("mb,tmbc->tmc", bary, xa[:, sf]), xa[:, verts]], axis=1)
            self.anchor = (torch.as_tensor(ap, dtype=torch.float32),
                           torch.as_tensor(np.asarray(anchor[1], dtype=np.float64), dtype=torch.float32))
        self.x0 = torch.as_tensor(x0, dtype=torch.float32)
        self.g0 = self.x0[:, torch.as_tensor(self.node_idx)]  # (T, K, 3) node positions of the start
        # (T, K) node depths the depth term holds to: the start's, or those of ``depth_ref`` (an earlier start)
        self.z_ref = self.g0[..., 2] if depth_ref is None else torch.as_tensor(
            (np.asarray(depth_ref, dtype=np.float64)[:, self.node_idx, 2] - self.centre[2]) / self.scale,
            dtype=torch.float32)
        self.c0 = self.x0.mean(dim=1)  # (T, 3) centroid of each start frame
        # When these frames are part of a clip (the rest of it: ``context``), the view of the whole clip as it
        # starts, held fixed but for a zoom (``lr_zoom``). Refitted over the whole clip at each refit instead (no zoom),
        # the tracking (worker/track.py) took 1.3 × as long for about the same figures (data/engine16, `fast`, both
        # without the zoom: EucD 0.154 against 0.157, IoU 0.916 against 0.925).
        self.fixed = None if context is None else _view_of(np.concatenate(
            [x0, (np.asarray(context, dtype=np.float64) - self.centre) / self.scale]), self.S)[0]
        self.refit(x0)

    def refit(self, x: np.ndarray, zoom: float = 1.0) -> np.ndarray:
        """The video's camera and framing for the sequence ``x`` (T, N, 3), as DESIGN.md §3 makes them
        (:func:`_view_of`), or the fixed view of the clip they are part of, its framing zoomed by ``zoom``.
        Returns the camera pixels (T, N, 2) of ``x``, before the framing.
        """
        if self.fixed is None:
            v, pixels = _view_of(x, self.S)
        else:
            pixels = _camera_pixels(self.fixed, x)
            a, b = _zoomed(self.fixed.a, self.fixed.b, zoom, self.S)
            v = replace(self.fixed, a=a, b=b)
        self.R, self.pos, self.f, self.cxy, self.near, self.a, self.b = v.R, v.pos, v.f, v.cxy, v.near, v.a, v.b
        return pixels

    def camera_pixels(self, x: torch.Tensor) -> torch.Tensor:
        """World (normalised) points (..., 3) -> the camera's pixel coordinates (..., 2), before the framing."""
        R = torch.as_tensor(self.R, dtype=x.dtype)
        pc = (x - torch.as_tensor(self.pos, dtype=x.dtype)) @ R.T
        d = (-pc[..., 2]).clamp_min(self.near)
        return torch.stack([self.cxy[0] + self.f * pc[..., 0] / d, self.cxy[1] - self.f * pc[..., 1] / d], -1)

    def project(self, x: torch.Tensor, a: Any = None, b: Any = None) -> torch.Tensor:
        """World (normalised) points (..., 3) -> framed pixel coordinates (..., 2), framed by the last refit or
        by the given similarity ``a`` (scale), ``b`` (2,) (tensors, to carry its gradient)."""
        a = self.a if a is None else a
        b = torch.as_tensor(self.b, dtype=x.dtype) if b is None else b
        return a * self.camera_pixels(x) + b

    @staticmethod
    def extremes(pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(frame, vertex) of the leftmost, rightmost, top and bottom of the camera ``pixels`` (T, N, 2) that
        :meth:`refit` returns: the points whose union box frames the video."""
        uv = pixels.reshape(-1, 2)
        flat = np.array([uv[:, 0].argmin(), uv[:, 0].argmax(), uv[:, 1].argmin(), uv[:, 1].argmax()])
        return flat // pixels.shape[1], flat % pixels.shape[1]

    def framing(self, ext: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The framing similarity (a, b) from the camera pixels ``ext`` (4, 2) of the extreme points, as
        :meth:`refit` computes it, as a differentiable function of them."""
        lo = torch.stack([ext[0, 0], ext[2, 1]])
        hi = torch.stack([ext[1, 0], ext[3, 1]])
        side = ((hi - lo).max() * FRAME_MARGIN).clamp_min(1e-9)
        a = self.S / side
        return a, -a * (0.5 * (lo + hi) - 0.5 * side)

    def render(self, x: np.ndarray) -> np.ndarray:
        """Binary silhouettes (T, S, S) of (normalised) vertices ``x`` (T, N, 3) in framed pixels."""
        out = np.empty((x.shape[0], self.S, self.S), dtype=np.float32)
        a, b = self.a, self.b
        rasterise_sequence(out, np.ascontiguousarray(x, dtype=np.float64), self.faces,
                         np.ascontiguousarray(self.R, dtype=np.float64), self.pos.astype(np.float64),
                         a * self.f, a * self.f, a * self.cxy[0] + b[0], a * self.cxy[1] + b[1], self.near)
        return out > 0.5


class _Params(torch.nn.Module):
    def __init__(self, T: int, K: int) -> None:
        super().__init__()
        self.rot = torch.nn.Parameter(torch.zeros(T, K, 3))  # node rotations (axis-angle)
        self.trans = torch.nn.Parameter(torch.zeros(T, K, 3))  # node translations
        # Rigid motion of the whole subject: one rotation for the clip, then per frame a roll about the
        # camera axis and a shift across it (silhouettes do not see depth, so there is no per-frame z shift).
        self.g_rot = torch.nn.Parameter(torch.zeros(3))
        self.g_roll = torch.nn.Parameter(torch.zeros(T))
        self.g_shift = torch.nn.Parameter(torch.zeros(T, 2))
        self.g_zoom = torch.nn.Parameter(torch.zeros(()))  # log scale of a fixed framing (``lr_zoom``)


def _node_transforms(pb: _Problem, p: _Params) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """-> node rotations (T, K, 3, 3), offsets c (T, K, 3) with v' = Σ w (R v + c), global R (T, 3, 3), nodes'."""
    Rn = _rodrigues(p.rot)
    cn = pb.g0 + p.trans - (Rn * pb.g0[:, :, None, :]).sum(-1)
    T = p.g_roll.shape[0]
    roll = torch.stack([torch.zeros(T), torch.zeros(T), p.g_roll], dim=-1)
    Rg = _rodrigues(roll) @ _rodrigues(p.g_rot)[None]  # (T, 3, 3)
    nodes = _global(pb.g0 + p.trans, pb, Rg, p)
    return Rn, cn, Rg, nodes


def _global(x: torch.Tensor, pb: _Problem, Rg: torch.Tensor, p: _Params) -> torch.Tensor:
    ctr = pb.c0[:, None]
    shift = torch.cat([p.g_shift, torch.zeros_like(p.g_shift[:, :1])], dim=-1)  # (T, 3)
    return torch.bmm(x - ctr, Rg.transpose(1, 2)) + ctr + shift[:, None]


#: From this many nodes on, the blend weights are applied as sparse matrices (session 27, the capsule of
#: bench/bench_refine.py): ``POLISH`` (128 nodes) took 9.5-9.8 s with them against 11.3 s dense; ``fast`` (16 and
#: 64 nodes) 6.2 s dense against 6.9 s with them from 32 nodes on (building the outline's matrix costs more than
#: the product saves).
SPARSE_FROM_NODES = 96


@dataclass(frozen=True)
class _FrameWeights:
    """Blend weights of points of their own in every frame (the outline's): a sparse (T·C, T·K) matrix, row
    t·C + c for point c of frame t, column t·K + k for node k in that frame."""

    m: torch.Tensor
    points: int  # C


def _sparse_weights(W: torch.Tensor) -> torch.Tensor:
    """Dense (P, K) weights, or a sparse copy of them where :data:`SPARSE_FROM_NODES` says it is faster."""
    return W.to_sparse().coalesce() if W.shape[1] >= SPARSE_FROM_NODES else W


def _apply(W: Any, x0: torch.Tensor, Rn: torch.Tensor, cn: torch.Tensor) -> torch.Tensor:
    """Embedded deformation of points ``x0`` (T, P, 3) with weights ``W``: (P, K) dense or sparse, the same
    points in every frame; (T, P, K) dense or :class:`_FrameWeights`, points of their own per frame -> (T, P, 3)."""
    T, K = Rn.shape[:2]
    # One product of the weights with each node's [R | c] (T, K, 12), then R x per point: 25 % less time forward
    # and backward than a product per part and an elementwise multiply-and-sum (session 27).
    A = torch.cat([Rn.reshape(T, K, 9), cn], dim=-1)
    if isinstance(W, _FrameWeights):
        B = torch.sparse.mm(W.m, A.reshape(T * K, 12)).reshape(T, W.points, 12)
    elif W.is_sparse:
        B = torch.sparse.mm(W, A.permute(1, 0, 2).reshape(K, T * 12)).reshape(-1, T, 12).permute(1, 0, 2)
    else:
        B = torch.matmul(W, A)  # (T, P, 12)
    return torch.einsum("tpij,tpj->tpi", B[..., :9].reshape(T, -1, 3, 3), x0) + B[..., 9:]


def _points_at(pb: _Problem, p: _Params, t: torch.Tensor, n: torch.Tensor, Rn: torch.Tensor, cn: torch.Tensor,
               Rg: torch.Tensor) -> torch.Tensor:
    """Vertices ``n`` (P,) deformed at frames ``t`` (P,) -> (P, 3): :func:`_apply` and :func:`_global` for a
    few (frame, vertex) pairs without deforming every frame."""
    W = pb.W[n]  # (P, K)
    M = torch.einsum("pk,pkab->pab", W, Rn[t])
    C = torch.einsum("pk,pka->pa", W, cn[t])
    x = (M * pb.x0[t, n][:, None, :]).sum(-1) + C
    ctr = pb.c0[t]
    shift = torch.cat([p.g_shift[t], torch.zeros_like(p.g_shift[t, :1])], dim=-1)
    return torch.einsum("pab,pb->pa", Rg[t], x - ctr) + ctr + shift


def _all_vertices(pb: _Problem, p: _Params) -> torch.Tensor:
    """Every vertex (T, N, 3), normalised units (call under no_grad)."""
    Rn, cn, Rg, _ = _node_transforms(pb, p)
    return _global(_apply(pb.W_apply, pb.x0, Rn, cn), pb, Rg, p)


def _coverage_targets(pb: _Problem, q: np.ndarray, covered: np.ndarray) -> tuple | None:
    """For every mask pixel not covered: (frame, nearest sample of that frame, pixel centre).

    One k-d tree for all frames: frame t's points are lifted to the plane z = t·(2S), farther apart than
    any two points in one frame, so the nearest neighbour is always in the pixel's own frame.
    """
    miss = pb.fg & ~covered
    if not miss.any():
        return None
    t, i, j = np.nonzero(miss)
    lift = 2.0 * pb.S
    T, M = q.shape[:2]
    pts = np.concatenate([q.reshape(-1, 2), np.repeat(np.arange(T) * lift, M)[:, None]], axis=1)
    pix = np.stack([j + 0.5, i + 0.5], axis=1)
    _, k = cKDTree(pts).query(np.concatenate([pix, (t * lift)[:, None]], axis=1))
    return torch.as_tensor(t), torch.as_tensor(k % M), torch.as_tensor(pix, dtype=torch.float32)


def _edge_faces(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The edges of :func:`mesh_edges` (E, 2) and two faces of each (E, 2), -1 where an edge has one face only."""
    he, fid = _half_edges(faces)
    uniq, inv = np.unique(he, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    order = np.argsort(inv, kind="stable")
    e_sorted, f_sorted = inv[order], fid[order]
    head = np.flatnonzero(np.r_[True, e_sorted[1:] != e_sorted[:-1]])  # each edge's first half-edge
    first = np.full(len(uniq), -1, np.int64)
    second = np.full(len(uniq), -1, np.int64)
    first[e_sorted[head]] = f_sorted[head]
    nxt = head + 1
    two = nxt[nxt < len(e_sorted)]
    two = two[e_sorted[two] == e_sorted[two - 1]]  # edges with a second face (a third one is ignored)
    second[e_sorted[two]] = f_sorted[two]
    return uniq, np.stack([first, second], axis=1)


def _outline_points(pb: Any, x: np.ndarray, uv: np.ndarray, covered: np.ndarray, step: float) -> tuple | None:
    """Points on the outer outline of each frame of ``x`` (T, N, 3, normalised) as ``pb`` sees it, ``uv``
    (T, N, 2) its framed pixels and ``covered`` (T, S, S) its render -> (blend weights (T, C, K), or
    :class:`_FrameWeights` where the problem's weights are sparse; positions on
    the start sequence (T, C, 3), outward normals (T, C, 2), lengths ds (T, C)), padded per frame with ds = 0, or
    None. A point lies at ``(1 - s) x_i + s x_j`` on a contour edge (one face towards the camera and one away,
    or a border edge), every ``step`` framed pixels, and is kept where exactly one side of the edge (0.75 px
    off) is outside the render: the outer outline, not an inner fold."""
    edges, ef = pb.edge_faces
    T, S = x.shape[0], pb.S
    f = pb.faces
    # float32 and the cross product written out: faster than np.cross in float64 here (the extraction runs at
    # every coverage render)
    x32 = x.astype(np.float32)
    v0 = x32[:, f[:, 0]]
    a1, a2 = x32[:, f[:, 1]] - v0, x32[:, f[:, 2]] - v0
    w = v0 - pb.pos.astype(np.float32)  # the face's sign: (a1 x a2) . (v0 - camera)
    facing = ((a1[..., 1] * a2[..., 2] - a1[..., 2] * a2[..., 1]) * w[..., 0]
              + (a1[..., 2] * a2[..., 0] - a1[..., 0] * a2[..., 2]) * w[..., 1]
              + (a1[..., 0] * a2[..., 1] - a1[..., 1] * a2[..., 0]) * w[..., 2]) < 0  # (T, F)
    fa = facing[:, ef[:, 0]]
    fb = np.where(ef[:, 1] >= 0, facing[:, np.maximum(ef[:, 1], 0)], ~fa)
    contour = fa != fb  # (T, E)
    t_e, k_e = np.nonzero(contour)
    e = edges[k_e]
    pa, pb_ = uv[t_e, e[:, 0]], uv[t_e, e[:, 1]]
    d = pb_ - pa
    L = np.linalg.norm(d, axis=1)
    ok = L > 1e-6
    t_e, e, pa, d, L = t_e[ok], e[ok], pa[ok], d[ok], L[ok]
    if not len(t_e):
        return None
    n = np.maximum(np.ceil(L / step), 1).astype(np.int64)
    rep = np.repeat(np.arange(len(e)), n)
    k = np.arange(len(rep)) - np.repeat(np.cumsum(n) - n, n)
    sv = (k + 0.5) / n[rep]
    pt = pa[rep] + sv[:, None] * d[rep]
    nrm = np.stack([d[rep, 1], -d[rep, 0]], axis=1) / L[rep, None]
    tr = t_e[rep]

    def bg(q: np.ndarray) -> np.ndarray:
        j = np.floor(q[:, 0]).astype(np.int64)
        i = np.floor(q[:, 1]).astype(np.int64)
        inside = (i >= 0) & (i < S) & (j >= 0) & (j < S)
        out = np.ones(len(q), bool)
        out[inside] = ~covered[tr[inside], i[inside], j[inside]]
        return out

    plus, minus = bg(pt + 0.75 * nrm), bg(pt - 0.75 * nrm)
    keep = plus != minus
    nrm = np.where(minus[:, None], -nrm, nrm)[keep]
    t_all = tr[keep]
    if not len(t_all):
        return None
    vi, vj, sv, ds = e[rep, 0][keep], e[rep, 1][keep], sv[keep], (L[rep] / n[rep])[keep]
    order = np.argsort(t_all, kind="stable")
    t_all, vi, vj, sv, ds, nrm = t_all[order], vi[order], vj[order], sv[order], ds[order], nrm[order]
    counts = np.bincount(t_all, minlength=T)
    C = int(counts.max())
    slot = np.arange(len(t_all)) - np.repeat(np.cumsum(counts) - counts, counts)

    def pad(v: np.ndarray) -> torch.Tensor:
        out = np.zeros((T, C) + v.shape[1:], dtype=v.dtype)
        out[t_all, slot] = v
        return torch.as_tensor(out)

    oi, oj, s = pad(vi), pad(vj), pad(sv).float()[..., None]
    K = pb.W.shape[1]
    if pb.W_apply.is_sparse:  # as the problem's own weights: row t·C + slot, column t·K + node, the two vertices'
        t_rows = torch.as_tensor(t_all)
        rows = torch.as_tensor(t_all * C + slot)
        cols, vals = [], []
        for v, share in ((vi, 1 - sv), (vj, sv)):
            nz = pb.W[torch.as_tensor(v)]  # (n, K)
            r, k = torch.nonzero(nz, as_tuple=True)
            cols.append(torch.stack([rows[r], t_rows[r] * K + k]))
            vals.append(nz[r, k] * torch.as_tensor(share, dtype=torch.float32)[r])
        m = torch.sparse_coo_tensor(torch.cat(cols, 1), torch.cat(vals), (T * C, T * K), check_invariants=True)
        W: Any = _FrameWeights(m.coalesce(), C)
    else:
        W = (1 - s) * pb.W[oi] + s * pb.W[oj]  # (T, C, K) blend weights of the points
    tix = torch.arange(T)[:, None]
    x0 = (1 - s) * pb.x0[tix, oi] + s * pb.x0[tix, oj]  # (T, C, 3) on the start sequence
    return W, x0, pad(nrm).float(), pad(ds).float()


def refine_sequence(
    cond: np.ndarray,
    faces: np.ndarray,
    init: np.ndarray,
    masks: np.ndarray,
    mode: str | RefineSettings = "fast",
    *,
    seed: int = 0,
    progress: Any = None,
    anchor: tuple[np.ndarray, np.ndarray] | None = None,
    depth_ref: np.ndarray | None = None,
    context: np.ndarray | None = None,
) -> RefineResult:
    """Refine ``init`` (T, N, 3), an animation of ``cond`` (N, 3) with ``faces`` (F, 3), so its silhouettes
    seen by the camera of DESIGN.md §3 match ``masks`` (T, S, S), the video's framed silhouettes.

    ``mode`` is ``"fast"``, ``"full"`` or explicit :class:`RefineSettings`. Its ``coarse`` passes run first
    (fewer nodes, each pass from the previous one's result, the rigid stage in the first only), then the
    mode's own node count. Deterministic for a given ``seed`` (surface samples) and thread count.
    ``progress(fraction)`` is called now and then, rising across the passes.
    ``anchor``: ``(frames (A, N, 3), weights (A,))``: the first A frames are pulled towards ``frames`` with
    ``w_anchor`` times each frame's weight (every point of the surface, as the silhouette terms see it).
    ``depth_ref`` (T, N, 3): the sequence whose node depths the depth term holds every pass to (default: ``init``
    with ``depth_to_start``, else each pass's own start).
    ``context`` (T', N, 3): the other frames of the clip these frames are part of. The camera and the framing are
    then those of the whole clip as it starts (``init`` and ``context``), held fixed but for a zoom of the framing
    about the frame's centre (``lr_zoom``; ``frame_grad`` is off).
    """
    cfg = MODES[mode] if isinstance(mode, str) else mode
    if context is not None:
        cfg = replace(cfg, frame_grad=False)
    t_start = time.perf_counter()
    cond = np.asarray(cond, dtype=np.float64)
    init = np.asarray(init, dtype=np.float64)
    masks = np.asarray(masks, dtype=np.float32)
    if init.ndim != 3 or init.shape[1:] != cond.shape or masks.ndim != 3 or masks.shape[0] != init.shape[0]:
        raise ValueError(f"shapes: cond {cond.shape}, init {init.shape}, masks {masks.shape}")
    if anchor is not None and (anchor[0].shape[1:] != cond.shape or anchor[0].shape[0] > init.shape[0]
                               or np.shape(anchor[1]) != anchor[0].shape[:1]):
        raise ValueError(f"anchor: frames {anchor[0].shape}, weights {np.shape(anchor[1])}, init {init.shape}")
    if depth_ref is not None and np.shape(depth_ref) != init.shape:
        raise ValueError(f"depth_ref {np.shape(depth_ref)} is not the shape of init {init.shape}")
    levels = [replace(cfg, nodes=k, iters=n, coarse=(), iters_global=cfg.iters_global if i == 0 else 0)
              for i, (k, n) in enumerate(cfg.coarse)]
    levels.append(replace(cfg, coarse=(), iters_global=0 if levels else cfg.iters_global))
    work = [lv.iters_global + lv.iters for lv in levels]
    targets = _Masks.of(masks)
    if depth_ref is None and cfg.depth_to_start:  # every pass's depth held to this start, not to its own
        depth_ref = init
    done, iters, first, res = 0, 0, None, None
    for lv, n in zip(levels, work, strict=True):
        budget = None if cfg.max_seconds is None else max(cfg.max_seconds - (time.perf_counter() - t_start), 0.0)

        def part(f: float, done: int = done, n: int = n) -> None:
            if progress is not None:
                progress((done + f * n) / sum(work))

        res = _refine_level(cond, faces, init if res is None else res.frames, targets,
                            replace(lv, max_seconds=budget), seed, part, start_iou=first is None, anchor=anchor,
                            depth_ref=depth_ref, context=context)
        first = res.iou_start if first is None else first
        done += n
        iters += res.iterations
    assert res is not None
    return RefineResult(frames=res.frames, iou_start=first, iou_end=res.iou_end, iterations=iters,
                        seconds=time.perf_counter() - t_start, losses=res.losses)


def _refine_level(cond: np.ndarray, faces: np.ndarray, init: np.ndarray, masks: _Masks, cfg: RefineSettings,
                  seed: int, progress: Any, start_iou: bool = True,
                  anchor: tuple[np.ndarray, np.ndarray] | None = None,
                  depth_ref: np.ndarray | None = None, context: np.ndarray | None = None) -> RefineResult:
    """One embedded-deformation pass of :func:`refine_sequence` with ``cfg.nodes`` control nodes
    (``start_iou=False``: the start's IoU is not rendered, ``iou_start`` is empty)."""
    t_start = time.perf_counter()
    pb = _Problem(cond, faces, init, masks, cfg, seed, anchor, depth_ref, context)
    p = _Params(pb.T, len(pb.node_idx))
    iou_start = _iou(pb.render(pb.x0.numpy()), pb.fg) if start_iou else np.zeros(0)
    nbr = torch.as_tensor(pb.nbr)
    e0, e1 = pb.e_local[:, 0], pb.e_local[:, 1]
    fgc = torch.as_tensor(pb.fg_count, dtype=torch.float32)
    ns2 = pb.node_spacing ** 2
    total = cfg.iters_global + cfg.iters
    opt = torch.optim.Adam([
        {"params": [p.g_rot], "lr": cfg.lr_global_rot},
        {"params": [p.g_roll], "lr": cfg.lr_global_roll},
        {"params": [p.g_shift], "lr": cfg.lr_global_trans},
        {"params": [p.rot], "lr": 0.0},
        {"params": [p.trans], "lr": 0.0},
        {"params": [p.g_zoom], "lr": 0.0 if pb.fixed is None else cfg.lr_zoom},
    ])
    losses: dict[str, float] = {}
    tgt = None
    outline = None
    fixed_b = None if pb.fixed is None else torch.as_tensor(pb.fixed.b, dtype=torch.float32)
    it = 0
    # The best fit seen at a refit. Between refits the framing follows the four extreme points of the last one,
    # and when other points become the extremes the next refit can frame the subject otherwise: on the dev
    # flamingo a level rose to IoU 0.78 and ended at 0.38 (session 27). The level returns the best refit state.
    best: tuple[float, dict[str, torch.Tensor] | None] = (-1.0, None)
    best_now, best_losses = False, losses
    for it in range(total):
        if it == cfg.iters_global:  # second stage: the nodes move too
            opt.param_groups[3]["lr"] = cfg.lr_rot
            opt.param_groups[4]["lr"] = cfg.lr_trans
        covered = None
        if it % cfg.cover_every == 0:  # refit camera and framing; which mask pixels the mesh misses
            with torch.no_grad():
                x_all = _all_vertices(pb, p).double().numpy()
                uv = pb.refit(x_all, float(p.g_zoom.detach().exp()))
                if cfg.frame_grad:
                    et, en = pb.extremes(uv)
                    et, en = torch.as_tensor(et), torch.as_tensor(en)
                covered = pb.render(x_all)
                iou_now = float(_iou(covered, pb.fg).mean()) if cfg.keep_best else -1.0
                best_now = iou_now > best[0]
                if best_now:
                    best = (iou_now, {k: v.detach().clone() for k, v in p.state_dict().items()})
        Rn, cn, Rg, nodes = _node_transforms(pb, p)
        xp = _global(_apply(pb.Wp_apply, pb.xp0, Rn, cn), pb, Rg, p)  # (T, P, 3)
        fa = fb = None
        if fixed_b is not None:  # the fixed framing, zoomed
            fa, fb = _zoomed(pb.fixed.a, fixed_b, p.g_zoom.exp(), pb.S)
        if cfg.frame_grad:
            xe = _points_at(pb, p, et, en, Rn, cn, Rg)  # (4, 3)
            fa, fb = pb.framing(pb.camera_pixels(xe))
        q = pb.project(xp[:, :pb.M], fa, fb)  # (T, M, 2) framed pixels of the surface samples
        grid = (q / pb.S * 2.0 - 1.0)[:, None]  # (T, 1, M, 2) for grid_sample (align_corners=False)
        d_out = torch.nn.functional.grid_sample(pb.dt, grid, mode="bilinear", padding_mode="border",
                                                align_corners=False)[:, 0, 0]  # (T, M)
        l_out = (d_out ** 2).mean()
        if covered is not None:  # nearest samples of the missed pixels, kept until the next refit
            tgt = _coverage_targets(pb, q.detach().numpy(), covered)
            if cfg.w_boundary:
                outline = _outline_points(pb, x_all, uv * pb.a + pb.b, covered, cfg.boundary_step_px)
        if cfg.w_boundary and outline is not None:
            Wc, x0c, on, od = outline
            qc = pb.project(_global(_apply(Wc, x0c, Rn, cn), pb, Rg, p), fa, fb)  # (T, C, 2)
            mc = torch.nn.functional.grid_sample(pb.soft, (qc.detach() / pb.S * 2.0 - 1.0)[:, None], mode="bilinear",
                                                 padding_mode="zeros", align_corners=False)[:, 0, 0]
            # gradient per point: ds (0.5 - mask) along its outward normal (the loss value itself is a surrogate)
            l_bnd = (od * (0.5 - mc) * (on * qc).sum(-1) / fgc[:, None]).sum() / pb.T
        else:
            l_bnd = q.new_zeros(())
        if tgt is None:
            l_cov = q.new_zeros(())
        else:
            tt, jj, pix = tgt
            dist = ((q[tt, jj] - pix).norm(dim=-1) - cfg.cover_tol_px).clamp_min(0.0)
            l_cov = (dist ** 2 / fgc[tt]).sum() / pb.T
        # Rigidity: edge lengths against the condition mesh, ARAP between neighbouring nodes.
        le = (xp[:, e0] - xp[:, e1]).norm(dim=-1)  # (T, E')
        l_edge = (((le - pb.l0) / pb.l_mean) ** 2).mean() if le.numel() else q.new_zeros(())
        if nbr.shape[1]:
            gj, gk = pb.g0[:, :, None], pb.g0[:, nbr]  # (T, K, 1, 3), (T, K, k, 3)
            pred = (Rn[:, :, None] * (gk - gj)[..., None, :]).sum(-1) + gj + p.trans[:, :, None]
            l_arap = ((pred - gk - p.trans[:, nbr]) ** 2).sum(-1).mean() / ns2
        else:
            l_arap = q.new_zeros(())
        # Temporal smoothness and depth.
        acc = nodes[2:] - 2 * nodes[1:-1] + nodes[:-2]  # (T - 2, K, 3)
        l_acc = (acc ** 2).sum(-1).mean() / ns2 if acc.numel() else q.new_zeros(())
        if cfg.w_acc_points and pb.T > 2:  # off in `full`: no second differences of every point there
            accp = xp[2:] - 2 * xp[1:-1] + xp[:-2]  # (T - 2, P, 3)
            l_accp = (accp ** 2).sum(-1).mean() / ns2
        else:
            l_accp = q.new_zeros(())
        l_depth = ((nodes[..., 2] - pb.z_ref) ** 2).mean() / ns2
        if pb.anchor is None:
            l_anchor = q.new_zeros(())
        else:
            ap, aw = pb.anchor
            l_anchor = (aw[:, None] * ((xp[:len(aw)] - ap) ** 2).sum(-1)).mean() / ns2
        loss = (cfg.w_out * l_out + cfg.w_cov * l_cov + cfg.w_edge * l_edge + cfg.w_arap * l_arap
                + cfg.w_acc * l_acc + cfg.w_acc_points * l_accp + cfg.w_depth * l_depth + cfg.w_anchor * l_anchor
                + cfg.w_boundary * l_bnd)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses = {k: float(v.detach()) for k, v in (("total", loss), ("outside", l_out), ("coverage", l_cov),
                  ("edge", l_edge), ("arap", l_arap), ("acc", l_acc), ("acc_points", l_accp), ("depth", l_depth),
                  ("anchor", l_anchor), ("boundary", l_bnd))}
        if covered is not None and best_now:  # this iteration's terms are those of the best state
            best_losses = losses
        if progress is not None and it % 10 == 0:
            progress(it / total)
        if cfg.max_seconds is not None and time.perf_counter() - t_start > cfg.max_seconds:
            break
    with torch.no_grad():
        xn = _all_vertices(pb, p).double().numpy()
    pb.refit(xn, float(p.g_zoom.detach().exp()))
    iou_end = _iou(pb.render(xn), pb.fg)
    if best[1] is not None and best[0] > iou_end.mean():
        p.load_state_dict(best[1])
        losses = best_losses
        with torch.no_grad():
            xn = _all_vertices(pb, p).double().numpy()
        pb.refit(xn, float(p.g_zoom.detach().exp()))
        iou_end = _iou(pb.render(xn), pb.fg)
    frames = xn * pb.scale + pb.centre
    return RefineResult(frames=frames, iou_start=iou_start, iou_end=iou_end, iterations=it + 1 if total else 0,
                        seconds=time.perf_counter() - t_start, losses=losses)


def settings(mode: str, **overrides: Any) -> RefineSettings:
    """The settings of ``mode`` with some fields replaced (for experiments and benchmarks)."""
    return replace(MODES[mode], **overrides)


# ------------------------------------------------------------------------------------ the job's step
#: ``full``'s second refinement on a video: ``full``'s last level (128 nodes, 2,000 samples, 120 iterations) with the
#: framing gradient of ``fast``, started from a ``fast`` result (no coarse passes, no rigid stage).
POLISH = replace(MODES["full"], coarse=(), iters_global=0, frame_grad=True)
#: ``full``'s last step on a video (session 28, :func:`full_runs`): its best result, smoothed over time by a Gaussian
#: of this many frames, then polished by :data:`POLISH` with a temporal term on the surface points (``fast``'s is 3).
#: Against the plain polish, dev videos at seeds 0-2 from both starts: EucD lower in all six, mean 0.260 against
#: 0.263; acceleration over the truth's (seed 0) 3.62 against 4.26 from the model; IoU 0.906 / 0.903 / 0.910
#: against 0.911 / 0.910 / 0.911 from the model, 0.904 / 0.904 / 0.905 against 0.902 / 0.905 / 0.907 from the
#: static mesh (docs/refine.md).
FINAL_SMOOTH_FRAMES = 1.0
FINAL_POLISH = replace(POLISH, w_acc_points=10.0)


def full_runs(chosen: str, auto: bool, chained: bool = False) -> list[tuple[str, int]]:
    """The (start, seed offset) pairs ``full`` refines from on a video (no part search). Each is refined by
    ``fast`` and then by :data:`POLISH` from that result; the job keeps the highest mean IoU of all of them.

    ``auto`` on a single window (not ``chained``), or ``track`` chosen: one start, the static mesh, whose ``fast``
    is tracked out from the key frame (worker/track.py). Session 32, dev videos, ``rdmesh eval --refine full
    --track`` at seed 0: EucD 0.159 (0.696 × static) against 0.249 from the model and 0.227 from the static mesh
    (the two starts of the plan below), IoU 0.934 against 0.902 / 0.904, edge distortion 0.061 against 0.094 /
    0.064, every clip below static and each clip's IoU above ``fast``'s from the model (the start ``auto`` chose
    there), 52 s per clip against 70 / 68 s. On 8 engine clips (GT-rendered masks, ``bench/refine_sweep.py``) about
    the same as the plan below: EucD 0.164 against 0.160, IoU 0.947 against 0.954, edge 0.030 against 0.050.
    Chained windows keep the plan below: tracking from their start is not measured on videos yet.

    Otherwise the first pair is the ``fast`` job's own refinement, so ``full`` never ends below ``fast``; the second
    is the other start (``auto``) or the same start with the next seed (a start the user chose). Why (session 26,
    docs/refine.md): from a far pose the minimum a refinement ends in changes with the start, the samples and
    the settings (dev flamingo from the model: 0.64-0.78 over three seeds of ``fast``), and ``full``'s settings
    alone, which fit masks rendered from the truth best, ended below ``fast`` on the dev videos (0.835 against
    0.859).

    The best of the four is then smoothed over time and polished once more (:data:`FINAL_POLISH`, the next unused
    sample seed), and kept if its mean IoU is higher. Session 28, dev videos, ``rdmesh eval --refine full``: mean
    IoU at seeds 0 / 1 / 2 0.904 / 0.898 / 0.904 -> 0.906 / 0.903 / 0.910 from the model's start and 0.901 /
    0.895 / 0.896 -> 0.904 / 0.904 / 0.905 from the static mesh; ``bench_refine.py``'s ``full`` 31.1 -> about
    42 s, inside issue 9's 60 s (docs/refine.md, session 28).
    """
    if chosen == "track" or (auto and not chained):  # the tracking is its own search over starts
        return [("track", 0)]
    other = "static" if chosen == "model" else "model"
    return [(chosen, 0), (other, 0) if auto else (chosen, 1)]


@dataclass
class JobRefinement:
    """What the pipeline's ``refine`` stage decided: the sequence to use (None: keep the model's) and a report."""

    frames: np.ndarray | None = field(repr=False)
    report: dict[str, Any]


def refine_for_job(
    cond: np.ndarray,
    faces: np.ndarray,
    model_seq: np.ndarray,
    masks: np.ndarray,
    iou_fn: Any,
    mode: str | RefineSettings,
    start: str = "auto",
    *,
    rest: np.ndarray | None = None,
    seed: int = 0,
    restarts: int = 1,
    articulate: bool = False,
    progress: Any = None,
    anchor: tuple[np.ndarray, np.ndarray] | None = None,
) -> JobRefinement:
    """The pipeline's refinement step, in the model's frame.

    ``cond`` (N, 3) and ``faces`` are the mesh the model animated (the proxy when there is one),
    ``model_seq`` (T, N, 3) its output, ``masks`` (T, S, S) the framed video silhouettes and ``iou_fn(seq)``
    the job's own per-frame silhouette IoU (T,). ``start``: ``"model"``, ``"static"`` (the condition mesh
    at every frame), ``"track"`` (the static mesh, refined outwards in time from the frame it fits best:
    :func:`worker.track.track_sequence`; ``full`` then refines that one start) or ``"auto"`` (whichever of
    the model and the static mesh has the higher mean IoU). The refined sequence
    is kept only when its mean IoU is at least the model's; otherwise the model's output stays.
    ``rest`` (N, 3): the shape the rigidity terms keep and the edge distortion is measured against
    (default ``cond``). A chained window is conditioned on the previous window's pose but keeps the
    user's mesh as its rest shape, so the distortion of one window is not carried into the next.
    ``restarts``: the refinement is run from the same start with surface samples of seeds ``seed``,
    ``seed + 1``, ... and the result with the highest mean IoU is kept (a pose retargeting job uses 3:
    from a far pose, the local minimum it lands in depends on the samples, docs/windows.md).
    ``articulate`` (a single frame only; pose retargeting): before the restarts, a search over whole-part
    rotations (:mod:`worker.pose_search`), a ``fast`` refinement and a second search move the start out
    of the far pose's minimum (from both starts with ``start="auto"``, the better one kept); after them,
    the unsearched start is refined once (seed ``seed``, so the result can only match or beat a
    one-restart run without the search) and polish rounds (search, refine) follow while they gain. The
    restarts and the polish refine with :func:`after_search` of ``mode`` (no coarsest pass, softer
    rigidity), the unsearched start with ``mode`` itself. The best pose seen on the way is kept.
    ``anchor`` (video windows only): frames the first ones are pulled towards (:func:`refine_sequence`).
    """
    t0 = time.perf_counter()
    if anchor is not None and articulate:
        raise ValueError("anchor is for video windows; articulate for a single frame")
    iou_model = np.asarray(iou_fn(model_seq), dtype=np.float64)
    static = np.repeat(np.asarray(cond, dtype=np.float64)[None], model_seq.shape[0], axis=0)
    iou_static = np.asarray(iou_fn(static), dtype=np.float64)
    better = "static" if iou_static.mean() > iou_model.mean() else "model"
    chosen = better if start == "auto" else start
    # "track": the static mesh, refined outwards in time from the frame it fits (worker/track.py)
    starts_of = {"model": np.asarray(model_seq, dtype=np.float64), "static": static, "track": static}
    init = starts_of[chosen]
    rest = np.asarray(cond if rest is None else rest, dtype=np.float64)
    n = max(1, int(restarts))
    share, tail = 0.0, 0.0  # of the progress bar: the part search before the restarts, the polish after
    art_report: dict[str, Any] | None = None
    extra: list[tuple[np.ndarray, np.ndarray, dict[str, float]]] = []  # candidates besides the restarts
    iterations = 0
    if articulate:
        if init.shape[0] != 1:
            raise ValueError("articulate needs a single frame (a pose retargeting job)")
        from worker.pose_search import mesh_parts, search_pose

        parts = mesh_parts(rest, faces)  # of the rest shape: the same for every search of the job

        def one(p: np.ndarray) -> float:  # the job's IoU of one pose (N, 3)
            return float(np.asarray(iou_fn(p[None]), dtype=np.float64)[0])

        share, tail = 0.4, 0.15
        # From both starts when the choice is automatic: the search is greedy, so where it ends depends on
        # where it begins, and the two starts often fit about as badly (dev robot: 0.25 and 0.24).
        starts = {k: starts_of[k] for k in ("model", "static")} if start == "auto" else {chosen: init}
        runs = {}
        for i, (name, x) in enumerate(starts.items()):
            a, b = share * i / len(starts), share * (i + 1) / len(starts)
            runs[name] = _articulate(rest, faces, x, masks, parts, one, seed,
                                     None if progress is None else (lambda f, a=a, b=b: progress(a + (b - a) * f)))
        chosen = max(runs, key=lambda k: max(runs[k][2]["iou"].values()))
        unsearched = init  # refined once more below: a searched start can end lower than the plain one
        init, extra, art_report, _ = runs[chosen]
        art_report["start_iou"] = {k: max(r[2]["iou"].values()) for k, r in runs.items()}
        art_report["seconds"] = round(sum(r[2]["seconds"] for r in runs.values()), 3)
        iterations = sum(r[3] for r in runs.values())
    cfg = MODES[mode] if isinstance(mode, str) else mode
    searched = after_search(cfg) if articulate else cfg
    name = mode if isinstance(mode, str) else "custom"
    # each item: start name, start, seed, then the settings applied one after the other (every result a candidate)
    plan = [(chosen, init, seed + k, [(name, searched)]) for k in range(n)]
    if mode == "full" and not articulate:
        plan = [(st, starts_of[st], seed + k, [("fast", MODES["fast"]), ("polish", POLISH)])
                for st, k in full_runs(chosen, start == "auto", chained=anchor is not None)]
    final_polish = mode == "full" and not articulate
    stages = sum(len(item[3]) for item in plan)
    runs_n = stages + 1 if articulate or final_polish else stages  # the unsearched start's or the final polish

    def part_of(k: int) -> Any:
        return None if progress is None else (
            lambda f: progress(share + (1.0 - share - tail) * (k + f) / runs_n))

    res, iou_after, restart_iou, runs = None, None, [], []
    track_report: dict[str, Any] = {}

    def run_stage(name_j: str, start_k: str, x: np.ndarray, settings_j: RefineSettings,
                  seed_k: int, track: bool = False) -> tuple[RefineResult, np.ndarray]:
        """One refinement of the plan (``track``: tracked out from the key frame, worker/track.py), scored by the
        job's IoU and listed in ``runs``."""
        nonlocal iterations
        t_run = time.perf_counter()
        # depth held to the plan's start, not to the stage before (``RefineSettings.depth_to_start``)
        depth_ref = starts_of[start_k] if settings_j.depth_to_start else None
        if track:
            from worker.track import track_sequence

            r, tracked = track_sequence(rest, faces, x, masks, settings_j, seed=seed_k, progress=part_of(len(runs)),
                                        anchor=anchor, depth_ref=depth_ref)
            track_report.update(tracked)
        else:
            r = refine_sequence(rest, faces, x, masks, settings_j, seed=seed_k, progress=part_of(len(runs)),
                                anchor=anchor, depth_ref=depth_ref)
        iou_r = np.asarray(iou_fn(r.frames), dtype=np.float64)
        runs.append({"settings": name_j, "start": start_k, "seed": seed_k, "iou": round(float(iou_r.mean()), 4),
                     "seconds": round(time.perf_counter() - t_run, 3)})
        iterations += r.iterations
        return r, iou_r

    for start_k, x, seed_k, chain in plan:
        for j, (name_j, settings_j) in enumerate(chain):
            # "track": the plan's first stage from the static mesh is tracked (a searched pose is refined as it is)
            r, iou_r = run_stage(name_j, start_k, x, settings_j, seed_k,
                                 track=start_k == "track" and j == 0 and not articulate)
            x = r.frames
            if iou_after is None or iou_r.mean() > iou_after.mean():
                res, iou_after, chosen = r, iou_r, start_k
        restart_iou.append(runs[-1]["iou"])
    assert res is not None and iou_after is not None
    if final_polish:  # ``full`` on a video: the best result smoothed and polished once more, with new samples
        x = res.frames
        if len(x) > 1:
            x = ndimage.gaussian_filter1d(x, FINAL_SMOOTH_FRAMES, axis=0, mode="nearest")
        r, iou_r = run_stage("final", chosen, x, FINAL_POLISH, seed + len(plan))
        if iou_r.mean() > iou_after.mean():
            res, iou_after = r, iou_r
    if art_report is not None:  # the plain refinement of the unsearched start, as without the search
        r = refine_sequence(rest, faces, unsearched, masks, mode, seed=seed, progress=part_of(stages))
        iou_r = np.asarray(iou_fn(r.frames), dtype=np.float64)
        art_report["iou"]["unsearched"] = round(float(iou_r.mean()), 4)
        iterations += r.iterations
        extra.append((r.frames, iou_r, r.losses))
    frames_after, losses = res.frames, res.losses
    for fr, iou_e, loss_e in extra:  # a refinement may end below its start: the best pose seen is kept
        if iou_e.mean() > iou_after.mean():
            frames_after, iou_after, losses = fr, iou_e, loss_e
    if art_report is not None:  # polish: search from the best pose, refine after it; again while it gains
        art_report["after_search"] = {"nodes": searched.nodes, "coarse": [list(c) for c in searched.coarse],
                                      "w_edge": searched.w_edge, "w_arap": searched.w_arap}
        polish = []
        for k in range(POLISH_ROUNDS):
            before = float(iou_after.mean())
            if progress is not None:
                progress(1.0 - tail + tail * k / POLISH_ROUNDS)
            sr = search_pose(frames_after[0], faces, parts, masks[0], one)
            art_report["moves"] += [{**m, "stage": f"polish_{k + 1}"} for m in sr.moves]
            art_report["candidates"] += sr.candidates
            r = refine_sequence(rest, faces, sr.pose[None], masks, searched, seed=seed + n + k)
            iterations += r.iterations
            iou_r = np.asarray(iou_fn(r.frames), dtype=np.float64)
            # the searched pose's IoU is the search's own (the same function): no second render
            for fr, iou_e, loss_e in ((sr.pose[None], np.array([sr.iou]), losses), (r.frames, iou_r, r.losses)):
                if iou_e.mean() > iou_after.mean():
                    frames_after, iou_after, losses = fr, iou_e, loss_e
            polish.append(round(float(iou_after.mean()), 4))
            if iou_after.mean() < before + POLISH_MIN_GAIN:
                break
        art_report["iou"]["polish"] = polish
    used = bool(iou_after.mean() >= iou_model.mean())
    separation = _separation_of(rest, faces)
    report = {
        "mode": mode if isinstance(mode, str) else "custom",
        "start": chosen,
        "used": used,
        "iterations": iterations,
        "restarts": len(plan),
        "restart_iou": restart_iou,
        "runs": runs,
        "seconds": round(time.perf_counter() - t0, 3),
        "silhouette_iou_before": _per_frame(iou_model),
        "silhouette_iou_after": _per_frame(iou_after),
        "start_iou": {"model": float(iou_model.mean()), "static": float(iou_static.mean())},
        "edge_distortion": {"model": edge_distortion(np.asarray(model_seq, dtype=np.float64), rest, faces),
                            "refined": edge_distortion(frames_after, rest, faces)},
        "part_separation": {"model": separation(model_seq), "refined": separation(frames_after)},
        "losses": {k: round(v, 6) for k, v in losses.items()},
    }
    if art_report is not None:
        report["articulate"] = art_report
    if track_report:
        report["track"] = track_report
    return JobRefinement(frames=frames_after if used else None, report=report)


def _articulate(rest: np.ndarray, faces: np.ndarray, init: np.ndarray, masks: np.ndarray, parts: Any,
                one: Any, seed: int, progress: Any) -> tuple[np.ndarray, list, dict[str, Any], int]:
    """The part search of a single frame before its refinement (:mod:`worker.pose_search`): search, a
    ``fast`` refinement from the best pose so far, search again. ``parts``: :func:`~worker.pose_search.mesh_parts`
    of ``rest``; ``one(pose) -> float``: the job's IoU of one pose. -> (the start of the restarts (1, N, 3),
    the poses seen [(frames, per-frame IoU, losses)], ``report.refine.articulate``, iterations)."""
    from worker.pose_search import search_pose

    t0 = time.perf_counter()

    def stage(a: float, b: float) -> Any:
        return None if progress is None else (lambda f: progress(a + (b - a) * f))

    best, best_iou = init[0], one(init[0])
    seen: list[tuple[np.ndarray, np.ndarray, dict[str, float]]] = []
    steps: dict[str, float] = {"start": round(best_iou, 4)}
    moves: list[dict[str, Any]] = []
    candidates, iterations = 0, 0
    for name, a, b in (("search", 0.0, 0.3), ("fast", 0.3, 0.7), ("search_2", 0.7, 1.0)):
        if name == "fast":
            r = refine_sequence(rest, faces, best[None], masks, "fast", seed=seed, progress=stage(a, b))
            pose, iou, losses = r.frames[0], one(r.frames[0]), r.losses
            iterations += r.iterations
        else:
            sr = search_pose(best, faces, parts, masks[0], one, progress=stage(a, b))
            pose, iou, losses = sr.pose, sr.iou, {}
            moves += [{**m, "stage": name} for m in sr.moves]
            candidates += sr.candidates
        steps[name] = round(iou, 4)
        if iou > best_iou:
            best, best_iou = pose, iou
            seen.append((pose[None], np.array([iou]), losses))
    report = {"parts": len(parts), "moves": moves, "candidates": candidates, "iou": steps,
              "seconds": round(time.perf_counter() - t0, 3)}
    return best[None], seen, report, iterations


def _per_frame(iou: np.ndarray) -> dict[str, Any]:
    return {"per_frame": [round(float(x), 4) for x in iou], "mean": float(np.mean(iou))}
