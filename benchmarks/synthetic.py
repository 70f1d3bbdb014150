"""Benchmark of the synthetic generator: speed of the presets and how well the truth fits the photos.

Measures, for each preset asked for (default: demo and mini):
- wall-clock and CPU time of a fresh ``generate`` (the machine's load average is recorded beside them:
  this machine is shared, so wall time alone says little);
- photos, sessions, canvas size, night / snow / construction counts;
- truth fit with an independent pipeline: SIFT matches (OpenCV) between each secondary and its primary, and
  between consecutive sessions' primaries, mapped through the truth homographies (photo -> canvas -> other
  photo); the median and 90th percentile of the transfer error of the RANSAC inliers, and the fraction of
  all ratio-test matches within 2 px.

Writes ``benchmarks/results/synthetic.json`` and prints a summary.

Usage: ``python benchmarks/synthetic.py [--presets demo mini hard] [--pairs 40]``
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from _common import RESULTS_DIR, machine_info, write_results

from ptl_core import synthetic
from ptl_core.homography import apply_homography

RESULTS = RESULTS_DIR / "synthetic.json"


def _match_error(sift, matcher, out: Path, a, b) -> tuple[np.ndarray, np.ndarray] | None:
    """SIFT matches of photo ``a`` to photo ``b``: transfer errors under the truth, and RANSAC inlier flags."""
    ga = cv2.imread(str(out / "images" / a["image"]), cv2.IMREAD_GRAYSCALE)
    gb = cv2.imread(str(out / "images" / b["image"]), cv2.IMREAD_GRAYSCALE)
    kp_a, des_a = sift.detectAndCompute(ga, None)
    kp_b, des_b = sift.detectAndCompute(gb, None)
    if des_a is None or des_b is None or len(kp_a) < 8 or len(kp_b) < 8:
        return None
    good = [m for m, n in matcher.knnMatch(des_a, des_b, k=2) if m.distance < 0.75 * n.distance]
    if len(good) < 8:
        return None
    src = np.float64([kp_a[m.queryIdx].pt for m in good])
    dst = np.float64([kp_b[m.trainIdx].pt for m in good])
    H = np.linalg.inv(synthetic.truth_homography(b)) @ synthetic.truth_homography(a)  # a -> canvas -> b
    err = np.linalg.norm(apply_homography(H, src) - dst, axis=1)
    _, inl = cv2.findHomography(src.astype(np.float32), dst.astype(np.float32), cv2.RANSAC, 3.0)
    inliers = np.zeros(len(err), bool) if inl is None else inl.ravel().astype(bool)
    return err, inliers


def truth_fit(out: Path, max_pairs: int) -> dict:
    """Transfer error of SIFT matches under the truth homographies.

    Two kinds of pairs: each secondary with its primary (seconds apart) and each primary with the next
    session's primary (hours to days apart: other light, season, cars).
    """
    truth = synthetic.load_truth(out)
    sift = cv2.SIFT_create(nfeatures=2000)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    within = [(q, grp.iloc[0]) for _, grp in truth.groupby("session") for _, q in grp.iloc[1:].iterrows()]
    prim = truth[truth["is_primary"]].reset_index(drop=True)
    across = [(prim.iloc[i + 1], prim.iloc[i]) for i in range(len(prim) - 1)]
    result = {}
    for kind, pairs in (("secondary_to_primary", within), ("primary_to_next_primary", across)):
        errors, inlier_errors, n = [], [], 0
        for a, b in pairs[:max_pairs]:
            got = _match_error(sift, matcher, out, a, b)
            if got is None:
                continue
            err, inl = got
            errors.append(err)
            inlier_errors.append(err[inl])
            n += 1
        e = np.concatenate(errors) if errors else np.zeros(0)
        ei = np.concatenate(inlier_errors) if inlier_errors else np.zeros(0)
        result[kind] = {
            "pairs": n,
            "ratio_test_matches": int(e.size),
            "fraction_within_2px": float((e < 2).mean()) if e.size else None,
            "inlier_transfer_error_median_px": float(np.median(ei)) if ei.size else None,
            "inlier_transfer_error_p90_px": float(np.percentile(ei, 90)) if ei.size else None,
        }
    return result


def bench_preset(name: str, max_pairs: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / name
        load0 = os.getloadavg()[0]
        t0, c0 = time.perf_counter(), time.process_time()
        synthetic.generate(out, name)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        truth = synthetic.load_truth(out)
        scene = synthetic.load_scene(out)
        t1 = time.perf_counter()
        row = truth.iloc[len(truth) // 2]
        scene.render(row["time"], row["sun_azimuth"], row["sun_altitude"], row["cloud_cover"])
        render_s = time.perf_counter() - t1
        fit = truth_fit(out, max_pairs)
        size = sum(p.stat().st_size for p in (out / "images").iterdir())
        return {
            "preset": name,
            "photos": len(truth),
            "sessions": int(truth["session"].nunique()),
            "image_size": [scene.config.width, scene.config.height],
            "canvas_size": list(scene.canvas_size),
            "night_photos": int(truth["night"].sum()),
            "snow_photos": int(truth["snow"].sum()),
            "construction_floors_seen": sorted(set(int(f) for f in truth["floors"])),
            "cloud_cover_percent_mean": float(truth["cloud_cover"].mean()),
            "generate_wall_s": round(wall, 2),
            "generate_cpu_s": round(cpu, 2),
            "load_average_at_start": round(load0, 2),
            "load_average_at_end": round(os.getloadavg()[0], 2),
            "one_render_wall_s": round(render_s, 3),
            "images_mbytes": round(size / 1e6, 2),
            "truth_fit": fit,
        }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["demo", "mini"], choices=sorted(synthetic.PRESETS))
    ap.add_argument("--pairs", type=int, default=40, help="secondary/primary pairs checked with SIFT")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    results = {"machine": machine_info(), "presets": []}
    for name in args.presets:
        r = bench_preset(name, args.pairs)
        results["presets"].append(r)
        print(f"{name}: {r['photos']} photos / {r['sessions']} sessions at {r['image_size'][0]}x"
              f"{r['image_size'][1]} (canvas {r['canvas_size'][0]}x{r['canvas_size'][1]}) in "
              f"{r['generate_wall_s']} s wall, {r['generate_cpu_s']} s CPU (load {r['load_average_at_start']})")
        for kind, fit in r["truth_fit"].items():
            print(f"  {kind}: SIFT inlier transfer error median {fit['inlier_transfer_error_median_px']} px, "
                  f"{fit['fraction_within_2px']} of ratio-test matches within 2 px, {fit['pairs']} pairs")
    write_results(RESULTS, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
