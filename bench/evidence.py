"""Per-frame evidence beyond the keypoints and the outline (#19 item 2): each term alone.

    PYTHONPATH=src .venv/bin/python bench/evidence.py [--stride 4] [--seconds 4]

On both synthetic samples (bench/pose.py's), the joint fit over time is refined on the
silhouette as vrmi process does (GrabCut, Levenberg-Marquardt on the outline, keypoints
anchored) at frames t = 1, 1 + stride, ..., and again at each such t with one more term in
the same problem, from the same start and segmentation:

- flow: the skin points seen at t - 1 (visible vertices of the outline-refined mesh there,
  away from the outline, on enough texture) tracked into t by pyramidal Lucas-Kanade
  (forward-backward checked); the residual at t is the pixel offset of those vertices from
  where the flow puts them.
- edges: the image's edges (Canny) inside the segmentation, away from its outline, against
  the mesh's interior occluding contours (rim vertices, seen, not on the outline): their
  distance to the nearest edge, clipped like the outline's.

Each term also runs with an oracle source (the true mesh at t - 1 for the flow; the true
mesh's interior contours drawn as the edge image) for the ceiling of what it could give.
Figures per sample and term: the mesh error in the image (px, median over the frames of the
mean over vertices, against the true mesh), PA-MPJPE (mm) and the CPU time per refined
frame. Tracks and segmentations are cached under the samples' folders. Writes
out/bench/evidence.json.
"""

from __future__ import annotations

import argparse
import json
import pickle
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from pose import second_sample, track_sample  # noqa: E402  # bench/pose.py's samples
from vrmi.capture import open_source  # noqa: E402
from vrmi.evaluate import pa_mpjpe  # noqa: E402
from vrmi.hand import HandShape, lbs, load_hand_model  # noqa: E402
from vrmi.pose.refine import (  # noqa: E402
    MAX_RESIDUAL_PX,
    MIN_OUTLINE,
    _iou,
    _OutlineFit,
    _sample,
    levenberg_marquardt,
    projected_rows,
    segment,
    skinned_jacobian,
)
from vrmi.render.depth import depth_map, silhouette  # noqa: E402
from vrmi.synth import synthesize  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CLIP_PX = 8.0  # an edge or flow residual beyond this pulls no further (a wrong match)
FB_MAX_PX = 0.7  # Lucas-Kanade tracks whose forward-backward error exceeds this are dropped
MIN_EIGEN = 1e-4  # skin points on less texture (cornerMinEigenVal) than this are not tracked
MAX_POINTS = 400


@dataclass
class Term:
    """Extra rows of the refinement: weight * residual over chosen rest vertices."""

    name: str
    weight: float

    def update(self, fit: _OutlineFit, x: np.ndarray) -> None:
        """Called at each round, as the outline is picked anew."""

    def rows(self, fit: _OutlineFit, x: np.ndarray, jac: bool) -> tuple[np.ndarray, np.ndarray | None]:
        raise NotImplementedError

    def _posed(self, fit: _OutlineFit, x: np.ndarray, idx: np.ndarray, jac: bool):
        """The vertices idx posed by x: pixels (P, 2) and, when jac, d pixel / d x (P, 2, n)."""
        local, t = fit.posed(x)
        v, dv = skinned_jacobian(local, t, fit.rest.joints, fit.model.parents, fit.rest.vertices[idx],
                                 fit.model.weights[idx], fit.subtree, fit.joints)
        return lbs.project(v, fit.K), (np.stack(projected_rows(v, dv, fit.K), axis=1) if jac else None)


@dataclass
class FlowTerm(Term):
    """The vertices idx should land at targets (P, 2) px (where the flow carried them)."""

    idx: np.ndarray
    targets: np.ndarray

    def rows(self, fit, x, jac):
        q, dq = self._posed(fit, x, self.idx, jac)
        r = q - self.targets
        keep = (np.linalg.norm(r, axis=1) < CLIP_PX)[:, None]  # a bad track pulls no further
        r = np.clip(r, -CLIP_PX, CLIP_PX)
        return self.weight * r.ravel(), (self.weight * (dq * keep[..., None]).reshape(-1, fit.n)
                                         if jac else None)


