"""Why the 10k run misses its accuracy target: the focal length the matches prefer, and the error it costs.

    PYTHONPATH=. nice -n 10 python3 benchmarks/focal_bias.py --n 10000 [--sessions 150]

On a finished scale project (``benchmarks/scale.py``, under ``--work``), from its own database and the
synthetic truth:

1. ``refinement``: the joint rotation refinement of the registration step again from the chained start
   (``_refine_rotations``, the same options), three ways: ``uniform_points`` (each edge's inliers a uniform
   subsample, as before ``RobustSolveOptions.finest_points``), ``held_at_truth`` (the same points, the focal
   held at the truth) and ``finest_points`` (the default now: each edge's finest keypoints); each scored
   against the truth (sessions within 2 px, median and p95 corner error) with its residual. If holding the
   focal removes the misses while the residual stays the same, the misses are the focal's error, which the
   matches barely constrain.
2. ``focal_scan``: the in-session pairs of the first ``--sessions`` sessions (a primary and a secondary taken
   seconds apart, the pairs with the largest rotations), their inlier correspondences within 3 px of the
   truth, and for focal lengths around the truth the summed squared symmetric transfer error with each pair's
   rotation fitted. The minimum is the focal those keypoints prefer, with no scene change and no solver
   between: for all of them, and for each pair's finer and coarser half by SIFT scale.

Results to benchmarks/results/scale.json, ``focal_bias`` by N.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np
from _common import RESULTS_DIR, machine_info, read_results, write_results

OUT = RESULTS_DIR / "scale.json"
OFFSETS = np.array([-4, -2, 0, 2, 4, 6, 8]) * 1e-4  # relative focal offsets of the scan


def _camera(f: float, w: float, h: float) -> np.ndarray:
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])


def truth_focal(root: Path) -> float:
    """The generator's focal length in pixels (``scene.json``'s K)."""
    return float(json.loads((root / "photos" / "scene.json").read_text())["K"][0][0])


def load(root: Path):
    from ptl_core.project import Project
    from ptl_core.registration.features import colmap_names
    from ptl_core.synthetic import load_truth

    p = Project(root / "project")
    reg, cat = p.read("registration"), p.read("catalog")
    truth = load_truth(root / "photos")
    cat = cat[cat["image_id"].isin(reg.loc[reg["registered"], "image_id"]) & cat["image"].isin(truth["image"])]
    names = colmap_names(cat)
    return p, reg, cat, truth, {names[i]: int(i) for i in cat["image_id"]}


def refinement(root: Path) -> dict:
    from ptl_core.homography import H_COLS
    from ptl_core.registration.bundle import RotationRefineOptions, refine_rotations
    from ptl_core.registration.database import read_inlier_points, read_pair_geometries
    from ptl_core.registration.graph import build_graph, shortest_path_tree
    from ptl_core.registration.step import RegistrationOptions, _refine_rotations
    from ptl_core.synthetic.truth import registration_errors, session_errors

    p, reg, cat, truth, id_of_name = load(root)
    opts = RegistrationOptions()
    t = time.perf_counter()
    graph = build_graph(cat, read_pair_geometries(p.colmap_db, id_of_name), opts.graph)
    ref_name = reg["reference"].iloc[0]
    ref = int(cat.set_index("image")["image_id"][ref_name])
    tree = shortest_path_tree(graph, ref)
    e = graph.edges
    edge_list = list(zip(e["image_id1"].astype(int), e["image_id2"].astype(int), strict=True))
    points = {finest: read_inlier_points(p.colmap_db, id_of_name, edge_list, finest=finest,
                                         max_per_pair=opts.refine.max_points_per_edge) for finest in (False, True)}
    load_s = time.perf_counter() - t
    sizes = {int(i): (float(w), float(h)) for i, w, h in zip(cat["image_id"], cat["width"], cat["height"],
                                                              strict=True)}
    start = {int(i): tree.H[graph.index.get_loc(i)] for i in graph.node_ids[tree.registered]}
    f_true = truth_focal(root)
    out = {"graph_and_points_s": round(load_s, 1), "images": len(start), "edges": len(points[False]),
           "focal_truth": f_true}
    for name in ("uniform_points", "held_at_truth", "finest_points"):
        finest = name == "finest_points"
        ro = dataclasses.replace(opts.refine, finest_points=finest)
        t = time.perf_counter()
        if name == "held_at_truth":
            rot = RotationRefineOptions(shared_focal=True, **ro.solver_options())
            h, rep = refine_rotations(start, ref, sizes, points[finest], rot, focal=f_true)
        else:
            h, rep = _refine_rotations(start, ref, sizes, points[finest], cat, ro)
        secs = time.perf_counter() - t
        tab = cat[["image_id", "image", "width", "height"]].copy()
        tab["registered"] = tab["image_id"].isin(h)
        hs = np.stack([h.get(int(i), np.full((3, 3), np.nan)) for i in tab["image_id"]]).reshape(-1, 9)
        tab[H_COLS] = hs
        tab["reference"] = ref_name
        err = registration_errors(tab, truth)
        s = session_errors(err)
        f = float(next(iter(rep.focal.values())))
        out[name] = {"seconds": round(secs, 1), "points": rep.n_points, "focal": f, "focal_offset": f / f_true - 1,
                     "residual_median_px": rep.after_median, "residual_p95_px": rep.after_p95,
                     "sessions": len(s), "sessions_within_2px": int(s["within"].sum()),
                     "fraction_within_2px": float(s["within"].mean()),
                     "median_error_px": float(np.nanmedian(err["error"])),
                     "p95_error_px": float(np.nanpercentile(err["error"].dropna(), 95)),
                     "max_error_px": float(err["error"].max())}
        r = out[name]
        print(f"  {name:>14}: focal {f:.3f} ({r['focal_offset'] * 1e4:+.2f}e-4), residual median "
              f"{r['residual_median_px']:.4f} px; {r['sessions_within_2px']}/{r['sessions']} sessions within 2 px, "
              f"median {r['median_error_px']:.3f} px, p95 {r['p95_error_px']:.3f} px ({secs:.0f} s)", flush=True)
    return out


def focal_scan(root: Path, sessions: int) -> dict:
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    from ptl_core.homography import apply_homography, from_table
    from ptl_core.registration.database import read_inlier_points

    p, reg, cat, truth, id_of_name = load(root)
    by_image = truth.set_index("image")
    sub = cat[cat["session"] < sessions]
    prim = sub[sub["is_primary"]].set_index("session")["image_id"]
    pairs = [tuple(sorted((int(prim[s]), int(i)))) for s, i in zip(sub["session"], sub["image_id"], strict=True)
             if s in prim.index and i != prim[s]]
    pts = read_inlier_points(p.colmap_db, id_of_name, pairs, max_per_pair=10**6)
    fine = read_inlier_points(p.colmap_db, id_of_name, pairs, max_per_pair=10**6, finest=True)
    image = cat.set_index("image_id")["image"]
    size = cat.set_index("image_id")[["width", "height"]].astype(float)
    f_true = truth_focal(root)
    parts = ("all", "finer_half", "coarser_half")  # each pair's matches split at its median keypoint scale
    costs, n_points, near = {k: np.zeros(len(OFFSETS)) for k in parts}, dict.fromkeys(parts, 0), []
    for (a, b), (pa, pb) in pts.items():
        h_ab = np.linalg.inv(from_table(by_image.loc[image[b]])) @ from_table(by_image.loc[image[a]])
        w, h = size.loc[a]
        k0 = _camera(f_true, w, h)
        r0 = np.linalg.inv(k0) @ h_ab @ k0
        rv0 = Rotation.from_matrix(r0 / np.cbrt(np.linalg.det(r0))).as_rotvec()
        res = np.linalg.norm(apply_homography(h_ab, pa) - pb, axis=1)
        ok = res < 3.0  # the truth's inliers: mismatches left out, so only the keypoints' positions speak
        near.append(res[ok])
        is_fine = (pa[:, None, :] == fine[(a, b)][0][None, :, :]).all(-1).any(1)  # the finer half's rows
        if ok.sum() < 40:
            continue
        for part, sel in (("all", ok), ("finer_half", ok & is_fine), ("coarser_half", ok & ~is_fine)):
            qa, qb = pa[sel], pb[sel]
            n_points[part] += len(qa)
            for k, off in enumerate(OFFSETS):
                kk = _camera(f_true * (1 + off), w, h)
                kinv = np.linalg.inv(kk)

                def fun(rv, kk=kk, kinv=kinv, qa=qa, qb=qb):
                    hh = kk @ Rotation.from_rotvec(rv).as_matrix() @ kinv
                    return np.r_[(apply_homography(hh, qa) - qb).ravel(),
                                 (apply_homography(np.linalg.inv(hh), qb) - qa).ravel()]

                costs[part][k] += float((least_squares(fun, rv0, method="lm").fun ** 2).sum())
    out = {"sessions": sessions, "pairs": len(pts), "focal_truth": f_true,
           "truth_residual_median_px": float(np.median(np.concatenate(near))) if near else None,
           "offsets": OFFSETS.tolist()}
    for part in parts:
        c_ = costs[part]
        k = int(np.argmin(c_))
        best = float(OFFSETS[k])
        if 0 < k < len(c_) - 1:  # the parabola through the minimum and its neighbours
            c = np.polyfit(OFFSETS[k - 1:k + 2], c_[k - 1:k + 2], 2)
            best = float(-c[1] / (2 * c[0]))
        rms = float(np.sqrt(c_.min() / (4 * max(n_points[part], 1))))
        out[part] = {"points": n_points[part], "costs": [round(float(v), 2) for v in c_],
                     "preferred_focal_offset": best, "rms_px": rms}
        print(f"  focal scan, {part}: {len(pts)} in-session pairs, {n_points[part]} points (rms {rms:.3f} px); "
              f"they prefer the focal {best * 1e4:+.2f}e-4 from the truth", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=10000, help="the size of the finished scale project")
    ap.add_argument("--work", type=Path, default=Path(os.environ.get("TMPDIR", "/tmp")) / "ptl_scale")
    ap.add_argument("--sessions", type=int, default=150, help="sessions of the focal scan")
    ap.add_argument("--no-refinement", action="store_true", help="only the focal scan")
    args = ap.parse_args()
    root = args.work / f"n{args.n}"
    print(f"=== focal bias at N ~ {args.n} ({root})")
    res = {"focal_scan": focal_scan(root, args.sessions)}
    if not args.no_refinement:
        res["refinement"] = refinement(root)
    res["machine"] = machine_info()
    old = read_results(OUT).get("focal_bias", {})
    write_results(OUT, {"focal_bias": {**old, str(args.n): res}}, merge=True)
    print(json.dumps({k: v for k, v in res.items() if k != "machine"})[:2000])


if __name__ == "__main__":
    main()
