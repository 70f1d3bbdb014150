"""The registration step: every image of a project into the reference image's pixel frame.

The pipeline, each step a small object with explicit options::

    features  FeatureOptions  SIFT into PROJECT/colmap.db, only for images not in it yet   (features.py)
    pairs     PairOptions     session-aware pair list, only pairs not tried yet             (pairs.py)
    matching  MatchOptions    pycolmap imported-pairs matcher + two-view verification       (features.py)
    graph     GraphOptions    homography edges, reference by closeness, shortest-path tree  (graph.py)
    strategy  graph | all-to-one | sequential                                               (strategies.py)
    refine    RefineOptions   joint least squares: rotations of one camera or free homographies
                                                                                  (bundle.py, refine.py)

Writes ``registration.parquet`` (one row per catalog image: image_id, image, session, is_primary, registered,
h0..h8 image pixels -> reference pixels in OpenCV convention, reference, hops, component, note) and
``graph/`` (nodes.parquet, edges.parquet, rejected.parquet, summary.txt). Bad input never stops the run:
missing files, undecodable images, images without features, duplicates, sessions that match nothing and
separate graph components are named in the ``note`` column and the summary, and the rest is registered.
A corrupt ``colmap.db`` is renamed aside (kept) and rebuilt.

Re-running after adding photos does only the new work (:func:`previous_run`): features for the new images,
matches for the selected pairs with at least one photo that an earlier run did not match (``graph/pairs.json``
records which, and with which pair settings; pairs between two earlier photos that the earlier run did not
select stay unmatched, so a shifted global pick does not add old-old pairs), the earlier reference is kept
(the canvas and every panorama stay in its frame). When the new images are at most ``local_refine_fraction``
of the earlier ones, the refinement is local: the earlier images keep their homographies exactly and only the
new ones are solved against the edges that touch them (as rotations under the earlier focal when the earlier
table came out of the rotation model, ``graph/refined.json`` records it), so only their sessions are stitched
again. Otherwise every image is refined, starting from the earlier homographies, and an earlier image whose
refined homography moved less than ``keep_within_px`` at its corners keeps its earlier one exactly, so
``ptl stitch`` finds its session up to date.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from ..distributed import Distributed
from ..homography import H_COLS, corner_distance
from ..options import require
from ..project import (
    Project,
    ProjectError,
    as_project,
    atomic_path,
    atomic_write_parquet,
    atomic_write_text,
    writes_project,
)
from .bundle import RotationRefineOptions, RotationRefineReport, refine_rotations
from .database import (
    database_images,
    keypoint_counts,
    read_inlier_points,
    read_pair_geometries,
    record_database_checked,
    set_aside_corrupt_database,
    tried_pairs,
)
from .features import (
    EXTRACTOR_LABELS,
    FeatureOptions,
    MatchOptions,
    colmap_names,
    extract_features,
    match_pairs,
)
from .graph import (
    AlignmentGraph,
    GraphOptions,
    TreeResult,
    build_graph,
    centrality_primaries,
    choose_reference,
    shortest_path_tree,
    tree_edge_mask,
)
from .graph_arrays import cached_layout
from .pairs import PairOptions, pair_fraction, pairs_for_baseline, pairs_for_sessions, sessions_from_time_gaps
from .refine import RefineOptions, RefineReport, refine_homographies
from .strategies import STRATEGIES, register_all_to_one, register_sequential

log = logging.getLogger(__name__)

REQUIRED_COLUMNS = ("image_id", "image")


@dataclass
class RegistrationOptions:
    """All registration settings; each step's own options object plus the strategy.

    Parameters
    ----------
    strategy : str
        ``graph`` (default), ``all-to-one`` or ``sequential``.
    primary_by_centrality : bool
        Choose each session's primary as its most central image (for unlabelled photo folders) instead of
        the catalog's ``is_primary``.
    session_gap_s : float
        Time gap that starts a new session when the catalog has no ``session`` column.
    min_keypoints : int
        Images with fewer SIFT keypoints are reported as featureless and not matched.
    out : path, optional
        Where to write the table (default PROJECT/registration.parquet; ``.csv`` accepted).
    distributed : Distributed, optional
        Run feature extraction and matching as tasks on a dask.distributed cluster
        (:mod:`ptl_core.distributed`); the database, the tables, graph and refinement stay in this process.
    keep_within_px : float
        On a re-run, an image registered before whose new homography lands its corners within this many
        reference pixels of the earlier one keeps the earlier one exactly (its session is then not stitched
        again); 0 keeps only identical results.
    local_refine_fraction : float
        On a re-run that adds at most this fraction of new images (to the ones registered before, with the
        same reference), the refinement is local: every earlier image keeps its homography exactly and only
        the new ones are solved, against the edges that touch them. A photo or a session added to a large
        project then costs seconds and only its own panorama is stitched again. 0 always refines every image
        jointly (``--refine-all``).
    layout : bool
        Also write the graph view's layout (``graph/layout.parquet``, :func:`cached_layout`), so that the view
        opens without computing it: at 10k photos that is most of its first open (11.7 s of 17.7 s). On a
        re-run that refines locally (a few photos added) the new photos are placed among the old ones, which
        keep their positions (``cached_layout(extend=True)``).
    """

    features: FeatureOptions = field(default_factory=FeatureOptions)
    matching: MatchOptions = field(default_factory=MatchOptions)
    pairs: PairOptions = field(default_factory=PairOptions)
    graph: GraphOptions = field(default_factory=GraphOptions)
    refine: RefineOptions = field(default_factory=RefineOptions)
    strategy: str = "graph"
    primary_by_centrality: bool = False
    session_gap_s: float = 3600.0
    min_keypoints: int = 20
    out: str | os.PathLike | None = None
    distributed: Distributed | None = None
    keep_within_px: float = 0.05
    local_refine_fraction: float = 0.1
    layout: bool = True

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first option with a bad value, here or in a step's own options."""
        require(self.strategy in STRATEGIES, self, "strategy", "one of " + ", ".join(STRATEGIES))
        require(self.session_gap_s > 0, self, "session_gap_s", "a positive number of seconds")
        require(self.min_keypoints >= 0, self, "min_keypoints", "a count >= 0")
        require(self.keep_within_px >= 0, self, "keep_within_px", "a distance >= 0 in pixels")
        require(self.local_refine_fraction >= 0, self, "local_refine_fraction", "a fraction >= 0")
        for step in (self.features, self.matching, self.pairs, self.graph, self.refine):
            step.validate()
        if self.distributed is not None:
            self.distributed.validate()