@dataclass
class EdgeTerm(Term):
    """The mesh's interior contour vertices should lie on the edge image's edges (dist: px to
    the nearest edge, (H, W) float32); the vertices are picked anew each round."""

    dist: np.ndarray
    edges: np.ndarray  # (E, 2) vertex pairs of the mesh's edges
    faces_of: np.ndarray  # (E, 2) the two faces beside each edge
    seg: np.ndarray
    idx: np.ndarray | None = None

    def __post_init__(self):
        self.gy, self.gx = np.gradient(self.dist)

    def update(self, fit, x):
        verts = fit.vertices(x)[0]
        self.idx = interior_contour(verts, fit.model.faces, self.edges, self.faces_of, fit.K, self.seg)

    def rows(self, fit, x, jac):
        assert self.idx is not None
        q, dq = self._posed(fit, x, self.idx, jac)
        d = _sample(self.dist, q)
        if not jac:
            return self.weight * np.minimum(d, CLIP_PX), None
        grad = np.column_stack([_sample(self.gx, q), _sample(self.gy, q)]) * (d < CLIP_PX)[:, None]
        return self.weight * np.minimum(d, CLIP_PX), self.weight * np.einsum("pc,pcn->pn", grad, dq)


def mesh_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mesh's interior edges (E, 2) and the two faces beside each (E, 2)."""
    pairs = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    face = np.tile(np.arange(len(faces)), 3)
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    pairs, face = pairs[order], face[order]
    same = np.all(pairs[1:] == pairs[:-1], axis=1)
    return pairs[:-1][same], np.column_stack([face[:-1][same], face[1:][same]])


def seen(verts: np.ndarray, faces: np.ndarray, K: np.ndarray, shape: tuple[int, int],
         tol: float = 0.003) -> np.ndarray:
    """(V,) bool: the vertex is the nearest surface along its pixel's ray (within tol metres)."""
    depth, (x0, y0, x1, y1) = depth_map(verts, faces, K, shape[1], shape[0])
    px = np.floor(lbs.project(verts, K)).astype(int)
    inside = (px[:, 0] >= x0) & (px[:, 0] < x1) & (px[:, 1] >= y0) & (px[:, 1] < y1)
    z = np.full(len(verts), -np.inf)
    z[inside] = depth[px[inside, 1] - y0, px[inside, 0] - x0]
    return inside & (verts[:, 2] <= z + tol)


def interior_contour(verts, faces, edges, faces_of, K, seg, away_px: float = 3.0) -> np.ndarray:
    """Vertices on the mesh's occluding contours (an edge between a face turned to the camera
    and one turned away), seen, and away_px or more inside the mesh's outline: (P,)."""
    n = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    front = np.einsum("fc,fc->f", n, verts[faces].mean(1)) < 0
    rim = np.unique(edges[front[faces_of[:, 0]] != front[faces_of[:, 1]]])
    sil = silhouette(verts, faces, K, seg.shape[1], seg.shape[0])
    inner = cv2.distanceTransform((sil > 0).astype(np.uint8), cv2.DIST_L2, 3)
    px = np.clip(lbs.project(verts[rim], K).astype(int), 0, [seg.shape[1] - 1, seg.shape[0] - 1])
    ok = seen(verts, faces, K, seg.shape)[rim] & (inner[px[:, 1], px[:, 0]] > away_px)
    return rim[ok]


def edge_distance(edge: np.ndarray) -> np.ndarray:
    """(H, W) float32 px to the nearest nonzero pixel of edge."""
    return cv2.distanceTransform((edge == 0).astype(np.uint8), cv2.DIST_L2, 3).astype(np.float32)


def image_edges(image: np.ndarray, seg: np.ndarray, low: int, high: int, away_px: int = 4) -> np.ndarray:
    """Canny edges of image inside seg, away_px or more from seg's outline (the outline's term
    has those): (H, W) uint8."""
    grey = cv2.GaussianBlur(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), (0, 0), 1.0)
    inner = cv2.erode(seg, np.ones((2 * away_px + 1,) * 2, np.uint8))
    return cv2.Canny(grey, low, high) & inner


