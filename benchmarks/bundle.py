"""Rotation-model bundle adjustment (registration.bundle) on large synthetic problems: seconds and accuracy.

Many hand-held views of one place (the time-lapse case): random rotations within +-20 deg yaw, +-12 deg pitch,
+-3 deg roll of a phone camera (640x480, f = 460 px), each image linked to its 6 nearest views that overlap,
40 correspondences per edge with 0.3 px noise, the start perturbed by 1-3 degrees per image. Prints and writes
benchmarks/results/bundle.json.

    PYTHONPATH=. python3 benchmarks/bundle.py [--sizes 200 2000]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from _common import RESULTS_DIR, machine_info, write_results
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ptl_core.registration.bundle import RotationRefineOptions, camera_matrix, refine_rotations, rotation_homography
from ptl_core.synthetic.truth import corner_errors


def problem(n: int, seed: int = 0, focal: float = 460.0, size: tuple[int, int] = (640, 480), k: int = 6,
            per_edge: int = 40, noise: float = 0.3):
    rng = np.random.default_rng(seed)
    w, h = size
    kk = camera_matrix(focal, w, h)
    angles = np.c_[rng.uniform(-20, 20, n), rng.uniform(-12, 12, n), rng.uniform(-3, 3, n)]
    angles[0] = 0
    rot = Rotation.from_euler("yxz", angles, degrees=True).as_matrix()
    h_true = {i: rotation_homography(kk, rot[i], kk) for i in range(n)}
    sizes = dict.fromkeys(range(n), (float(w), float(h)))
    _, nn = cKDTree(angles[:, :2]).query(angles[:, :2], k + 1)
    points = {}
    for i in range(n):
        for j in nn[i, 1:]:
            a, b = (i, int(j)) if i < j else (int(j), i)
            if (a, b) in points:
                continue
            p = rng.uniform([0, 0], [w - 1, h - 1], (6 * per_edge, 2))
            z = np.c_[p, np.ones(len(p))] @ (np.linalg.inv(h_true[b]) @ h_true[a]).T
            q = z[:, :2] / z[:, 2:]
            ok = np.flatnonzero((z[:, 2] > 0) & (q[:, 0] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] >= 0)
                                & (q[:, 1] <= h - 1))[:per_edge]
            if len(ok) >= 8:
                points[(a, b)] = (p[ok] + rng.normal(0, noise, (len(ok), 2)),
                                  q[ok] + rng.normal(0, noise, (len(ok), 2)))
    h_start = {0: np.eye(3)}
    for i in range(1, n):
        axis = rng.normal(size=3)
        dr = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(rng.uniform(1, 3))).as_matrix()
        h_start[i] = rotation_homography(kk, dr @ rot[i], kk)
    return h_true, h_start, sizes, points


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[200, 2000])
    ap.add_argument("--out", default=str(RESULTS_DIR / "bundle.json"))
    args = ap.parse_args()
    rows = []
    for n in args.sizes:
        t = time.perf_counter()
        h_true, h_start, sizes, points = problem(n)
        t_gen = time.perf_counter() - t
        refined, rep = refine_rotations(h_start, 0, sizes, points, RotationRefineOptions())
        before = corner_errors(h_start, h_true, sizes).to_numpy()
        after = corner_errors(refined, h_true, sizes).to_numpy()
        row = {"images": n, "edges": rep.n_edges, "points": rep.n_points, "seconds": round(rep.seconds, 3),
               "generate_seconds": round(t_gen, 3),
               "corner_error_start_median_px": round(float(np.median(before)), 3),
               "corner_error_start_max_px": round(float(before.max()), 3),
               "corner_error_median_px": round(float(np.median(after)), 4),
               "corner_error_p95_px": round(float(np.percentile(after, 95)), 4),
               "corner_error_max_px": round(float(after.max()), 4),
               "focal_px": round(rep.focal[0], 3), "focal_true_px": 460.0,
               "residual_median_px": round(rep.after_median, 4), "dropped_edges": len(rep.dropped_edges),
               "weak_images": len(rep.weak_images)}
        print(json.dumps(row))
        rows.append(row)
    write_results(Path(args.out), {"benchmark": "bundle", "machine": machine_info(), "rows": rows})


if __name__ == "__main__":
    main()