@dataclass
class RegistrationResult:
    """What :func:`register` computed and wrote."""

    table: pd.DataFrame
    graph: AlignmentGraph
    tree: TreeResult
    reference_image: str
    refinement: RefineReport | None
    timings: dict[str, float]
    counts: dict[str, float]
    problems: list[str]
    out_path: Path

    def summary(self) -> str:
        """A short text summary: images and sessions registered, components, pairs, time per stage."""
        t, c = self.table, self.counts
        sess_all = t["session"].nunique()
        sess_ok = t.loc[t["registered"], "session"].nunique()
        lines = [
            f"registered {int(t['registered'].sum())}/{len(t)} images and {sess_ok}/{sess_all} sessions "
            f"to {self.reference_image} ({c['strategy']})",
            f"graph: {len(self.graph.edges)} edges, {self.graph.n_components} components "
            f"(largest {int(self.graph.component_size.max()) if len(t) else 0} images)",
            f"pairs: {int(c['pairs_selected'])} selected ({c['pairs_fraction']:.2%} of all N(N-1)/2), "
            f"{int(c['pairs_matched'])} matched now; features extracted now for {int(c['extracted'])} images",
        ]
        if c.get("pairs_left_out_old"):
            lines.append(f"pairs: {int(c['pairs_left_out_old'])} selected pairs between two photos an earlier run "
                         "matched were left out (that run did not select them)")
        if c.get("refine_scope") == "local":
            lines.append(f"re-run: refined locally: {int(c['new_since_before'])} images registered for the first "
                         f"time were solved against {int(c['kept_from_before'])} earlier ones, which kept their "
                         "homographies exactly (`ptl register --refine-all` refines every image jointly)")
        elif "kept_from_before" in c:
            lines.append(f"re-run: {int(c['kept_from_before'])} images kept their earlier homography (moved < "
                         f"{c['keep_within_px']:g} px), {int(c['moved_since_before'])} moved (largest "
                         f"{c['largest_move_px']:.3f} px), {int(c['new_since_before'])} registered for the first "
                         "time")
        if self.refinement is not None and self.refinement.status == "ok":
            r = self.refinement
            scope = ", local" if r.scope == "local" else ""
            lines.append(f"refinement ({r.model} model{scope}): residual median "
                         f"{r.before_median:.3f} -> {r.after_median:.3f} px, "
                         f"p95 {r.before_p95:.3f} -> {r.after_p95:.3f} px over {r.n_points} points on "
                         f"{r.n_edges} edges ({len(r.dropped_edges)} edges dropped as inconsistent)")
        lines.append("time: " + ", ".join(f"{k} {v:.2f} s" for k, v in self.timings.items()))
        lines += [f"problem: {p}" for p in self.problems]
        return "\n".join(lines)