def true_edges(verts, faces, edges, faces_of, K, seg) -> np.ndarray:
    """The true mesh's interior contours drawn as an edge image (the oracle)."""
    idx = interior_contour(verts, faces, edges, faces_of, K, seg)
    out = np.zeros(seg.shape, np.uint8)
    px = np.round(lbs.project(verts[idx], K)).astype(int)
    ok = (px[:, 0] >= 0) & (px[:, 0] < seg.shape[1]) & (px[:, 1] >= 0) & (px[:, 1] < seg.shape[0])
    out[px[ok, 1], px[ok, 0]] = 255
    return out


def flow_targets(prev_verts, faces, K, prev_image, image) -> tuple[np.ndarray, np.ndarray]:
    """The vertices seen at t - 1 on texture, away from the outline, tracked into t:
    (indices (P,), pixels at t (P, 2))."""
    g0, g1 = (cv2.cvtColor(im, cv2.COLOR_BGR2GRAY) for im in (prev_image, image))
    h, w = g0.shape
    sil = silhouette(prev_verts, faces, K, w, h)
    inner = cv2.distanceTransform((sil > 0).astype(np.uint8), cv2.DIST_L2, 3)
    eig = cv2.cornerMinEigenVal(g0.astype(np.float32) / 255, 7)
    px = lbs.project(prev_verts, K)
    ix = np.clip(px.astype(int), 0, [w - 1, h - 1])
    ok = seen(prev_verts, faces, K, (h, w)) & (inner[ix[:, 1], ix[:, 0]] > 5) & (
        eig[ix[:, 1], ix[:, 0]] > MIN_EIGEN)
    idx = np.flatnonzero(ok)
    idx = idx[np.linspace(0, len(idx) - 1, min(MAX_POINTS, len(idx))).astype(int)] if len(idx) else idx
    if len(idx) < 10:
        return idx[:0], np.zeros((0, 2))
    p0 = px[idx].astype(np.float32).reshape(-1, 1, 2)
    lk = {"winSize": (15, 15), "maxLevel": 3}
    p1, st, _ = cv2.calcOpticalFlowPyrLK(g0, g1, p0, None, **lk)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(g1, g0, p1, None, **lk)
    good = (st[:, 0] == 1) & (st2[:, 0] == 1) & (np.linalg.norm(back - p0, axis=2)[:, 0] < FB_MAX_PX)
    return idx[good], p1[good, 0].astype(np.float64)


class EvidenceFit(_OutlineFit):
    """refine.py's outline problem with one more term's rows (none: the problem as it is).
    Every round's outline clipped at MAX_RESIDUAL_PX by default: the refinement as it was when
    docs/pose_evidence.md's figures were measured (before its tighter later rounds)."""

    term: Term | None = None

    def residual(self, x, idx, clip=MAX_RESIDUAL_PX):
        r = super().residual(x, idx, clip)
        return r if self.term is None else np.concatenate([r, self.term.rows(self, x, False)[0]])

    def linearised(self, x, idx, clip=MAX_RESIDUAL_PX):
        r, jac = super().linearised(x, idx, clip)
        if self.term is None:
            return r, jac
        r2, j2 = self.term.rows(self, x, True)
        return np.concatenate([r, r2]), np.vstack([jac, j2])


