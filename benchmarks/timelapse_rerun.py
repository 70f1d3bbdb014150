"""The time-lapse of a large project re-run after one session was added: encoded in parts, only the last is new.

    PYTHONPATH=. python3 benchmarks/timelapse_rerun.py --project /tmp/ptl_scale/n2500/project

On a stitched project (e.g. the one ``benchmarks/scale.py`` leaves): (1) the video of every session but the last,
in parts (the default ``segment_frames``), as the earlier run would have left it; (2) the same output again with
every session: the re-run, which encodes only the parts whose frames changed; (3) the whole video in one go
(``segment_frames=0``, how every run encoded before the parts), the baseline. Each in its own process, wall
seconds; frames encoded, file and parts sizes. Writes benchmarks/results/timelapse_rerun.json.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from _common import RESULTS_DIR, machine_info, write_results
from scale import ptl, run_measured

OUT = RESULTS_DIR / "timelapse_rerun.json"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--project", type=Path, required=True)
    ap.add_argument("--out-dir", type=Path, default=Path("/tmp/timelapse_rerun"))
    args = ap.parse_args()
    import pandas as pd

    from ptl_core.project import Project
    from ptl_core.timelapse import TimelapseOptions, parts_folder

    project = Project(args.project)
    panos = pd.read_parquet(project.root / "panoramas.parquet")
    last = int(panos["session"].max())
    if args.out_dir.exists():
        shutil.rmtree(args.out_dir)
    args.out_dir.mkdir(parents=True)
    out, whole = args.out_dir / "timelapse.mp4", args.out_dir / "whole.mp4"
    shutil.rmtree(parts_folder(project, out), ignore_errors=True)
    res: dict = {"label": f"time-lapse of {project.root} ({len(panos)} sessions), the last one added by a re-run",
                 "machine": machine_info(), "segment_frames": TimelapseOptions.segment_frames}
    runs = {"earlier (all but the last session, in parts)": [out, "--where", f"session < {last}"],
            "re-run (every session, in parts)": [out], "whole video in one go (baseline)":
            [whole, "--segment-frames", "0"]}
    for key, extra in runs.items():
        m = run_measured(ptl("timelapse", project.root, "--out", *extra, "--quiet"))
        line = m["tail"][-1]
        res[key] = {"seconds": m["seconds"], "peak_rss_mb": m["peak_rss_mb"], "summary": line,
                    "file_mb": round(Path(extra[0]).stat().st_size / 2**20, 1)}
        print(f"{key}: {m['seconds']:.1f} s; {line}")
    parts = parts_folder(project, out)
    res["parts_mb"] = round(sum(p.stat().st_size for p in parts.iterdir()) / 2**20, 1)
    res["parts"] = len(list(parts.iterdir()))
    base, rerun = res["whole video in one go (baseline)"], res["re-run (every session, in parts)"]
    res["rerun_speedup"] = base["seconds"] / rerun["seconds"]
    print(f"re-run {res['rerun_speedup']:.1f}x faster than encoding the whole video; parts {res['parts_mb']} MB "
          f"on disk beside the {rerun['file_mb']} MB video")
    write_results(OUT, res)


if __name__ == "__main__":
    main()