def _prepare_catalog(catalog: pd.DataFrame, options: RegistrationOptions, problems: list[str]) -> pd.DataFrame:
    missing = [c for c in REQUIRED_COLUMNS if c not in catalog]
    if missing:
        raise ValueError(f"catalog lacks the column(s) {', '.join(missing)}")
    cat = catalog.copy()
    if "session" not in cat:
        if "time" not in cat:
            raise ValueError("catalog has neither `session` nor `time`: cannot form sessions")
        cat["session"] = sessions_from_time_gaps(cat["time"], options.session_gap_s)
    if "is_primary" not in cat:
        order = cat.sort_values(["session", "time"] if "time" in cat else ["session"], kind="stable")
        cat["is_primary"] = False
        cat.loc[order.groupby("session").head(1).index, "is_primary"] = True
    for col in ("width", "height"):
        if col not in cat:
            raise ValueError(f"catalog lacks the column {col}")
    cat = cat.sort_values(["session", "image_id"], kind="stable").reset_index(drop=True)
    cat["session"] = cat["session"].astype("int64")
    cat["is_primary"] = cat["is_primary"].astype(bool)
    return cat


def _duplicates(cat: pd.DataFrame) -> dict[int, int]:
    """image_id -> image_id of the earlier identical image (same content hash, or the same file twice)."""
    key = cat["sha1"].where(cat["sha1"].astype(str) != "", cat["image"]) if "sha1" in cat else cat["image"]
    first = cat.groupby(key, sort=False)["image_id"].transform("first")
    dup = cat["image_id"] != first
    return dict(zip(cat.loc[dup, "image_id"].astype(int), first[dup].astype(int), strict=True))


@dataclass
class PreviousRun:
    """What an earlier registration of the project left that a re-run builds on (:func:`previous_run`)."""

    matched: set[int]                      # image_ids whose selected pairs were all matched
    homographies: dict[int, np.ndarray]    # image_id -> image -> reference pixels, registered images only
    reference: int | None                  # the earlier reference image_id
    refined: bool = False                  # that table's homographies came out of a refinement
    focal: float | None = None             # its shared focal length when that was the rotation model


PAIRS_STATE = "pairs.json"
REFINED_STATE = "refined.json"  # whether the table at "table" was refined (a local refinement builds on it)


def _pair_settings(options: RegistrationOptions) -> dict:
    po = options.pairs
    return {"session_window": po.session_window, "secondary_window": po.secondary_window,
            "global_primaries": po.global_primaries, "exhaustive": po.exhaustive, "strategy": options.strategy,
            "primary_by_centrality": options.primary_by_centrality}


def previous_run(project: Project, options: RegistrationOptions, cat: pd.DataFrame, out_path: Path) -> PreviousRun:
    """The earlier run's matched images (from ``graph/pairs.json``, only when its pair settings are the same as
    now) and homographies (from the table at ``out_path``, rows whose image still has the same image_id).

    Anything missing or unreadable counts as no earlier run: the run then does everything, as a first one.
    """
    matched: set[int] = set()
    state = project.graph_dir / PAIRS_STATE
    try:
        meta = json.loads(state.read_text())
        if meta.get("settings") == _pair_settings(options):
            matched = {int(i) for i in meta.get("image_ids", [])}
    except (OSError, ValueError, TypeError):
        pass
    homs: dict[int, np.ndarray] = {}
    reference = None
    try:
        prev = pd.read_csv(out_path) if out_path.suffix.lower() == ".csv" else pd.read_parquet(out_path)
    except Exception:  # noqa: BLE001 - no table, or one this run will overwrite anyway
        prev = None
    need = {"image_id", "image", "registered", "reference", *H_COLS}
    if prev is not None and need <= set(prev.columns) and len(prev):
        name_of = dict(zip(cat["image_id"].astype(int), cat["image"].astype(str), strict=True))
        prev = prev[[name_of.get(int(i)) == str(n) for i, n in zip(prev["image_id"], prev["image"], strict=True)]]
        ok = prev[prev["registered"].astype(bool) & prev[H_COLS].notna().all(axis=1)]
        ref_name = ok["reference"].mode()
        if len(ref_name):
            ok = ok[ok["reference"] == ref_name.iloc[0]]
            hit = ok.loc[ok["image"] == ref_name.iloc[0], "image_id"]
            if len(hit):
                reference = int(hit.iloc[0])
                homs = {int(i): h.reshape(3, 3) for i, h in zip(ok["image_id"], ok[H_COLS].to_numpy(np.float64),
                                                               strict=True)}
    refined, focal = False, None
    try:
        meta = json.loads((project.graph_dir / REFINED_STATE).read_text())
        refined = bool(meta.get("refined")) and meta.get("table") == str(out_path.resolve())
        if refined and meta.get("model") == "rotation" and meta.get("focal") is not None:
            focal = float(meta["focal"])
    except (OSError, ValueError, TypeError, AttributeError):
        pass
    return PreviousRun(matched=matched, homographies=homs, reference=reference, refined=refined, focal=focal)