def refine(model, rest, K, joints, image, seg, quats, translation, term: Term | None,
           rounds: int = 2, iterations: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """refine_pose's steps 2 and 3 on a given segmentation, with term's rows added:
    the refined (quats, translation), or those given where the overlap did not grow."""
    h, w = image.shape[:2]
    vertices, keypoints = model.pose(rest, quats, translation)
    fit = EvidenceFit(model, rest, quats, translation, keypoints, K, seg, joints)
    fit.term = term
    x = np.zeros(fit.n)
    for _ in range(rounds):
        outline = fit.outline(x)
        if len(outline) < MIN_OUTLINE:
            break
        if term is not None:
            term.update(fit, x)
        x = levenberg_marquardt(partial(fit.residual, idx=outline),
                                partial(fit.linearised, idx=outline), x, iterations)
    refined, refined_quats, t = fit.vertices(x)
    prior = silhouette(vertices, model.faces, K, w, h)
    if _iou(silhouette(refined, model.faces, K, w, h), seg) <= _iou(prior, seg):
        return np.asarray(quats), np.asarray(translation, np.float64)
    return refined_quats, t


@dataclass
class Sample:
    """One synthetic sample, tracked and cached: its images, the fit's model, the truth."""

    name: str
    track: object
    images: list[np.ndarray]
    true_verts: Callable[[int], np.ndarray]
    true_kp: np.ndarray  # (N, 21, 3)
    cache: dict  # frame -> (segmentation, base quats, base translation)
    cache_path: Path


def load_sample(name: str, folder: Path) -> Sample:
    images = [f.image for f in open_source(folder / "video.mp4")]
    path = folder / "evidence-track.pkl"
    if not path.exists():
        path.write_bytes(pickle.dumps(track_sample(folder, True, images)))
    t = pickle.loads(path.read_bytes())
    truth = np.load(folder / "truth.npz")
    meta = json.loads((folder / "truth.json").read_text())
    true_model = load_hand_model(meta["side"])
    true_rest = true_model.rest(HandShape(truth["betas"], float(truth["scale"])))
    cache_path = folder / "evidence-cache.pkl"
    cache = pickle.loads(cache_path.read_bytes()) if cache_path.exists() else {}
    return Sample(name, t, images,
                  lambda i: true_model.pose(true_rest, truth["quats"][i], truth["translations"][i])[0],
                  truth["keypoints3d"], cache, cache_path)


def base(s: Sample, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Frame i's segmentation and outline-refined pose (cached), None where not refined."""
    if i not in s.cache:
        t = s.track
        f = t.frames[i]
        s.cache[i] = None
        if f.tracked and not f.filled:
            rest, K = t.model.rest(t.shape), t.header.intrinsics.K
            h, w = s.images[i].shape[:2]
            prior = silhouette(t.model.pose(rest, f.quats, f.translation)[0], t.model.faces, K, w, h)
            seg = segment(s.images[i], prior)
            if seg is not None and _iou(seg, prior) >= 0.5:
                q, tr = refine(t.model, rest, K, t.articulation.moving_joints, s.images[i], seg,
                               f.quats, f.translation, None)
                s.cache[i] = (seg, q, tr)
    return s.cache[i]


def flow_term(s: Sample, i: int, weight: float, oracle: bool, sides: tuple[int, ...] = (-1,)
              ) -> Term | None:
    """The flow into frame i from its neighbours i + side (their outline-refined meshes, or
    the true ones: oracle), one FlowTerm over all their points."""
    t = s.track
    rest, K = t.model.rest(t.shape), t.header.intrinsics.K
    idx, targets = [], []
    for j in (i + side for side in sides):
        got = base(s, j) if 0 <= j < len(s.images) else None
        if got is None:
            continue
        verts = s.true_verts(j) if oracle else t.model.pose(rest, got[1], got[2])[0]
        a, b = flow_targets(verts, t.model.faces, K, s.images[j], s.images[i])
        idx.append(a)
        targets.append(b)
    if sum(len(a) for a in idx) < 10:
        return None
    return FlowTerm("flow", weight, np.concatenate(idx), np.concatenate(targets))


def edge_term(s: Sample, i: int, weight: float, oracle: bool, canny: tuple[int, int] = (15, 40)
              ) -> Term | None:
    """The image's interior edges at frame i (or the true mesh's interior contours: oracle)."""
    t = s.track
    seg = s.cache[i][0]
    edges, faces_of = mesh_edges(t.model.faces)
    if oracle:
        edge = true_edges(s.true_verts(i), t.model.faces, edges, faces_of, t.header.intrinsics.K, seg)
    else:
        edge = image_edges(s.images[i], seg, *canny)
    if not edge.any():
        return None
    return EdgeTerm("edges", weight, edge_distance(edge), edges, faces_of, seg)


def run_term(s: Sample, frames: list[int], make: Callable[[Sample, int], Term | None] | None) -> dict:
    """Each frame refined with make's term (None: the outline alone): the figures."""
    t = s.track
    rest, K = t.model.rest(t.shape), t.header.intrinsics.K
    px, kp, truth_kp, cpu, points = [], [], [], [], []
    for i in frames:
        seg = base(s, i)[0]
        start = time.process_time()
        f = t.frames[i]
        term = make(s, i) if make else None
        q, tr = refine(t.model, rest, K, t.articulation.moving_joints, s.images[i], seg,
                       f.quats, f.translation, term)
        cpu.append(time.process_time() - start)
        verts, keys = t.model.pose(rest, q, tr)
        true_px = lbs.project(s.true_verts(i), K)
        px.append(float(np.linalg.norm(lbs.project(verts, K) - true_px, axis=1).mean()))
        kp.append(keys)
        truth_kp.append(s.true_kp[i])
        points.append(len(getattr(term, "idx", None) if term is not None and term.idx is not None else []))
    return {"mesh_px": float(np.median(px)), "pa_mpjpe_mm": 1000 * pa_mpjpe(np.stack(kp), np.stack(truth_kp)),
            "cpu_ms": 1000 * statistics.median(cpu), "points": float(np.median(points)),
            "per_frame_px": np.round(px, 2).tolist()}


def unrefined(s: Sample, frames: list[int]) -> dict:
    """The joint fit's figures on the same frames, before any refinement."""
    t = s.track
    rest, K = t.model.rest(t.shape), t.header.intrinsics.K
    posed = [t.model.pose(rest, t.frames[i].quats, t.frames[i].translation) for i in frames]
    px = [np.linalg.norm(lbs.project(v, K) - lbs.project(s.true_verts(i), K), axis=1).mean()
          for (v, _), i in zip(posed, frames)]
    return {"mesh_px": float(np.median(px)),
            "pa_mpjpe_mm": 1000 * pa_mpjpe(np.stack([k for _, k in posed]), s.true_kp[frames])}


def configs(weights_flow: list[float], weights_edge: list[float]) -> dict:
    out: dict = {"outline (baseline)": None}
    for w in weights_flow:
        out[f"flow w={w:g}"] = partial(lambda s, i, w: flow_term(s, i, w, False), w=w)
    for w in weights_flow[1:]:
        out[f"flow t-1 and t+1 w={w:g}"] = partial(
            lambda s, i, w: flow_term(s, i, w, False, (-1, 1)), w=w)
    out[f"flow oracle source w={weights_flow[-1]:g}"] = partial(
        lambda s, i, w: flow_term(s, i, w, True), w=weights_flow[-1])
    for w in weights_edge:
        out[f"edges w={w:g}"] = partial(lambda s, i, w: edge_term(s, i, w, False), w=w)
    out[f"edges oracle w={weights_edge[-1]:g}"] = partial(
        lambda s, i, w: edge_term(s, i, w, True), w=weights_edge[-1])
    return out


def sample_folders(seconds: float) -> dict[str, Path]:
    """bench/pose.py's two samples of that length: {name: folder}, rendered where absent."""
    bench = ROOT / "out" / "bench"
    demo = bench / f"pose-sample-{seconds:g}s"
    if not (demo / "truth.json").exists():
        synthesize(demo, seconds=seconds)
    return {"demo": demo, "second": second_sample(bench / f"pose-sample-second-{seconds:g}s", seconds)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--stride", type=int, default=4, help="refine frames 1, 1 + stride, ...")
    ap.add_argument("--flow", default="0.25,0.5,1", help="the flow term's weights")
    ap.add_argument("--edges", default="0.5,1,2", help="the edge term's weights")
    ap.add_argument("--only", default="", help="run only the configurations whose name has this")
    ap.add_argument("-o", "--output", default=str(ROOT / "out" / "bench" / "evidence.json"))
    args = ap.parse_args()
    todo = configs([float(w) for w in args.flow.split(",")], [float(w) for w in args.edges.split(",")])
    result: dict = {}
    for name, folder in sample_folders(args.seconds).items():
        s = load_sample(name, folder)
        frames = [i for i in range(1, len(s.images), args.stride)
                  if base(s, i) is not None and base(s, i - 1) is not None]
        s.cache_path.write_bytes(pickle.dumps(s.cache))
        result[name] = {"frames": len(frames), "unrefined": unrefined(s, frames)}
        for label, make in todo.items():
            if args.only and args.only not in label and make is not None:
                continue
            result[name][label] = run_term(s, frames, make)
            r = result[name][label]
            print(f"{name:6s} {label:28s} {r['mesh_px']:.3f} px  {r['pa_mpjpe_mm']:.2f} mm  "
                  f"{r['cpu_ms']:.0f} ms  {r['points']:.0f} pts", flush=True)
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    Path(args.output).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
