"""Re-running registration and stitching after adding one session: only the new work, the same result.

A small synthetic time-lapse (``test_registration.make_timelapse``, 7 sessions of 3 photos) is registered and
stitched without one session, then again with it. Appending the last session (``local_runs``) keeps the global
pick of hub primaries, so the re-run matches exactly the selected pairs with a new photo. Inserting an older
session (``runs``: session 3, photos found later) shifts the ranks after it, and with narrow settings
(``global_primaries=3`` over 6 then 7 sessions) the pick moves: from scratch it would match pairs between two
earlier photos that the first run did not select. The re-run leaves those out, so it is compared with a
from-scratch registration of the same photos and the same matches (a from-scratch run that also matched the
left-out pairs has those extra edges: measured here up to 0.23 px apart at the corners).
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pandas as pd
import pytest

from ptl_core.homography import H_COLS, corner_distance
from ptl_core.registration import GraphOptions, PairOptions, database, load_graph, register
from ptl_core.registration.database import database_images, tried_pairs
from ptl_core.registration.pairs import pairs_for_sessions
from ptl_core.stitch import Stitcher, panorama_table

from .test_registration import VIEW_H, VIEW_W, corner_errors, make_timelapse, new_project, small_options

PAIRS = {"session_window": 1, "secondary_window": 1, "global_primaries": 3}
NEW = 3  # the session `runs` inserts


def options(**kw):
    return small_options(pairs=PairOptions(**PAIRS), **kw)


def homographies(table: pd.DataFrame) -> dict[int, np.ndarray]:
    ok = table[table["registered"]]
    return {int(i): h.reshape(3, 3) for i, h in zip(ok["image_id"], ok[H_COLS].to_numpy(float), strict=True)}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The first run (every session but 3, registered and stitched), the re-run with session 3, what changed."""
    folder = tmp_path_factory.mktemp("incremental") / "images"
    cat, truth = make_timelapse(folder, n_sessions=7, per_session=3, seed=4)
    first = cat[cat["session"] != NEW]
    p = new_project(tmp_path_factory.mktemp("inc"), folder, first)
    r1 = register(p, options())
    stitcher = Stitcher(max_image_size=VIEW_W)
    s1 = stitcher.run(p, progress=False)
    cids_before, tried_before = database_images(p.colmap_db), tried_pairs(p.colmap_db)
    p.write("catalog", cat)
    r2 = register(p, options())
    s2 = stitcher.run(p, progress=False)
    cids, tried = database_images(p.colmap_db), tried_pairs(p.colmap_db)
    # the same photos and matches registered from scratch (no earlier table: chained start, nothing kept), in the
    # re-run's frame; with no pairs of its own to select it matches nothing, so its graph is the re-run's
    scratch = new_project(tmp_path_factory.mktemp("scratch"), folder, cat)
    shutil.copy(p.colmap_db, scratch.colmap_db)
    r0 = register(scratch, small_options(pairs=PairOptions(0, 0, 0),
                                         graph=GraphOptions(reference=r2.reference_image)))
    return {"cat": cat, "first": first, "earlier": sorted(set(first["session"])), "project": p, "r1": r1,
            "r2": r2, "r0": r0, "s1": s1, "s2": s2, "new_cids": {cids[n] for n in set(cids) - set(cids_before)},
            "fresh": tried - tried_before}


def test_inserting_an_older_session_moves_the_global_pick(runs):
    # the premise: from scratch, the selection for all sessions has old-old pairs the first run did not select
    old = set(runs["first"]["image_id"])
    before = {tuple(p) for p in pairs_for_sessions(runs["first"], **PAIRS).tolist()}
    now = {tuple(p) for p in pairs_for_sessions(runs["cat"], **PAIRS).tolist()}
    assert {p for p in now if p[0] in old and p[1] in old} - before


def test_rerun_matches_only_pairs_with_a_new_photo(runs):
    r2, new_cids = runs["r2"], runs["new_cids"]
    assert r2.counts["extracted"] == 3 and len(new_cids) == 3
    assert runs["fresh"] and all(i in new_cids or j in new_cids for i, j in runs["fresh"])
    assert r2.counts["pairs_matched"] == len(runs["fresh"])
    assert r2.counts["pairs_left_out_old"] > 0 and "were left out" in r2.summary()
    assert r2.reference_image == runs["r1"].reference_image  # the frame (and the canvas) stays
    assert r2.table["registered"].all()


