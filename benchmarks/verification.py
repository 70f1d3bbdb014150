"""Two-view verification: COLMAP's full classification (E, F and H) against a homography alone
(``MatchOptions.homography_only``, the default), in one run on the same features.
Prints and writes benchmarks/results/verification.json.

    PYTHONPATH=. python3 benchmarks/verification.py [--sessions 80] [--work /tmp/ptl_verification]

synthetic
    The ``scale`` preset (the demo street at 1024x768) with ``--sessions`` sessions (one entry per number of
    sessions in the results), ingested and its features extracted once; then for each setting a copy of the
    project with the matches removed is matched and registered again with the default pairs. Matching
    seconds, the configurations COLMAP gave the verified pairs, and accuracy against the synthetic truth
    (sessions within 2 px, median and p95 error).
adobe
    The Adobe panoramas (../shared/data/adobe_panoramas, exhaustive pairs, 1024 px) with each setting:
    registered images and the error against the ground-truth pair homographies (``registration.py``'s
    measure).
"""

from __future__ import annotations

import argparse
import shutil
import sqlite3
import time
from pathlib import Path

from _common import RESULTS_DIR, machine_info, write_results, write_sized_entry

RESULTS = RESULTS_DIR / "verification.json"


def configs(db: Path) -> dict:
    """Verified pairs by COLMAP's two-view configuration name."""
    import pycolmap

    con = sqlite3.connect(db)
    try:
        rows = con.execute("SELECT config, count(*) FROM two_view_geometries GROUP BY config").fetchall()
    finally:
        con.close()
    return {pycolmap.TwoViewGeometryConfiguration(int(c)).name: n for c, n in rows}


def run_synthetic(work: Path, sessions: int) -> dict:
    from scale import accuracy, synth_and_ingest, unmatched_copy

    from ptl_core.registration import MatchOptions, RegistrationOptions, register

    photos, base = synth_and_ingest(work, sessions)
    if not (base / "registration.parquet").exists():
        t = time.perf_counter()
        register(base, RegistrationOptions())  # the features, once, for both settings
        print(f"synthetic: {sessions} sessions extracted and registered once in {time.perf_counter() - t:.0f} s")
    out = {"sessions": sessions}
    for homography_only in (False, True):
        dst = work / f"homography_only_{homography_only}"
        shutil.rmtree(dst, ignore_errors=True)
        unmatched_copy(base, dst)  # nor the record of the pairs tried, which a re-run would not match again
        res = register(dst, RegistrationOptions(matching=MatchOptions(homography_only=homography_only)))
        row = {"match_s": round(res.timings["match"], 1),
               "pairs": sum(1 for line in (dst / "pairs.txt").read_text().splitlines() if line.strip()),
               "configs": configs(dst / "colmap.db"), "accuracy": accuracy(dst, photos)}
        out[f"homography_only={homography_only}"] = row
        print(f"synthetic homography_only={homography_only}: match {row['match_s']} s, {row['configs']}, "
              f"{row['accuracy']['sessions_within_2px']}/{row['accuracy']['sessions']} sessions within 2 px, "
              f"median {row['accuracy']['median_error_px']:.3f} px", flush=True)
    full, h = out["homography_only=False"], out["homography_only=True"]
    out["match_time_ratio"] = round(h["match_s"] / full["match_s"], 3)
    print(f"synthetic: homography-only matching takes {out['match_time_ratio']}x the full classification's time")
    return out


def run_adobe() -> dict:
    import registration as R

    from ptl_core.registration import MatchOptions

    return R.adobe_by_setting({f"homography_only={h}": {"matching": MatchOptions(homography_only=h)}
                               for h in (False, True)})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=80)
    ap.add_argument("--work", type=Path, default=Path("/tmp/ptl_verification"))
    ap.add_argument("--parts", default="synthetic,adobe")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    result = {"machine": machine_info()}
    parts = args.parts.split(",")
    if "synthetic" in parts:  # one entry per number of sessions
        write_sized_entry(RESULTS, result, "synthetic", args.sessions,
                          run_synthetic(args.work / str(args.sessions), args.sessions))
    if "adobe" in parts:
        result["adobe"] = run_adobe()
        write_results(RESULTS, result, merge=True)
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
