"""Registration benchmark: accuracy of the three strategies with and without refinement, real panoramas
against ground truth, cost per stage, pair growth, a 10k-node graph, and an incremental re-run.
Prints and writes benchmarks/results/registration.json.

    PYTHONPATH=. python3 benchmarks/registration.py [--sessions 20] [--parts synthetic,adobe,cost,graph]

Parts:

synthetic
    ``ptl_core.synthetic`` presets ``demo`` and ``hard`` (night, snow, construction, exposure swings), ingested
    with ``ptl_core.catalog.ingest``. For each strategy (graph, all-to-one, sequential), with and without
    refinement: % of sessions whose every image lands within 2 px of truth (largest corner error in reference
    pixels; an unregistered image fails its session), median / p95 error over registered images, and drift
    (error against the session's distance from the reference session). On ``demo`` the graph run is done
    incrementally: the last 5 sessions are added to a registered project and the counts of re-extracted
    images and newly matched pairs are printed.
adobe
    The Adobe panoramas (../shared/data/adobe_panoramas) at 1024 px: every truth pair ``HaatoBB`` compared with
    the registration's ``H_b^-1 H_a`` over the overlap (median error in pixels of image b), and the chained
    truth (consecutive files aa -> aa-1 -> ... -> reference) compared with ``H_a`` in the reference frame.
cost
    Seconds per image by stage (from the synthetic and Adobe runs); pairs per image for 100..800 images.
graph
    Graph stage (build, closeness reference, tree) and the joint refinement on synthetic graphs (exact
    homographies plus noise, correspondences with 0.5 px noise), up to 10k nodes.
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import shutil
import time
from pathlib import Path

import numpy as np
import pandas as pd
from _common import REPO as ROOT
from _common import RESULTS_DIR, machine_info, write_results

from ptl_core.homography import H_COLS, apply_homography, from_table
from ptl_core.project import Project
from ptl_core.registration import (
    FeatureOptions,
    MatchOptions,
    RefineOptions,
    RegistrationOptions,
    refine_homographies,
    register,
)
from ptl_core.registration.graph import build_graph, choose_reference, shortest_path_tree
from ptl_core.registration.pairs import pair_fraction, pairs_for_sessions
from ptl_core.synthetic.truth import corner_errors, registration_errors, session_errors
from tests.registration.test_registration_adobe import adobe_catalog

RESULTS = RESULTS_DIR / "registration.json"
SHARED = Path(os.environ.get("PTL_SHARED_DATA", ROOT.parent / "shared" / "data"))
WORK = Path(os.environ.get("PTL_BENCH_DIR", "/tmp/ptl_bench_registration"))


def summarise(t: pd.DataFrame) -> dict:
    """Sessions within 2 px, images registered, error median / p95 and drift, from :func:`registration_errors`."""
    per_session = session_errors(t)["within"]
    reg = t[np.isfinite(t["error"])]
    dist = (t["truth_session"] - t["ref_session"]).abs()
    drift = reg.assign(d=dist[reg.index]).groupby("d")["error"].median()
    slope = float(np.polyfit(drift.index.to_numpy(float), drift.to_numpy(), 1)[0]) if len(drift) > 2 else None
    return {
        "sessions_within_2px_pct": round(100 * float(per_session.mean()), 2),
        "images_registered_pct": round(100 * float(t["registered"].mean()), 2),
        "median_px": round(float(reg["error"].median()), 3) if len(reg) else None,
        "p95_px": round(float(reg["error"].quantile(0.95)), 3) if len(reg) else None,
        "drift_px_per_session": None if slope is None else round(slope, 4),
        "drift_median_px_by_session_distance": {int(k): round(float(v), 3) for k, v in drift.items()},
    }


def run_synthetic(preset: str, n_sessions: int, max_image_size: int, max_features: int, log: dict) -> dict:
    from ptl_core import synthetic
    from ptl_core.catalog import ingest

    data = synthetic.generate(WORK / f"synth_{preset}_{n_sessions}", preset, n_sessions=n_sessions)
    truth = synthetic.load_truth(data)
    proj_dir = WORK / f"project_{preset}_{n_sessions}_{max_image_size}_{max_features}"
    if proj_dir.exists():  # a fresh project each run, so the incremental counts and stage costs are real
        shutil.rmtree(proj_dir)
    ingest(data / "images", proj_dir)
    project = Project(proj_dir)
    catalog = project.read("catalog")
    # sessions and primaries as the generator made them (the catalog's own time-gap sessions are ingest's
    # business; the accuracy metric needs the truth's)
    lab = truth.set_index("image")
    catalog["session"] = catalog["image"].map(lab["session"]).astype("int64")
    catalog["is_primary"] = catalog["image"].map(lab["is_primary"]).astype(bool)
    project.write("catalog", catalog)
    out = {"images": len(catalog), "sessions": int(catalog["session"].nunique()), "runs": {}}

    def options(strategy: str, refine: bool) -> RegistrationOptions:
        opt = RegistrationOptions(features=FeatureOptions(max_image_size=max_image_size, max_features=max_features),
                                  strategy=strategy)
        opt.refine.enabled = refine
        return opt

    if preset == "demo":  # incremental: register all but the last 5 sessions, then add them
        last = sorted(catalog["session"].unique())[-5:]
        first = catalog[~catalog["session"].isin(last)]
        r0 = register(project, options("graph", True), catalog=first)
        r1 = register(project, options("graph", True))
        out["incremental"] = {
            "first_images": len(first), "first_extracted": r0.counts["extracted"],
            "first_pairs_matched": r0.counts["pairs_matched"], "added_sessions": 5,
            "added_images": len(catalog) - len(first), "re_extracted": r1.counts["extracted"],
            "pairs_matched_after_adding": r1.counts["pairs_matched"],
            "pairs_selected_after_adding": r1.counts["pairs_selected"],
            "seconds_first": round(r0.timings["total"], 2), "seconds_update": round(r1.timings["total"], 2),
        }
        print(f"[{preset}] incremental: first {len(first)} images extracted {r0.counts['extracted']}, "
              f"matched {r0.counts['pairs_matched']} pairs; +5 sessions ({len(catalog) - len(first)} images): "
              f"extracted {r1.counts['extracted']}, matched {r1.counts['pairs_matched']} new pairs "
              f"of {r1.counts['pairs_selected']} selected", flush=True)
        log["stage_runs"].append({"set": f"synthetic-{preset}", "images": len(first), **r0.timings})
    for strategy in ("graph", "all-to-one", "sequential"):
        for refine in (False, True):
            r = register(project, options(strategy, refine))
            if strategy == "graph" and not refine and preset != "demo":  # the run that extracts and matches
                log["stage_runs"].append({"set": f"synthetic-{preset}", "images": len(catalog), **r.timings})
            s = summarise(registration_errors(r.table, truth, sizes=catalog))
            s["seconds_total"] = round(r.timings["total"], 2)
            s["seconds_solve"] = round(r.timings["solve"], 2)
            if r.refinement is not None:
                s["refine_residual_px"] = [round(r.refinement.before_median, 3), round(r.refinement.after_median, 3)]
            key = f"{strategy}{'+refine' if refine else ''}"
            out["runs"][key] = s
            out["pairs_selected"] = r.counts["pairs_selected"]
            out["pairs_fraction"] = r.counts["pairs_fraction"]
            print(f"[{preset}] {key:20s} sessions<2px {s['sessions_within_2px_pct']:6.2f}%  "
                  f"registered {s['images_registered_pct']:6.2f}%  median {s['median_px']} px  "
                  f"p95 {s['p95_px']} px  drift {s['drift_px_per_session']} px/session", flush=True)
    return out


# -- Adobe ------------------------------------------------------------------------------------------------
def adobe_errors(folder: Path, table: pd.DataFrame, cat: pd.DataFrame) -> dict:
    ok = table[table["registered"]]
    hs = dict(zip(ok["image_id"].astype(int), from_table(ok), strict=True))
    size = cat.set_index("image_id")[["width", "height"]]
    truth = {}
    for f in sorted(folder.glob("H*to*.txt")):
        a, b = (int(v) for v in re.findall(r"\d+", f.name))
        truth[(a, b)] = np.loadtxt(f)
    pair_err = []
    for (a, b), h_true in truth.items():
        if a not in hs or b not in hs:
            continue
        w, h = size.loc[a]
        gx, gy = np.meshgrid(np.linspace(0, w - 1, 33), np.linspace(0, h - 1, 25))
        pts = np.c_[gx.ravel(), gy.ravel()]
        q = apply_homography(h_true, pts)
        wb, hb = size.loc[b]
        inside = (q[:, 0] >= 0) & (q[:, 0] <= wb - 1) & (q[:, 1] >= 0) & (q[:, 1] <= hb - 1)
        e = apply_homography(np.linalg.inv(hs[b]) @ hs[a], pts)
        pair_err.append(float(np.median(np.linalg.norm(e - q, axis=1)[inside])))
    # chained truth along consecutive files towards the reference, compared over the image's own grid
    ref = int(table.loc[table["hops"] == 0, "image_id"].iloc[0])
    chain_err = []
    for a in hs:
        if a == ref:
            continue
        h_chain, cur, ok = np.eye(3), a, True
        while cur != ref:
            nxt = cur - 1 if cur > ref else cur + 1
            if (cur, nxt) in truth:
                step = truth[(cur, nxt)]
            elif (nxt, cur) in truth:
                step = np.linalg.inv(truth[(nxt, cur)])
            else:
                ok = False
                break
            h_chain, cur = step @ h_chain, nxt
        if not ok:
            continue
        w, h = size.loc[a]
        gx, gy = np.meshgrid(np.linspace(0, w - 1, 9), np.linspace(0, h - 1, 7))
        pts = np.c_[gx.ravel(), gy.ravel()]
        # round trip into the reference and back with the estimate: error in image a's own pixels
        chain_err.append(float(np.median(np.linalg.norm(apply_homography(np.linalg.inv(hs[a]) @ h_chain, pts) - pts,
                                                        axis=1))))
    return {"pair_median_px": round(float(np.median(pair_err)), 3) if pair_err else None,
            "pair_p90_px": round(float(np.percentile(pair_err, 90)), 3) if pair_err else None,
            "chained_truth_median_px": round(float(np.median(chain_err)), 3) if chain_err else None,
            "truth_pairs": len(pair_err)}


def run_adobe(max_image_size: int, max_features: int, sets: list[str], log: dict,
              matching: MatchOptions | None = None, extractor: str = FeatureOptions.extractor) -> dict:
    out = {}
    base = SHARED / "adobe_panoramas"
    if not base.exists():
        print(f"adobe: {base} not found, skipped")
        return {"skipped": f"{base} not found"}
    for name in sets:
        folder = base / name
        cat = adobe_catalog(folder)
        proj_dir = WORK / f"adobe_{name}_{max_image_size}_{max_features}"
        if proj_dir.exists():  # fresh, so the stage costs include extraction and matching
            shutil.rmtree(proj_dir)
        project = Project.create(proj_dir, folder)
        project.write("catalog", cat)
        res = {"images": len(cat)}
        for refine in (False, True):
            opt = RegistrationOptions(features=FeatureOptions(max_image_size=max_image_size,
                                                              max_features=max_features, extractor=extractor),
                                      matching=matching or MatchOptions())
            opt.pairs.exhaustive = True
            opt.refine.enabled = refine
            r = register(project, opt)
            if not refine:
                log["stage_runs"].append({"set": f"adobe-{name}", "images": len(cat), **r.timings})
            e = adobe_errors(folder, r.table, cat)
            e["registered"] = int(r.table["registered"].sum())
            res["refine" if refine else "chain"] = e
        out[name] = res
        print(f"[adobe {name}] {len(cat)} images, registered {res['refine']['registered']}: truth-pair median "
              f"{res['chain']['pair_median_px']} px chained -> {res['refine']['pair_median_px']} px refined; "
              f"vs chained truth {res['chain']['chained_truth_median_px']} -> "
              f"{res['refine']['chained_truth_median_px']} px", flush=True)
    return out


ADOBE_SETS = ("carmel", "fishbowl", "goldengate", "halfdome", "hotel", "office", "yard")


def adobe_by_setting(settings: dict[str, dict]) -> dict:
    """:func:`run_adobe` on every set (1024 px, 4096 features) once per named setting (its keyword arguments),
    with the extraction and matching seconds summed over the sets."""
    out = {}
    for name, kwargs in settings.items():
        log = {"stage_runs": []}
        res = run_adobe(1024, 4096, list(ADOBE_SETS), log, **kwargs)
        for stage in ("extract", "match"):
            res[f"{stage}_s"] = round(sum(r.get(stage, 0.0) for r in log["stage_runs"]), 2)
        out[name] = res
        print(f"adobe {name}: extract {res['extract_s']} s, match {res['match_s']} s", flush=True)
    return out


# -- cost ----------------------------------------------------------------------------------------------
def pair_growth() -> dict:
    rng = np.random.default_rng(0)
    out = {}
    for n in (100, 200, 400, 800, 10000):
        rows, s = [], 0
        while len(rows) < n:
            k = int(rng.integers(1, 6))  # 1 primary + 0..4 secondaries, like the synthetic generator
            rows += [{"image_id": len(rows) + j, "session": s, "is_primary": j == 0} for j in range(k)]
            s += 1
        cat = pd.DataFrame(rows[:n])
        t = time.perf_counter()
        p = pairs_for_sessions(cat)
        out[n] = {"pairs": len(p), "pairs_per_image": round(len(p) / n, 2),
                  "fraction_of_all": round(pair_fraction(len(p), n), 5), "seconds": round(time.perf_counter() - t, 3)}
        print(f"pairs: {n:6d} images -> {len(p):8d} pairs, {len(p) / n:6.2f} per image, "
              f"{100 * pair_fraction(len(p), n):.3f}% of all", flush=True)
    return out


def stage_costs(log: dict) -> dict:
    out = {}
    for run in log["stage_runs"]:
        n = run["images"]
        out[run["set"]] = {k: round(v / n, 4) for k, v in run.items() if k not in ("set", "images")}
        out[run["set"]]["images"] = n
        print(f"cost {run['set']:20s} s/image: " + ", ".join(f"{k} {v / n:.3f}" for k, v in run.items()
                                                             if k not in ("set", "images")), flush=True)
    return out


# -- big synthetic graphs -------------------------------------------------------------------------------
def _graph_case(n_images: int, rng: np.random.Generator) -> tuple[pd.DataFrame, pd.DataFrame, dict]:
    rows, s = [], 0
    while len(rows) < n_images:
        k = int(rng.integers(1, 6))
        rows += [{"image_id": len(rows) + j, "image": f"{len(rows) + j}.jpg", "session": s, "is_primary": j == 0,
                  "width": 640, "height": 480} for j in range(k)]
        s += 1
    nodes = pd.DataFrame(rows[:n_images])
    truth = {}
    for i in range(n_images):
        a = rng.normal(0, 0.05)
        truth[i] = np.array([[np.cos(a), -np.sin(a), rng.normal(0, 80)], [np.sin(a), np.cos(a), rng.normal(0, 60)],
                             [rng.normal(0, 5e-5), rng.normal(0, 5e-5), 1.0]])
    pairs = pairs_for_sessions(nodes)
    hs = []
    for a, b in pairs:
        h = np.linalg.inv(truth[b]) @ truth[a]
        noise = np.eye(3)
        noise[:2, 2] = rng.normal(0, 0.3, 2)
        h = noise @ h
        hs.append((h / h[2, 2]).ravel())
    edges = pd.DataFrame(np.asarray(hs), columns=H_COLS)
    edges.insert(0, "image_id1", pairs[:, 0])
    edges.insert(1, "image_id2", pairs[:, 1])
    edges.insert(2, "inliers", rng.integers(30, 500, len(pairs)))
    return nodes, edges, truth


def run_graph(sizes: list[int], refine_sizes: list[int]) -> dict:
    rng = np.random.default_rng(1)
    out = {}
    for n in sizes:
        nodes, edges, truth = _graph_case(n, rng)
        t0 = time.perf_counter()
        g = build_graph(nodes, edges)
        t1 = time.perf_counter()
        ref = choose_reference(g)
        t2 = time.perf_counter()
        tree = shortest_path_tree(g, ref)
        t3 = time.perf_counter()
        res = {"nodes": n, "edges": len(g.edges), "build_s": round(t1 - t0, 3), "reference_s": round(t2 - t1, 3),
               "tree_s": round(t3 - t2, 3), "total_s": round(t3 - t0, 3), "registered": int(tree.registered.sum())}
        if n in refine_sizes:
            # correspondences: 30 per edge, 0.5 px noise, subsample of the edges for the solve
            pts = {}
            for a, b in zip(g.edges["image_id1"], g.edges["image_id2"], strict=True):
                p = rng.uniform([0, 0], [639, 479], (30, 2))
                q = apply_homography(np.linalg.inv(truth[b]) @ truth[a], p) + rng.normal(0, 0.5, (30, 2))
                pts[(int(a), int(b))] = (p, q)
            start = {int(i): tree.H[k] for k, i in enumerate(g.node_ids)}
            t4 = time.perf_counter()
            refined, rep = refine_homographies(start, ref, {i: (640.0, 480.0) for i in start}, pts, RefineOptions())
            t5 = time.perf_counter()
            h_ref = truth[ref]

            def err(hs: dict, h_ref: np.ndarray = h_ref, truth: dict = truth) -> float:
                h_true = {i: np.linalg.inv(h_ref) @ truth[i] for i in hs}
                return float(corner_errors(hs, h_true, dict.fromkeys(hs, (640.0, 480.0))).median())

            res.update({"refine_s": round(t5 - t4, 2), "refine_points": rep.n_points,
                        "chain_corner_median_px": round(err(start), 3),
                        "refined_corner_median_px": round(err(refined), 3),
                        "residual_px": [round(rep.before_median, 3), round(rep.after_median, 3)]})
        out[n] = res
        extra = (f", refine {res['refine_s']} s (corner median {res['chain_corner_median_px']} -> "
                 f"{res['refined_corner_median_px']} px)") if "refine_s" in res else ""
        print(f"graph {n:6d} nodes {len(g.edges):7d} edges: build {res['build_s']} s, reference "
              f"{res['reference_s']} s, tree {res['tree_s']} s{extra}", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=20, help="sessions per synthetic preset (default 20)")
    ap.add_argument("--max-image-size", type=int, default=1024)
    ap.add_argument("--max-features", type=int, default=4096)
    ap.add_argument("--parts", default="synthetic,adobe,cost,graph")
    ap.add_argument("--adobe-sets", default="carmel,fishbowl,goldengate,halfdome,hotel,office,yard")
    ap.add_argument("--graph-sizes", default="1000,10000")
    ap.add_argument("--refine-sizes", default="1000,2000")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    parts = args.parts.split(",")
    WORK.mkdir(parents=True, exist_ok=True)
    log = {"stage_runs": []}
    result = {"machine": machine_info(),
              "max_image_size": args.max_image_size, "max_features": args.max_features,
              "synthetic_sessions": args.sessions}
    t0 = time.perf_counter()

    def save() -> None:  # after every part, so an interrupted run keeps what it measured
        result["seconds"] = round(time.perf_counter() - t0, 1)
        result["machine"]["load_average_at_end"] = os.getloadavg()[0]
        write_results(RESULTS, result, merge=True)

    if "synthetic" in parts:
        result["synthetic"] = {p: run_synthetic(p, args.sessions, args.max_image_size, args.max_features, log)
                               for p in ("demo", "hard")}
        save()
    if "adobe" in parts:
        result["adobe"] = run_adobe(args.max_image_size, args.max_features, args.adobe_sets.split(","), log)
        save()
    if "cost" in parts:
        result["pairs_growth"] = pair_growth()
        if log["stage_runs"]:
            result["seconds_per_image"] = stage_costs(log)
        save()
    if "graph" in parts:
        sizes = [int(v) for v in args.graph_sizes.split(",")]
        refine = [int(v) for v in args.refine_sizes.split(",")]
        result["graph"] = run_graph(sorted(set(sizes + refine)), refine)
        save()


if __name__ == "__main__":
    main()
