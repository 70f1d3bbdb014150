"""The joint refinement of a large project: memory with the Jacobian in row blocks against whole, and a local re-run
solved as rotations against one solved as free homographies.

    PYTHONPATH=. python3 benchmarks/refine_scale.py --scale-dir /tmp/ptl_scale/n2500 [--work /tmp/refine_scale]

Runs on a project that ``benchmarks/scale.py`` made (``n<N>/project``, its photos and truth in ``n<N>/photos``),
whose database already holds every feature and match, so only the graph and the refinement run. The project's
catalog, settings and database are copied into ``--work``; the original is not touched.

1. Memory. Registration of every photo but the truth's last session, from the chained start, once with the
   default ``points_per_block`` and once with one block for all points (the whole Jacobian at once, as before
   the blocks). Each in its own process: peak RSS (psutil, sampled every 0.1 s), refinement seconds, and how far
   apart the two results are (largest corner distance, px).
2. Local re-run. The last session added back to the first result and registered again (a local refinement, the
   earlier photos held): the default (rotation model under the recorded focal) and ``model=homography`` (free
   homographies, what a local refinement did before), each from the same saved state. Accuracy against the
   synthetic truth: every new photo's error and the sessions within 2 px.

Writes benchmarks/results/refine_scale.json.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from _common import RESULTS_DIR, machine_info, write_results
from scale import py, run_measured

OUT = RESULTS_DIR / "refine_scale.json"

REGISTER = """
import json, sys
import numpy as np
from ptl_core.project import Project
from ptl_core.registration import RegistrationOptions, register
from ptl_core.synthetic import load_truth
from ptl_core.synthetic.truth import registration_errors, session_errors
p = Project(sys.argv[1])
opt = RegistrationOptions()
if sys.argv[2] != "default":
    opt.refine.points_per_block = int(sys.argv[2])
if sys.argv[3] != "default":
    opt.refine.model = sys.argv[3]
r = register(p, opt)
held = set(json.loads(sys.argv[5]))
err = registration_errors(r.table, load_truth(sys.argv[4]), p.read("catalog"))
s = session_errors(err)
print(json.dumps({"solve_s": r.timings["solve"], "model": r.refinement.model, "scope": r.counts.get("refine_scope",
                  "all"), "n_points": r.refinement.n_points, "n_edges": r.refinement.n_edges,
                  "moved_since_before": r.counts.get("moved_since_before"), "sessions": len(s),
                  "sessions_within_2px": int(s["within"].sum()), "median_error_px": float(np.nanmedian(err["error"])),
                  "new_photo_errors_px": [round(float(e), 3) for e in err.loc[err["image"].isin(held), "error"]]}))
"""

CORNERS = """
import json, sys
import numpy as np
import pandas as pd
from ptl_core.homography import H_COLS, corner_distance
a, b, cat = (pd.read_parquet(f).set_index("image_id") for f in sys.argv[1:4])
a, b = a[a["registered"]], b[b["registered"]]
ids = sorted(set(a.index) & set(b.index))
d = corner_distance(a.loc[ids, H_COLS].to_numpy(float).reshape(-1, 3, 3), b.loc[ids, H_COLS].to_numpy(float)
                    .reshape(-1, 3, 3), cat.loc[ids, "width"].to_numpy(float), cat.loc[ids, "height"].to_numpy(float))
print(json.dumps({"images": len(ids), "largest_corner_distance_px": float(np.max(d))}))
"""


def reset(project: Path) -> None:
    """No earlier registration: the next run starts from the chained homographies."""
    (project / "registration.parquet").unlink(missing_ok=True)
    (project / "graph" / "refined.json").unlink(missing_ok=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale-dir", type=Path, required=True, help="a scale.py size folder (n<N>)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/refine_scale"))
    args = ap.parse_args()
    import pandas as pd

    from ptl_core.synthetic import load_truth

    src, photos = args.scale_dir / "project", args.scale_dir / "photos"
    work = args.work / "project"
    if args.work.exists():
        shutil.rmtree(args.work)
    work.mkdir(parents=True)
    for name in ("project.json", "catalog.parquet", "colmap.db"):
        shutil.copy2(src / name, work / name)
    truth = load_truth(photos)
    last = int(truth["session"].max())
    held = sorted(truth.loc[truth["session"] == last, "image"])
    cat = pd.read_parquet(work / "catalog.parquet")
    missing = sorted(set(held) - set(cat["image"]))
    if missing:
        sys.exit(f"{src}: the catalog lacks the last session's photos {missing[:3]}: run scale.py's incremental step")
    full = work.parent / "catalog_all.parquet"
    shutil.copy2(work / "catalog.parquet", full)
    cat[~cat["image"].isin(held)].to_parquet(work / "catalog.parquet")
    print(f"{len(cat)} photos, the last session ({len(held)} photos) left out first")

    res: dict = {"label": f"refinement of {src} ({len(cat) - len(held)} photos, then +{len(held)})",
                 "machine": machine_info(), "memory": {}, "local": {}}
    tables = {}
    for key, block in (("blocks", "default"), ("whole", str(10**12))):
        reset(work)
        m = run_measured(py(REGISTER, work, block, "default", photos, json.dumps(held)))
        res["memory"][key] = {"peak_rss_mb": m["peak_rss_mb"], "process_s": m["seconds"], **m["report"]}
        tables[key] = args.work / f"registration_{key}.parquet"
        shutil.copy2(work / "registration.parquet", tables[key])
        shutil.copytree(work / "graph", args.work / f"graph_{key}", dirs_exist_ok=True)
        r = res["memory"][key]
        print(f"{key}: peak {r['peak_rss_mb']:.0f} MB, refinement {r['solve_s']:.1f} s, {r['n_points']} points, "
              f"{r['sessions_within_2px']}/{r['sessions']} sessions within 2 px")
    d = run_measured(py(CORNERS, tables["blocks"], tables["whole"], full))["report"]
    m = res["memory"]
    res["memory"]["same_result"] = d
    res["memory"]["peak_ratio_whole_to_blocks"] = m["whole"]["peak_rss_mb"] / m["blocks"]["peak_rss_mb"]
    res["memory"]["time_ratio_blocks_to_whole"] = m["blocks"]["solve_s"] / m["whole"]["solve_s"]
    print(f"blocks vs whole: {m['peak_ratio_whole_to_blocks']:.2f}x less memory, time x"
          f"{m['time_ratio_blocks_to_whole']:.2f}, results {d['largest_corner_distance_px']:.2e} px apart")

    shutil.copy2(full, work / "catalog.parquet")
    for key, model in (("rotation", "default"), ("free_homography", "homography")):
        shutil.copy2(tables["blocks"], work / "registration.parquet")
        shutil.rmtree(work / "graph")
        shutil.copytree(args.work / "graph_blocks", work / "graph")
        m = run_measured(py(REGISTER, work, "default", model, photos, json.dumps(held)))
        res["local"][key] = {"peak_rss_mb": m["peak_rss_mb"], "process_s": m["seconds"], **m["report"]}
        r = res["local"][key]
        print(f"local re-run, {key}: {r['scope']} {r['model']}, {r['solve_s']:.1f} s, new photos "
              f"{r['new_photo_errors_px']} px, {r['sessions_within_2px']}/{r['sessions']} sessions within 2 px")
    write_results(OUT, res)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