def test_rerun_keeps_earlier_homographies_and_restitches_only_what_moved(runs):
    r1, r2, s2 = runs["r1"], runs["r2"], runs["s2"]
    h1, h2 = homographies(r1.table), homographies(r2.table)
    moved = {int(s) for i, s in zip(r2.table["image_id"], r2.table["session"], strict=True)
             if int(i) in h1 and not np.array_equal(h1[int(i)], h2[int(i)])}
    assert r2.counts["kept_from_before"] + r2.counts["moved_since_before"] == len(h1)
    assert r2.counts["new_since_before"] == 3 and "re-run:" in r2.summary()
    assert sorted(runs["s1"].stitched) == runs["earlier"]
    assert sorted(s2.stitched) == sorted({NEW} | moved)
    assert sorted(s2.up_to_date) == sorted(set(runs["earlier"]) - moved)
    # an older session inserted between two others joins them anew, and the joint refinement moves them all a
    # little (the appended session of `local_runs` moves none); what moved is re-stitched, the rest is not
    assert 0.05 <= r2.counts["largest_move_px"] < 1.0, r2.counts
    assert list(panorama_table(runs["project"])["session"]) == sorted(set(runs["cat"]["session"]))  # nothing lost


def test_rerun_is_within_tolerance_of_a_from_scratch_run(runs):
    r2, r0 = runs["r2"], runs["r0"]
    assert r0.reference_image == r2.reference_image and r0.counts["pairs_matched"] == 0
    assert r0.counts["extracted"] == 0 and "kept_from_before" not in r0.counts
    h0, h2 = homographies(r0.table), homographies(r2.table)
    assert set(h0) == set(h2)
    ids = sorted(h0)
    d = corner_distance(np.stack([h2[i] for i in ids]), np.stack([h0[i] for i in ids]), VIEW_W, VIEW_H)
    assert d.max() < 0.05, dict(zip(ids, np.round(d, 4), strict=True))
    # and the same run on the same catalog again changes nothing at all
    again = register(runs["project"], options())
    assert again.counts["pairs_matched"] == 0 and again.counts["moved_since_before"] == 0
    assert all(np.array_equal(h2[i], h) for i, h in homographies(again.table).items())


@pytest.fixture(scope="module")
def local_runs(tmp_path_factory, runs):
    """Sessions 0-5, then the last one appended, with a local refinement (up to all of the earlier count new)."""
    folder = tmp_path_factory.mktemp("incremental_local") / "images"
    cat, truth = make_timelapse(folder, n_sessions=7, per_session=3, seed=4)
    last = int(cat["session"].max())
    first = cat[cat["session"] < last]
    p = new_project(tmp_path_factory.mktemp("local"), folder, first)
    r1 = register(p, options())
    layout1 = pd.read_parquet(p.graph_dir / "layout.parquet")
    stitcher = Stitcher(max_image_size=VIEW_W)
    stitcher.run(p, progress=False)
    p.write("catalog", cat)
    r2 = register(p, options(local_refine_fraction=1.0))
    s2 = stitcher.run(p, progress=False)
    return {"cat": cat, "first": first, "last": last, "truth": truth, "r1": r1, "r2": r2, "s2": s2, "project": p,
            "layout1": layout1}


def test_appending_a_session_matches_exactly_the_selected_pairs_with_a_new_photo(local_runs):
    # the hub pick is stable under appending: no earlier pair is selected anew, none is left out
    r2, old = local_runs["r2"], set(local_runs["first"]["image_id"])
    with_new = [p for p in pairs_for_sessions(local_runs["cat"], **PAIRS).tolist() if not set(p) <= old]
    assert r2.counts["pairs_left_out_old"] == 0 and "were left out" not in r2.summary()
    assert r2.counts["extracted"] == 3 and r2.counts["pairs_matched"] == len(with_new) > 0


