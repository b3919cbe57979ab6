"""The flow as a link between frames solved together (#19 item 2, after bench/evidence.py).

    PYTHONPATH=src .venv/bin/python bench/evidence_window.py [--window 3] [--stride 4]

bench/evidence.py's flow term from the outline-refined frame before gains nothing, and from
the true mesh there 1.0-1.4 px: the flow is good, its source's error is not. Here a window of
frames centred on t (1, 1 + stride, ...) is refined at once, each frame from its joint-fit
pose with its own outline, keypoint and prior rows, and each pair of neighbours linked by
the flow: the skin points seen at frame a (its joint-fit mesh) should move from a to b by
what Lucas-Kanade measured, w * ((pixel at b) - (pixel at a) - flow). The figures are the
centre frame's, as bench/evidence.py gives them, against the outline alone on the same
frames. Uses bench/evidence.py's caches.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import evidence as ev  # noqa: E402  # bench/evidence.py: the samples, the problem, the flow
from vrmi.evaluate import pa_mpjpe  # noqa: E402
from vrmi.hand import lbs  # noqa: E402
from vrmi.pose.refine import MIN_OUTLINE, levenberg_marquardt  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


class WindowFit:
    """Frames' outline problems (fits) stacked over x = their x's end to end, with flow links
    (a, b, vertex indices (P,), flow at frame a's pixels (P, 2)) between them at weight."""

    def __init__(self, fits: list[ev.EvidenceFit], links: list, weight: float):
        self.fits, self.links, self.weight = fits, links, weight
        self.n = fits[0].n
        self.probe = ev.Term("flow", 1.0)  # for its _posed

    def _split(self, x: np.ndarray) -> list[np.ndarray]:
        return [x[k * self.n:(k + 1) * self.n] for k in range(len(self.fits))]

    def _link(self, xs, a, b, idx, flow, jac: bool):
        qa, da = self.probe._posed(self.fits[a], xs[a], idx, jac)
        qb, db = self.probe._posed(self.fits[b], xs[b], idx, jac)
        r = qb - qa - flow
        keep = (np.linalg.norm(r, axis=1) < ev.CLIP_PX)[:, None, None]
        r = self.weight * np.clip(r, -ev.CLIP_PX, ev.CLIP_PX).ravel()
        if not jac:
            return r, None
        rows = np.zeros((len(r), self.n * len(self.fits)))
        rows[:, b * self.n:(b + 1) * self.n] = (self.weight * db * keep).reshape(len(r), self.n)
        rows[:, a * self.n:(a + 1) * self.n] = -(self.weight * da * keep).reshape(len(r), self.n)
        return r, rows

    def residual(self, x, outlines):
        xs = self._split(x)
        parts = [f.residual(xk, o) for f, xk, o in zip(self.fits, xs, outlines)]
        parts += [self._link(xs, a, b, idx, flow, False)[0] for a, b, idx, flow in self.links]
        return np.concatenate(parts)

    def linearised(self, x, outlines):
        xs = self._split(x)
        rs, blocks = [], []
        for k, (f, xk, o) in enumerate(zip(self.fits, xs, outlines)):
            r, jac = f.linearised(xk, o)
            rows = np.zeros((len(r), len(x)))
            rows[:, k * self.n:(k + 1) * self.n] = jac
            rs.append(r)
            blocks.append(rows)
        for a, b, idx, flow in self.links:
            r, rows = self._link(xs, a, b, idx, flow, True)
            rs.append(r)
            blocks.append(rows)
        return np.concatenate(rs), np.vstack(blocks)


def refine_window(s: ev.Sample, frames: list[int], weight: float, rounds: int = 2,
                  iterations: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """The frames refined together (flow links between neighbours at weight; 0: each alone):
    the middle frame's (quats, translation)."""
    t = s.track
    rest, K = t.model.rest(t.shape), t.header.intrinsics.K
    joints = t.articulation.moving_joints
    fits, links = [], []
    for i in frames:
        f = t.frames[i]
        keypoints = t.model.pose(rest, f.quats, f.translation)[1]
        fits.append(ev.EvidenceFit(t.model, rest, f.quats, f.translation, keypoints, K, s.cache[i][0],
                                   joints))
    for a in range(len(frames) - 1):
        fa = t.frames[frames[a]]
        verts = t.model.pose(rest, fa.quats, fa.translation)[0]
        idx, target = ev.flow_targets(verts, t.model.faces, K, s.images[frames[a]], s.images[frames[a + 1]])
        links.append((a, a + 1, idx, target - lbs.project(verts[idx], K)))
    window = WindowFit(fits, links, weight)
    x = np.zeros(window.n * len(frames))
    for _ in range(rounds):
        outlines = [f.outline(xk) for f, xk in zip(fits, window._split(x))]
        if min(len(o) for o in outlines) < MIN_OUTLINE:
            break
        x = levenberg_marquardt(partial(window.residual, outlines=outlines),
                                partial(window.linearised, outlines=outlines), x, iterations)
    mid = len(frames) // 2
    _, quats, translation = fits[mid].vertices(window._split(x)[mid])
    return quats, translation


def figures(s: ev.Sample, centres: list[int], half: int, weight: float) -> dict:
    """Each centre's window refined at weight: the centre frames' figures."""
    t = s.track
    rest, K = t.model.rest(t.shape), t.header.intrinsics.K
    px, kp, cpu = [], [], []
    for i in centres:
        start = time.process_time()
        q, tr = refine_window(s, list(range(i - half, i + half + 1)), weight)
        cpu.append(time.process_time() - start)
        verts, keys = t.model.pose(rest, q, tr)
        true_px = lbs.project(s.true_verts(i), K)
        px.append(float(np.linalg.norm(lbs.project(verts, K) - true_px, axis=1).mean()))
        kp.append(keys)
    return {"mesh_px": float(np.median(px)), "pa_mpjpe_mm": 1000 * pa_mpjpe(np.stack(kp), s.true_kp[centres]),
            "cpu_ms": 1000 * statistics.median(cpu)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--stride", type=int, default=4)
    ap.add_argument("--window", type=int, default=3, help="frames refined together (odd)")
    ap.add_argument("--weights", default="0,0.5,1", help="the flow links' weights (0: each frame alone)")
    ap.add_argument("-o", "--output", default=str(ROOT / "out" / "bench" / "evidence_window.json"))
    args = ap.parse_args()
    half = args.window // 2
    result: dict = {"window": args.window}
    for name, folder in ev.sample_folders(args.seconds).items():
        s = ev.load_sample(name, folder)
        centres = [i for i in range(1, len(s.images), args.stride)
                   if all(0 <= j < len(s.images) and ev.base(s, j) is not None
                          for j in range(i - half, i + half + 1))]
        s.cache_path.write_bytes(ev.pickle.dumps(s.cache))
        result[name] = {"frames": len(centres)}
        for w in (float(v) for v in args.weights.split(",")):
            r = result[name][f"flow links w={w:g}"] = figures(s, centres, half, w)
            print(f"{name:6s} window {args.window} w={w:g}  {r['mesh_px']:.3f} px  "
                  f"{r['pa_mpjpe_mm']:.2f} mm  {r['cpu_ms']:.0f} ms", flush=True)
    Path(args.output).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