def _warm_start(start: dict[int, np.ndarray], graph: AlignmentGraph, tree: TreeResult,
                before: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    """Start the refinement from the earlier result: earlier images at their earlier homography, new ones chained
    from their nearest tree ancestor that has one (``H_before[a] @ inv(H_tree[a]) @ H_tree[i]``)."""
    out: dict[int, np.ndarray] = {}
    parent = dict(zip(graph.node_ids.tolist(), tree.parent.tolist(), strict=True))
    for i, h in start.items():
        if i in before:
            out[i] = before[i]
            continue
        a = parent.get(i, -1)
        while a != -1 and a not in before:
            a = parent.get(a, -1)
        if a == -1 or a not in start:
            out[i] = h
            continue
        out[i] = before[a] @ np.linalg.inv(start[a]) @ h
        out[i] = out[i] / out[i][2, 2]
    return out


@writes_project("register")
def register(project: Project | str | os.PathLike, options: RegistrationOptions | None = None,
             catalog: pd.DataFrame | None = None) -> RegistrationResult:
    """Register every image of ``project`` to one reference image.

    Parameters
    ----------
    project : Project or path
    options : RegistrationOptions
    catalog : DataFrame, optional
        Use this instead of ``catalog.parquet`` (e.g. a subset chosen by the caller).

    Returns
    -------
    RegistrationResult
    """
    options = options or RegistrationOptions()
    options.validate()  # fields may have been set since the options were made: check before any work
    project = as_project(project)
    if options.distributed is not None:
        with options.distributed.connect() as pool:
            return _register(project, options, catalog, pool)
    return _register(project, options, catalog, None)


def _register(project: Project, options: RegistrationOptions, catalog: pd.DataFrame | None, pool,
              ) -> RegistrationResult:
    problems: list[str] = []
    timings: dict[str, float] = {}
    t_all = time.perf_counter()
    cat = _prepare_catalog(project.read("catalog") if catalog is None else catalog, options, problems)
    if cat.empty:
        raise ProjectError(f"{project.path('catalog')}: the catalog is empty, nothing to register; run "
                           "`ptl ingest` on a folder of photos first")
    notes = {int(i): "" for i in cat["image_id"]}

    dups = _duplicates(cat)
    by_id = cat.set_index("image_id")
    for d, orig in dups.items():
        notes[d] = f"duplicate of {by_id.loc[orig, 'image']}"
        problems.append(f"{by_id.loc[d, 'image']}: duplicate of {by_id.loc[orig, 'image']} (given its homography)")
    work = cat[~cat["image_id"].isin(list(dups))]

    # 1. features
    aside = set_aside_corrupt_database(project.colmap_db)
    if aside is not None:
        problems.append(f"{project.colmap_db.name} was corrupt: kept as {aside.name}, features re-extracted")
    t = time.perf_counter()
    ext = extract_features(project, work, options.features, extractor=pool.extract if pool else None)
    timings["extract"] = time.perf_counter() - t
    if ext.renamed:
        problems.append(f"{project.colmap_db.name} came from an earlier version: {ext.renamed} images renamed to "
                        "image-id names in place; features and matches kept, nothing extracted again")
    if ext.extractor_kept and ext.extracted:
        problems.append(f"{project.colmap_db.name} holds {EXTRACTOR_LABELS[ext.extractor_kept]}'s SIFT features: the "
                        f"{len(ext.extracted)} new images were extracted with it too, so that they match the "
                        f"earlier ones (move {project.colmap_db.name} aside to extract everything with "
                        f"{EXTRACTOR_LABELS[options.features.extractor]}'s)")
    for image_id, why in ext.skipped.items():
        notes[image_id] = why
        problems.append(why)
    names = colmap_names(work)
    n_kp = keypoint_counts(project.colmap_db) if project.colmap_db.exists() else {}
    usable = []
    for image_id in work["image_id"].astype(int):
        if image_id in ext.skipped:
            continue
        k = n_kp.get(names[image_id], 0)
        if k < options.min_keypoints:
            why = f"{by_id.loc[image_id, 'image']}: only {k} SIFT features (too dark or blank?)"
            notes[image_id] = why
            problems.append(why)
            continue
        usable.append(image_id)
    work_ok = work[work["image_id"].isin(usable)]
    id_of_name = {names[i]: int(i) for i in work_ok["image_id"]}

    # 2-3. pairs and matching
    t = time.perf_counter()
    matched = 0
    selected_total = 0

    def match(pairs: np.ndarray) -> None:
        nonlocal matched
        rep = match_pairs(project, [(names[a], names[b]) for a, b in pairs], options.matching,
                          matcher=pool.match if pool else None)
        matched += rep.matched

    if options.primary_by_centrality and not options.pairs.exhaustive:
        inside = pairs_for_sessions(work_ok, session_window=0, secondary_window=0, global_primaries=0)
        match(inside)
        g0 = build_graph(work_ok, read_pair_geometries(project.colmap_db, id_of_name), options.graph)
        best = centrality_primaries(g0, work_ok.set_index("image_id")["session"])
        chosen = set(best.values())
        work_ok = work_ok.assign(is_primary=work_ok["image_id"].isin(chosen))
        cat["is_primary"] = np.where(cat["image_id"].isin(work_ok["image_id"]), cat["image_id"].isin(chosen),
                                     cat["is_primary"])
    po = options.pairs
    pairs = pairs_for_sessions(work_ok, po.session_window, po.secondary_window, po.global_primaries, po.exhaustive)
    if options.strategy != "graph" and len(work_ok):
        pairs = np.unique(np.concatenate([pairs, pairs_for_baseline(work_ok, options.strategy)]), axis=0)
    selected_total = len(pairs)
    out_path = Path(options.out) if options.out else project.path("registration")
    before = previous_run(project, options, cat, out_path)
    left_out = 0
    # photos an earlier run with these settings matched, whose features are still the ones it matched (a
    # rebuilt or deleted database extracts them again, and then nothing counts as matched)
    earlier = before.matched - set(ext.extracted) if aside is None else set()
    if earlier and len(pairs):
        # that run matched every pair between two of them it needed; pairs it did not select (the global pick
        # moves as sessions are added) are not added now
        old = np.isin(pairs, np.fromiter(earlier, np.int64)).all(axis=1)
        left_out = int((old & ~_tried(project, names, pairs)).sum())
        pairs = pairs[~old]
    match(pairs)
    record_database_checked(project.colmap_db)  # the last write: the next run need not read all of it again
    atomic_write_text(project.graph_dir / PAIRS_STATE, _pairs_state(options, work_ok))
    timings["match"] = time.perf_counter() - t
    frac = pair_fraction(selected_total, len(work_ok))
    log.info("pairs: %d selected (%.2f%% of all %d), %d matched now", selected_total, 100 * frac,
             len(work_ok) * (len(work_ok) - 1) // 2, matched)

    # 4-6. graph, reference, strategy
    t = time.perf_counter()
    geoms = read_pair_geometries(project.colmap_db, id_of_name) if id_of_name else _no_pairs()
    graph = build_graph(cat, geoms, options.graph)
    if options.strategy == "graph":
        ref0 = before.reference
        if (options.graph.reference is None and ref0 is not None and ref0 in id_of_name.values()
                and graph.component[graph.index.get_loc(ref0)] == 0):
            reference = ref0  # the earlier frame stays, and with it the canvas and every panorama in it
        else:
            reference = choose_reference(graph, options.graph)
        tree = shortest_path_tree(graph, reference)
    elif options.strategy == "all-to-one":
        tree = register_all_to_one(graph)
    else:
        tree = register_sequential(graph)
    timings["graph"] = time.perf_counter() - t

    # 7. refinement
    refinement = None
    t = time.perf_counter()
    held = _local_refinement(graph, tree, before, options)
    if options.refine.enabled and tree.registered.sum() > 1:
        reg_ids = graph.node_ids[tree.registered]
        reg_set = set(reg_ids.tolist())
        e = graph.edges
        use = e["image_id1"].isin(reg_set) & e["image_id2"].isin(reg_set)
        if held is not None:  # only edges with a new image constrain what moves
            use &= ~(e["image_id1"].isin(held) & e["image_id2"].isin(held))
        pts = read_inlier_points(project.colmap_db, id_of_name,
                                 zip(e.loc[use, "image_id1"].astype(int), e.loc[use, "image_id2"].astype(int),
                                     strict=True), max_per_pair=options.refine.max_points_per_edge,
                                 finest=options.refine.finest_points)
        sizes = {int(i): (float(w), float(h)) for i, w, h in zip(cat["image_id"], cat["width"], cat["height"],
                                                                  strict=True)}
        start = {int(i): tree.H[graph.index.get_loc(i)] for i in reg_ids}
        if before.reference == tree.reference and before.homographies:
            start = _warm_start(start, graph, tree, before.homographies)
        model = options.refine.model
        refined = refinement = None
        if held is not None:
            refined, refinement = _refine_locally(start, tree.reference, sizes, pts, options.refine, held,
                                                  before.focal)
        elif model in ("auto", "rotation"):
            refined, refinement = _refine_rotations(start, tree.reference, sizes, pts, cat, options.refine)
            fits = refinement.status == "ok" and refinement.after_median <= options.refine.rotation_max_residual
            if model == "auto" and not fits:
                # not a rotating camera (e.g. a planar scene from moving positions): keep the better fit
                alt, alt_report = refine_homographies(start, tree.reference, sizes, pts, options.refine)
                if alt_report.status == "ok" and not (refinement.status == "ok"
                                                      and refinement.after_median <= alt_report.after_median):
                    refined, refinement = alt, alt_report
            elif isinstance(refinement, RotationRefineReport) and refinement.weak_images:
                problems.append(f"refinement kept the chained result of {len(refinement.weak_images)} weakly "
                                "connected images: " + ", ".join(str(i) for i in refinement.weak_images[:10]))
        else:
            refined, refinement = refine_homographies(start, tree.reference, sizes, pts, options.refine)
        refinement.model = "rotation" if isinstance(refinement, RotationRefineReport) else "homography"
        if held is not None:
            for i in held & set(refined):  # exactly as before, not a renormalised copy
                refined[i] = before.homographies[i]
        for i, h in refined.items():
            tree.H[graph.index.get_loc(i)] = h
        if refinement.dropped_edges:
            problems.append(f"refinement left out {len(refinement.dropped_edges)} inconsistent edges: " +
                            ", ".join(f"{a}-{b}" for a, b in refinement.dropped_edges[:10]))
    timings["solve"] = time.perf_counter() - t
    keep = _keep_earlier(cat, graph, tree, before, options.keep_within_px)
    if keep:
        keep["refine_scope"] = "local" if held is not None else "all"

    # duplicates take their original's result
    for d, orig in dups.items():
        k, o = graph.index.get_loc(d), graph.index.get_loc(orig)
        tree.H[k], tree.registered[k], tree.hops[k] = tree.H[o], tree.registered[o], tree.hops[o]

    ref_image = str(by_id.loc[tree.reference, "image"])
    table = _table(cat, graph, tree, ref_image, notes, problems)
    _write_table(table, out_path)
    _write_graph(project, graph, tree)
    if options.layout:
        t = time.perf_counter()
        try:
            # a re-run that refines locally (small by `local_refine_fraction`) only added photos and edges
            # that touch them: their nodes are placed among the old ones (laying out 10k photos again took
            # 14 s of such a run's 51)
            cached_layout(project, extend=held is not None, max_new_fraction=1.0)
        except Exception as exc:  # only a cache: the graph view computes it when it opens
            problems.append(f"{project.graph_dir / 'layout.parquet'}: the graph view's layout was not written "
                            f"({type(exc).__name__}: {exc}); the view computes it when it opens")
        timings["layout"] = time.perf_counter() - t
    atomic_write_text(project.graph_dir / REFINED_STATE, json.dumps(
        {"refined": refinement is not None and refinement.status == "ok", "table": str(out_path.resolve()),
         **_refined_focal(refinement)}) + "\n")
    # recorded again after this run's last read: pycolmap opens the file read-write and closing it changes its
    # mtime, so the refinement's reads made the record after matching stale, and the next run read the whole
    # file through (quick_check: 24 s of a 54 s re-run at 10k photos). This run holds the project's lock.
    record_database_checked(project.colmap_db)
    timings["total"] = time.perf_counter() - t_all
    counts = {"strategy": options.strategy, "pairs_selected": selected_total, "pairs_matched": matched,
              "pairs_fraction": frac, "extracted": len(ext.extracted), "images": len(cat),
              "pairs_left_out_old": left_out, **keep}
    if pool is not None:
        counts.update(tasks=pool.tasks, workers=pool.n_workers, bytes_moved=pool.bytes_moved,
                      driver_s=pool.driver_seconds)
    result = RegistrationResult(table=table, graph=graph, tree=tree, reference_image=ref_image,
                                refinement=refinement, timings=timings, counts=counts, problems=problems,
                                out_path=out_path)
    atomic_write_text(project.graph_dir / "summary.txt", result.summary() + "\n")
    return result


def _refine_rotations(start: dict[int, np.ndarray], reference: int, sizes: dict[int, tuple[float, float]],
                      pts: dict, cat: pd.DataFrame, options: RefineOptions):
    """The rotation-model bundle adjustment with the catalog's EXIF focal lengths as the start."""
    guess = {}
    by_id = cat.set_index("image_id")
    for i in start:
        f35 = float(by_id.loc[i, "focal_35mm"]) if "focal_35mm" in by_id else float("nan")
        if np.isfinite(f35) and f35 > 0:
            w, h = sizes[i]
            guess[i] = f35 / 36.0 * max(w, h)  # 35 mm film is 36 mm along its long side
    # one focal for all only when every image has the same size (one phone, one zoom, one orientation)
    shared = len({sizes[i] for i in start}) == 1
    # every setting the two models share (point budget, losses, edge dropping, rounds, tolerance)
    opts = RotationRefineOptions(shared_focal=shared, **options.solver_options())
    return refine_rotations(start, reference, sizes, pts, opts, focal_guess=guess or None)


def _refine_locally(start: dict[int, np.ndarray], reference: int, sizes: dict[int, tuple[float, float]],
                    pts: dict, options: RefineOptions, held: set[int], focal: float | None):
    """The new images solved against the earlier ones, which stay exactly where they were.

    When the earlier table came out of the rotation model with one focal length, the new images are solved as
    rotations under that focal (3 unknowns each: a night session with a few weak edges cannot bend them the
    way a free homography's 8 can); otherwise, or when rotations fit worse than ``rotation_max_residual``
    (``auto``), as free homographies.
    """
    rot = None
    if focal is not None and options.model in ("auto", "rotation") and len({sizes[i] for i in start}) == 1:
        opts = RotationRefineOptions(shared_focal=True, **options.solver_options())
        rot = refine_rotations(start, reference, sizes, pts, opts, fixed=held, focal=focal)
        rot[1].scope = "local"
        if options.model == "rotation" or (rot[1].status == "ok"
                                           and rot[1].after_median <= options.rotation_max_residual):
            return rot
    free = refine_homographies(start, reference, sizes, pts, options, fixed=held)
    free[1].scope = "local"
    if rot is not None and rot[1].status == "ok" and not rot[1].after_median > free[1].after_median:
        return rot
    return free


def _refined_focal(refinement: RefineReport | None) -> dict:
    """What ``refined.json`` records of the rotation model: the model and its one focal length (a local
    refinement's is the earlier one it held), so that a later local refinement solves rotations too."""
    if not isinstance(refinement, RotationRefineReport) or refinement.status != "ok":
        return {}
    focals = set(refinement.focal.values())
    return {"model": "rotation", "focal": focals.pop()} if len(focals) == 1 else {}


def _tried(project: Project, names: pd.Series, pairs: np.ndarray) -> np.ndarray:
    """Which image_id ``pairs`` already have a match entry in the database."""
    cid = database_images(project.colmap_db)
    done = tried_pairs(project.colmap_db)
    if not len(pairs) or not done:
        return np.zeros(len(pairs), bool)
    # vectorised: a Series lookup per pair took 3.7 s for the 61k pairs of a re-run at 10k photos
    col = names.map(cid).reindex(np.unique(pairs)).fillna(-1).astype(np.int64)
    i, j = col.loc[pairs[:, 0]].to_numpy(), col.loc[pairs[:, 1]].to_numpy()
    lo, hi = np.minimum(i, j), np.maximum(i, j)
    tried = np.array(list(done), dtype=np.int64).reshape(-1, 2)
    span = int(max(tried.max(), hi.max())) + 1
    return (lo >= 0) & np.isin(lo * span + hi, tried[:, 0] * span + tried[:, 1])


def _pairs_state(options: RegistrationOptions, work_ok: pd.DataFrame) -> str:
    return json.dumps({"settings": _pair_settings(options),
                       "image_ids": sorted(int(i) for i in work_ok["image_id"])}) + "\n"


def _keep_earlier(cat: pd.DataFrame, graph: AlignmentGraph, tree: TreeResult, before: PreviousRun,
                  tol: float) -> dict:
    """Give images registered before whose homography moved less than ``tol`` px at the corners their earlier
    one exactly (in ``tree.H``); counts for the summary, or {} on a first run / a changed reference."""
    if not before.homographies or before.reference != tree.reference:
        return {}
    sizes = cat.set_index("image_id")[["width", "height"]].astype(float)
    kept = moved = new = 0
    largest = 0.0
    for k in np.flatnonzero(tree.registered):
        i = int(graph.node_ids[k])
        h0 = before.homographies.get(i)
        if h0 is None:
            new += 1
            continue
        d = float(corner_distance(tree.H[k], h0, sizes.at[i, "width"], sizes.at[i, "height"]))
        largest = max(largest, d)
        if d < tol or i == tree.reference:
            tree.H[k] = h0
            kept += 1
        else:
            moved += 1
    return {"kept_from_before": kept, "moved_since_before": moved, "new_since_before": new,
            "largest_move_px": largest, "keep_within_px": tol}


def _local_refinement(graph: AlignmentGraph, tree: TreeResult, before: PreviousRun,
                      options: RegistrationOptions) -> set[int] | None:
    """The earlier images to hold fixed in a local refinement, or None for a joint one of every image.

    Local when this is a re-run in the same frame (same reference, the graph strategy) of a refined earlier
    table that registers some, but few, new images: at most ``options.local_refine_fraction`` of the earlier
    ones that are registered again. An earlier unrefined table (``--no-refine``), or a re-run with nothing
    new, is refined jointly.
    """
    if (not options.refine.enabled or options.local_refine_fraction <= 0 or options.strategy != "graph"
            or not before.homographies or not before.refined or before.reference != tree.reference):
        return None
    now = {int(i) for i in graph.node_ids[tree.registered]}
    old = now & set(before.homographies)
    new = now - old
    if not old or not new or len(new) > options.local_refine_fraction * len(old):
        return None
    return old


def _no_pairs() -> pd.DataFrame:
    return pd.DataFrame({"image_id1": pd.Series(dtype="int64"), "image_id2": pd.Series(dtype="int64"),
                         "config": pd.Series(dtype=str), "inliers": pd.Series(dtype="int64"),
                         "is_homography": pd.Series(dtype=bool), **{c: pd.Series(dtype=float) for c in H_COLS}})


def _table(cat: pd.DataFrame, graph: AlignmentGraph, tree: TreeResult, ref_image: str, notes: dict[int, str],
           problems: list[str]) -> pd.DataFrame:
    k = graph.index.get_indexer(cat["image_id"])
    h = tree.H[k].reshape(-1, 9)
    registered = tree.registered[k]
    ref_comp = graph.component[graph.index.get_loc(tree.reference)]
    table = pd.DataFrame({
        "image_id": cat["image_id"].astype("int64").to_numpy(),
        "image": cat["image"].astype(str).to_numpy(),
        "session": cat["session"].astype("int64").to_numpy(),
        "is_primary": cat["is_primary"].astype(bool).to_numpy(),
        "registered": registered.astype(bool),
    })
    for c, name in enumerate(H_COLS):
        table[name] = np.where(registered, h[:, c], np.nan)
    table["reference"] = ref_image
    table["hops"] = np.where(registered, tree.hops[k], -1).astype("int64")
    table["component"] = graph.component[k].astype("int64")
    table["note"] = [notes.get(int(i), "") for i in table["image_id"]]
    sizes = graph.component_size[k]
    for i in np.flatnonzero(~registered & (table["note"].to_numpy() == "")):
        if graph.component[k[i]] != ref_comp:
            table.loc[i, "note"] = (f"not connected to the reference (component {int(table.loc[i, 'component'])} "
                                    f"of {int(sizes[i])} images)")
        else:
            table.loc[i, "note"] = "no link this strategy can use"
    # one message per session that failed entirely
    for s, g in table.groupby("session"):
        if not g["registered"].any():
            problems.append(f"session {s} ({len(g)} images, e.g. {g['image'].iloc[0]}): not registered: "
                            f"{g['note'].iloc[0]}")
    return table


def _write_table(table: pd.DataFrame, path: Path) -> None:
    if path.suffix.lower() == ".csv":
        with atomic_path(path, suffix=".csv.tmp") as tmp:
            table.to_csv(tmp, index=False)
    else:
        atomic_write_parquet(table, path)


def _write_graph(project: Project, graph: AlignmentGraph, tree: TreeResult) -> None:
    g = project.graph_dir
    k = np.arange(len(graph.node_ids))
    nodes = pd.DataFrame({
        "image_id": graph.node_ids, "image": graph.nodes["image"].astype(str).to_numpy(),
        "session": graph.nodes["session"].astype("int64").to_numpy(),
        "is_primary": graph.nodes["is_primary"].astype(bool).to_numpy(),
        "registered": tree.registered, "component": graph.component.astype("int64"),
        "component_size": graph.component_size.astype("int64"), "hops": tree.hops[k],
        "parent": tree.parent, "degree": np.diff(graph.matrix.indptr),
        "is_reference": graph.node_ids == tree.reference,
    })
    edges = graph.edges.copy()
    edges["in_tree"] = tree_edge_mask(graph, tree)
    cols = ["image_id1", "image_id2", "inliers", "score", "length", "in_tree", *H_COLS]
    atomic_write_parquet(nodes, g / "nodes.parquet")
    atomic_write_parquet(edges[cols], g / "edges.parquet")
    atomic_write_parquet(graph.rejected, g / "rejected.parquet")
