"""Whose SIFT: OpenCV's (``FeatureOptions.extractor="opencv"``, the default) against COLMAP's, in one run.
Prints and writes benchmarks/results/extractor.json.

    PYTHONPATH=. python3 benchmarks/extractor.py [--sessions 80] [--work /tmp/ptl_extractor] [--parts synthetic,adobe]

synthetic
    The ``scale`` preset (the demo street at 1024x768) with ``--sessions`` sessions (one entry per number of
    sessions in the results), ingested once; then for each extractor a copy of the catalog alone is registered
    from an empty database with the defaults otherwise: extraction and matching seconds, keypoints a photo,
    verified pairs, and accuracy against the synthetic truth (sessions within 2 px, median and p95 error).
    The two run one after the other on the same machine, so their ratio is the figure to read.
pairs
    Both trades for a large project at once: a copy of the ``opencv`` project above with its matches deleted,
    registered again with the fewer pairs of ``scale.py --pair-sweep`` (``--session-window 10
    --secondary-window 2 --global-primaries 10``): matching seconds and accuracy.
adobe
    The Adobe panoramas (../shared/data/adobe_panoramas: real photos, exhaustive pairs, 1024 px) with each
    extractor: registered images and the error against the ground-truth pair homographies
    (``registration.py``'s measure).
"""

from __future__ import annotations

import argparse
import shutil
import sqlite3
import time
from pathlib import Path

import numpy as np
from _common import RESULTS_DIR, machine_info, write_results, write_sized_entry

RESULTS = RESULTS_DIR / "extractor.json"
EXTRACTOR_NAMES = ("colmap", "opencv")


def keypoints_a_photo(db: Path) -> float:
    con = sqlite3.connect(db)
    try:
        rows = [r for (r,) in con.execute("SELECT rows FROM keypoints")]
    finally:
        con.close()
    return float(np.median(rows)) if rows else 0.0


def verified_pairs(db: Path) -> int:
    con = sqlite3.connect(db)
    try:
        return int(con.execute("SELECT count(*) FROM two_view_geometries WHERE rows > 0").fetchone()[0])
    finally:
        con.close()


def run_synthetic(work: Path, sessions: int, extractors: tuple[str, ...] = EXTRACTOR_NAMES) -> dict:
    from scale import accuracy, synth_and_ingest

    from ptl_core.registration import FeatureOptions, RegistrationOptions, register

    photos, base = synth_and_ingest(work, sessions)
    out = {"sessions": sessions}
    for extractor in extractors:
        dst = work / extractor
        shutil.rmtree(dst, ignore_errors=True)
        shutil.copytree(base, dst)  # the catalog alone: no database yet
        t = time.perf_counter()
        res = register(dst, RegistrationOptions(features=FeatureOptions(extractor=extractor)))
        row = {"extract_s": round(res.timings["extract"], 1), "match_s": round(res.timings["match"], 1),
               "register_s": round(time.perf_counter() - t, 1),
               "photos": int(len(res.table)), "keypoints_a_photo": keypoints_a_photo(dst / "colmap.db"),
               "pairs": sum(1 for line in (dst / "pairs.txt").read_text().splitlines() if line.strip()),
               "verified_pairs": verified_pairs(dst / "colmap.db"), "accuracy": accuracy(dst, photos)}
        row["extract_s_a_photo"] = round(row["extract_s"] / max(row["photos"], 1), 3)
        out[extractor] = row
        a = row["accuracy"]
        print(f"synthetic {extractor}: extract {row['extract_s']} s ({row['extract_s_a_photo']} s a photo, "
              f"{row['keypoints_a_photo']:.0f} keypoints), match {row['match_s']} s, {row['verified_pairs']} of "
              f"{row['pairs']} pairs verified, {a['sessions_within_2px']}/{a['sessions']} sessions within 2 px, "
              f"median {a['median_error_px']:.3f} px, p95 {a['p95_error_px']:.3f} px", flush=True)
    if not set(EXTRACTOR_NAMES) <= set(out):
        return out
    for stage in ("extract_s", "match_s", "register_s"):
        out[f"{stage[:-2]}_ratio"] = round(out["opencv"][stage] / out["colmap"][stage], 3)
    print(f"synthetic: OpenCV's SIFT takes {out['extract_ratio']}x COLMAP's extraction time, matching "
          f"{out['match_ratio']}x, the whole registration {out['register_ratio']}x")
    return out


def run_fewer_pairs(work: Path, sessions: int, windows: tuple[int, int, int] = (10, 2, 10)) -> dict:
    from scale import accuracy, unmatched_copy

    from ptl_core.registration import FeatureOptions, PairOptions, RegistrationOptions, register

    src, dst = work / "opencv", work / "opencv_fewer_pairs"
    shutil.rmtree(dst, ignore_errors=True)
    unmatched_copy(src, dst)
    pairs = PairOptions(session_window=windows[0], secondary_window=windows[1], global_primaries=windows[2])
    t = time.perf_counter()
    res = register(dst, RegistrationOptions(features=FeatureOptions(extractor="opencv"), pairs=pairs))
    row = {"sessions": sessions, "windows": list(windows), "match_s": round(res.timings["match"], 1),
           "register_s": round(time.perf_counter() - t, 1),
           "pairs": sum(1 for line in (dst / "pairs.txt").read_text().splitlines() if line.strip()),
           "verified_pairs": verified_pairs(dst / "colmap.db"), "accuracy": accuracy(dst, work / "photos")}
    row["pairs_a_photo"] = round(row["pairs"] / max(len(res.table), 1), 1)
    a = row["accuracy"]
    print(f"opencv with pairs {windows}: match {row['match_s']} s for {row['pairs']} pairs "
          f"({row['pairs_a_photo']} a photo), {a['sessions_within_2px']}/{a['sessions']} sessions within 2 px, "
          f"median {a['median_error_px']:.3f} px, p95 {a['p95_error_px']:.3f} px", flush=True)
    return row


def run_adobe() -> dict:
    import registration as R

    return R.adobe_by_setting({extractor: {"extractor": extractor} for extractor in EXTRACTOR_NAMES})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=80)
    ap.add_argument("--work", type=Path, default=Path("/tmp/ptl_extractor"))
    ap.add_argument("--parts", default="synthetic,adobe")
    ap.add_argument("--extractors", default=",".join(EXTRACTOR_NAMES), help="in the order they run")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    result = {"machine": machine_info()}
    parts = args.parts.split(",")
    work = args.work / str(args.sessions)
    if "synthetic" in parts:  # one entry per number of sessions
        write_sized_entry(RESULTS, result, "synthetic", args.sessions,
                          run_synthetic(work, args.sessions, tuple(args.extractors.split(","))))
    if "pairs" in parts:
        write_sized_entry(RESULTS, result, "fewer_pairs", args.sessions, run_fewer_pairs(work, args.sessions))
    if "adobe" in parts:  # real photos: one entry, both extractors
        write_results(RESULTS, {**result, "adobe": run_adobe()}, merge=True)


if __name__ == "__main__":
    main()