def test_local_refinement_holds_earlier_images_and_restitches_only_the_new_session(local_runs, runs):
    r1, r2, s2 = local_runs["r1"], local_runs["r2"], local_runs["s2"]
    h1, h2 = homographies(r1.table), homographies(r2.table)
    assert r2.counts["refine_scope"] == "local" and r2.refinement.scope == "local"
    # the joint run wrote the graph view's layout; the small re-run placed the new photos in it, the old ones
    # where they were (laying out again took 14 s of 51 at 10k)
    assert "layout" in r1.timings and "layout" in r2.timings
    # the run's record of the database it left holds after its last read: the next run need not read it through
    db = local_runs["project"].colmap_db
    assert database._stamp(db) == database._recorded_stamp(db) is not None
    layout1 = local_runs["layout1"].set_index("image_id")
    layout2 = pd.read_parquet(local_runs["project"].graph_dir / "layout.parquet").set_index("image_id")
    assert len(layout2) == len(layout1) + 3 and layout2["graph_key"].nunique() == 1
    assert layout2.loc[layout1.index, ["x", "y"]].equals(layout1[["x", "y"]])
    assert layout2["graph_key"].iloc[0] == load_graph(local_runs["project"]).key()
    assert r2.counts["kept_from_before"] == len(h1) and r2.counts["moved_since_before"] == 0
    assert all(np.array_equal(h1[i], h2[i]) for i in h1)  # exactly, not within a tolerance
    # this scene is fitted by free homographies (not rotations): so are the new photos, and no focal is recorded
    assert r1.refinement.model == r2.refinement.model == "homography"
    assert "focal" not in json.loads((local_runs["project"].graph_dir / "refined.json").read_text())
    assert "refined locally" in r2.summary() and "--refine-all" in r2.summary()
    assert sorted(s2.stitched) == [local_runs["last"]] and len(s2.up_to_date) == local_runs["last"]
    # the new photos land where a from-scratch joint refinement puts them, and on the truth
    new = sorted(set(h2) - set(h1))
    assert len(new) == 3
    # (`runs` registered without another session, so its frame may be another image's: brought into this one)
    h0 = homographies(runs["r0"].table)
    ref = local_runs["cat"].set_index("image").at[r2.reference_image, "image_id"]
    to_here = np.linalg.inv(h0[int(ref)])
    d = corner_distance(np.stack([h2[i] for i in new]), np.stack([to_here @ h0[i] for i in new]), VIEW_W, VIEW_H)
    assert d.max() < 1.0, d
    err = corner_errors(r2.table, local_runs["truth"])
    assert err.loc[new].max() < 2.0, err.loc[new]


def test_refine_all_and_a_large_addition_refine_every_image(local_runs, runs):
    again = register(local_runs["project"], options(local_refine_fraction=0.0))  # --refine-all
    assert again.counts["refine_scope"] == "all" and again.refinement.scope == "all"
    assert "refined locally" not in again.summary()
    # 3 new images to 18 earlier ones is more than the default fraction allows: a joint refinement
    assert options().local_refine_fraction < 3 / 18 and runs["r2"].counts["refine_scope"] == "all"


def test_a_rerun_of_an_unrefined_table_or_with_nothing_new_refines_jointly(local_runs):
    p = local_runs["project"]
    unrefined = options(local_refine_fraction=1.0)
    unrefined.refine.enabled = False
    assert register(p, unrefined).refinement is None
    # nothing to build a local refinement on: the earlier homographies are the chained ones
    after = register(p, options(local_refine_fraction=1.0))
    assert after.counts["refine_scope"] == "all" and after.refinement.status == "ok"
    assert after.counts["moved_since_before"] > 0
    again = register(p, options(local_refine_fraction=1.0))  # refined now, but nothing new
    assert again.counts["refine_scope"] == "all" and again.counts["new_since_before"] == 0


def test_local_refinement_of_a_rotation_table_solves_rotations_under_its_focal(tiny_synth, tmp_path):
    """A turning camera (the synthetic street): the new session's photos are rotations under the earlier focal."""
    from ptl_core import synthetic
    from ptl_core.catalog import ingest
    from ptl_core.project import Project
    from ptl_core.registration import RegistrationOptions
    from ptl_core.synthetic.truth import registration_errors

    ingest(tiny_synth / "images", tmp_path / "p")
    p = Project(tmp_path / "p")
    cat = p.read("catalog")
    last = int(cat["session"].max())
    p.write("catalog", cat[cat["session"] < last])
    opts = RegistrationOptions(local_refine_fraction=1.0)
    opts.features.max_image_size = 320
    r1 = register(p, opts)
    assert r1.refinement.model == "rotation" and r1.refinement.scope == "all"
    state = json.loads((p.graph_dir / "refined.json").read_text())
    focal = next(iter(r1.refinement.focal.values()))
    assert state["model"] == "rotation" and state["focal"] == focal
    p.write("catalog", cat)
    r2 = register(p, opts)
    assert r2.counts["refine_scope"] == "local" and r2.refinement.model == "rotation"
    assert set(r2.refinement.focal.values()) == {focal}  # held, not solved again
    h1, h2 = homographies(r1.table), homographies(r2.table)
    assert all(np.array_equal(h1[i], h2[i]) for i in h1)
    new = sorted(set(h2) - set(h1))
    assert len(new) == int((cat["session"] == last).sum())
    err = registration_errors(r2.table, synthetic.load_truth(tiny_synth), cat).set_index("image_id")["error"]
    assert err.loc[new].max() < 1.5, err.loc[new]
    assert json.loads((p.graph_dir / "refined.json").read_text())["focal"] == focal
