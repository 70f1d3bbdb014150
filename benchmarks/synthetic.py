"""Benchmark of the synthetic generator: speed of the presets and how well the truth fits the photos.

Measures, for each preset asked for (default: demo and mini):
- wall-clock and CPU time of a fresh ``generate`` (the machine's load average is recorded beside them:
  this machine is shared, so wall time alone says little);
- photos, sessions, canvas size, night / snow / construction counts;
- truth fit with an independent pipeline: SIFT matches between each secondary and its primary (OpenCV),
  mapped through the truth homographies (photo -> canvas -> other photo); the median and 90th percentile of
  the transfer error of the RANSAC inliers, and the fraction of all ratio-test matches within 2 px.

Writes ``benchmarks/results/synthetic.json`` and prints a summary.

Usage: ``python benchmarks/synthetic.py [--presets demo mini hard] [--pairs 40]``
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ptl_core import synthetic  # noqa: E402
from ptl_core.synthetic import camera  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "synthetic.json"


def truth_fit(out: Path, max_pairs: int) -> dict:
    """Transfer error of SIFT matches under the truth homographies, secondary -> primary."""
    truth = synthetic.load_truth(out)
    sift = cv2.SIFT_create(nfeatures=2000)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    errors, within, total, pairs = [], 0, 0, 0
    for _, grp in truth.groupby("session"):
        if len(grp) < 2 or pairs >= max_pairs:
            continue
        p = grp.iloc[0]
        gp = cv2.imread(str(out / "images" / p["image"]), cv2.IMREAD_GRAYSCALE)
        kp_p, des_p = sift.detectAndCompute(gp, None)
        for _, q in grp.iloc[1:].iterrows():
            if pairs >= max_pairs:
                break
            gq = cv2.imread(str(out / "images" / q["image"]), cv2.IMREAD_GRAYSCALE)
            kp_q, des_q = sift.detectAndCompute(gq, None)
            if des_p is None or des_q is None or len(kp_p) < 8 or len(kp_q) < 8:
                continue
            good = [m for m, n in matcher.knnMatch(des_q, des_p, k=2) if m.distance < 0.75 * n.distance]
            if len(good) < 8:
                continue
            src = np.float32([kp_q[m.queryIdx].pt for m in good])
            dst = np.float32([kp_p[m.trainIdx].pt for m in good])
            # truth: secondary -> canvas -> primary
            H = np.linalg.inv(synthetic.truth_homography(p)) @ synthetic.truth_homography(q)
            err = np.linalg.norm(camera.apply_homography(H, src.astype(np.float64)) - dst, axis=1)
            _, inl = cv2.findHomography(src, dst, cv2.RANSAC, 3.0)
            if inl is not None:
                errors.extend(err[inl.ravel().astype(bool)].tolist())
            within += int((err < 2.0).sum())
            total += len(err)
            pairs += 1
    e = np.asarray(errors)
    return {
        "pairs": pairs,
        "ratio_test_matches": total,
        "fraction_within_2px": within / total if total else None,
        "inlier_transfer_error_median_px": float(np.median(e)) if e.size else None,
        "inlier_transfer_error_p90_px": float(np.percentile(e, 90)) if e.size else None,
    }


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
    results = {"cpu_count": os.cpu_count(), "presets": []}
    for name in args.presets:
        r = bench_preset(name, args.pairs)
        results["presets"].append(r)
        fit = r["truth_fit"]
        print(f"{name}: {r['photos']} photos / {r['sessions']} sessions at {r['image_size'][0]}x"
              f"{r['image_size'][1]} (canvas {r['canvas_size'][0]}x{r['canvas_size'][1]}) in "
              f"{r['generate_wall_s']} s wall, {r['generate_cpu_s']} s CPU (load {r['load_average_at_start']}); "
              f"SIFT inlier transfer error median {fit['inlier_transfer_error_median_px']} px over "
              f"{fit['pairs']} pairs")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
