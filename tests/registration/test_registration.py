"""End-to-end registration through pycolmap on a small synthetic time-lapse with exact truth.

The scene is a procedural texture whose look drifts over the sessions (a "construction" blend towards a
second texture, plus exposure swings), photographed by hand-held views (shift, rotation, zoom, a little
perspective). Truth: each view's homography to the canvas, so image -> reference is exact.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from ptl_core.cli import main as cli_main
from ptl_core.homography import H_COLS
from ptl_core.project import Project
from ptl_core.registration import FeatureOptions, RegistrationOptions, load_graph, register
from ptl_core.synthetic.truth import registration_errors

VIEW_W, VIEW_H = 480, 360
CANVAS_W, CANVAS_H = 900, 700


def texture(seed: int) -> np.ndarray:
    """A feature-rich grey texture: multi-scale noise plus random shapes."""
    rng = np.random.default_rng(seed)
    img = np.zeros((CANVAS_H, CANVAS_W), np.float32)
    for scale in (4, 16, 64):
        small = rng.normal(0, 1, (CANVAS_H // scale + 2, CANVAS_W // scale + 2)).astype(np.float32)
        img += cv2.resize(small, (CANVAS_W, CANVAS_H), interpolation=cv2.INTER_CUBIC) * (scale ** 0.4)
    img = (img - img.min()) / (img.max() - img.min()) * 180 + 30
    for _ in range(250):
        c = (int(rng.integers(0, CANVAS_W)), int(rng.integers(0, CANVAS_H)))
        col = float(rng.integers(0, 255))
        if rng.random() < 0.5:
            cv2.circle(img, c, int(rng.integers(3, 25)), col, -1)
        else:
            d = rng.integers(4, 40, 2)
            cv2.rectangle(img, c, (c[0] + int(d[0]), c[1] + int(d[1])), col, -1)
    return img


def view_homography(rng: np.random.Generator) -> np.ndarray:
    """View pixels -> canvas pixels for a hand-held shot near the canvas centre."""
    a = np.deg2rad(rng.normal(0, 2.0))
    s = 1 + rng.normal(0, 0.04)
    cx, cy = (VIEW_W - 1) / 2, (VIEW_H - 1) / 2
    centre = np.array([[1, 0, -cx], [0, 1, -cy], [0, 0, 1.0]])
    rot = np.array([[s * np.cos(a), -s * np.sin(a), 0], [s * np.sin(a), s * np.cos(a), 0], [0, 0, 1]])
    persp = np.array([[1, 0, 0], [0, 1, 0], [rng.normal(0, 1e-4), rng.normal(0, 1e-4), 1]])
    shift = np.array([[1, 0, CANVAS_W / 2 + rng.normal(0, 50)], [0, 1, CANVAS_H / 2 + rng.normal(0, 40)],
                      [0, 0, 1]])
    return shift @ persp @ rot @ centre


def make_timelapse(folder: Path, n_sessions: int = 5, per_session: int = 3, seed: int = 0,
                   construction: float = 0.9) -> tuple[pd.DataFrame, dict[int, np.ndarray]]:
    """Write a synthetic time-lapse; return its catalog and each image's view -> canvas homography."""
    rng = np.random.default_rng(seed)
    base, later = texture(seed + 100), texture(seed + 200)
    folder.mkdir(parents=True, exist_ok=True)
    rows, truth = [], {}
    for s in range(n_sessions):
        blend = construction * s / max(n_sessions - 1, 1)
        gain, gamma = 1 + rng.normal(0, 0.2), np.exp(rng.normal(0, 0.2))
        scene = (1 - blend) * base + blend * later
        scene = np.clip(255 * ((scene / 255) ** gamma) * gain, 0, 255).astype(np.uint8)
        for k in range(per_session):
            image_id = len(rows)
            h = view_homography(rng)
            img = cv2.warpPerspective(scene, np.linalg.inv(h), (VIEW_W, VIEW_H), flags=cv2.INTER_LINEAR,
                                      borderMode=cv2.BORDER_REFLECT)
            name = f"s{s:02d}_{k}.png"
            cv2.imwrite(str(folder / name), img)
            truth[image_id] = h
            rows.append({"image_id": image_id, "image": name, "session": s, "is_primary": k == 0,
                         "time": pd.Timestamp("2024-01-01", tz="UTC") + pd.Timedelta(days=7 * s, minutes=k),
                         "width": VIEW_W, "height": VIEW_H, "orientation": 1, "format": "PNG",
                         "sha1": f"{seed}-{image_id}"})
    return pd.DataFrame(rows), truth


def corner_errors(table: pd.DataFrame, truth: dict[int, np.ndarray]) -> pd.Series:
    """Largest corner error (reference pixels) per registered image, indexed by image_id."""
    rows = table[table["image_id"].isin(list(truth))]
    truth_table = pd.DataFrame(np.stack([truth[int(i)] for i in rows["image_id"]]).reshape(-1, 9), columns=H_COLS)
    truth_table = truth_table.assign(image=rows["image"].to_numpy(), session=rows["session"].to_numpy())
    errors = registration_errors(table, truth_table, truth_table[["image"]].assign(width=VIEW_W, height=VIEW_H))
    return errors.loc[errors["registered"]].set_index("image_id")["error"]


def small_options(**kw) -> RegistrationOptions:
    opt = RegistrationOptions(features=FeatureOptions(max_image_size=640, max_features=1500), **kw)
    opt.features.num_threads = 2
    opt.matching.num_threads = 2
    return opt


@pytest.fixture(scope="module")
def timelapse(tmp_path_factory) -> tuple[Path, pd.DataFrame, dict[int, np.ndarray]]:
    folder = tmp_path_factory.mktemp("synthetic") / "images"
    cat, truth = make_timelapse(folder)
    return folder, cat, truth


def new_project(tmp_path: Path, images: Path, cat: pd.DataFrame) -> Project:
    p = Project.create(tmp_path / "project", images)
    p.write("catalog", cat)
    return p


@pytest.fixture(scope="module")
def registered(timelapse, tmp_path_factory):
    """One project registered with each strategy (sharing the database: features/matches are reused)."""
    images, cat, truth = timelapse
    p = new_project(tmp_path_factory.mktemp("reg"), images, cat)
    results = {}
    for strategy in ("graph", "all-to-one", "sequential"):
        for refine in (True, False):
            opt = small_options(strategy=strategy)
            opt.refine.enabled = refine
            r = register(p, opt)
            results[(strategy, refine)] = (r, corner_errors(r.table, truth))
            if strategy == "graph" and refine:  # what was written, before the next run replaces it
                results["written"] = {"table": pd.read_parquet(p.path("registration")),
                                      "edges": pd.read_parquet(p.graph_dir / "edges.parquet"),
                                      "nodes": pd.read_parquet(p.graph_dir / "nodes.parquet"),
                                      "summary": (p.graph_dir / "summary.txt").read_text(),
                                      "layout": pd.read_parquet(p.graph_dir / "layout.parquet"),
                                      "graph_key": load_graph(p).key()}
    return p, results


def test_graph_strategy_registers_everything_accurately(registered):
    p, results = registered
    r, err = results[("graph", True)]
    assert r.table["registered"].all()
    assert err.median() < 1.0 and err.max() < 2.0, err
    assert r.refinement is not None and r.refinement.after_median <= r.refinement.before_median + 1e-9
    # written outputs follow the contract
    written = results["written"]
    table = written["table"]
    expected = ["image_id", "image", "session", "is_primary", "registered", *[f"h{k}" for k in range(9)],
                "reference", "hops", "component"]
    assert list(table.columns[:len(expected)]) == expected
    assert (table["reference"] == r.reference_image).all()
    ref = table[table["image"] == r.reference_image].iloc[0]
    np.testing.assert_allclose(ref[[f"h{k}" for k in range(9)]].to_numpy(float), np.eye(3).ravel(), atol=1e-12)
    assert ref["hops"] == 0
    edges = written["edges"]
    assert {"image_id1", "image_id2", "inliers", "score", "length", "in_tree", "h8"} <= set(edges.columns)
    assert edges["in_tree"].sum() == len(table) - 1
    assert (edges["image_id1"] < edges["image_id2"]).all() and edges["score"].max() == 1.0
    nodes = written["nodes"]
    assert len(nodes) == len(table) and nodes["is_reference"].sum() == 1
    assert "refinement" in written["summary"]
    # the graph view's layout is written for the graph just written, so the view opens without computing it
    layout = written["layout"]
    assert sorted(layout["image_id"]) == sorted(table["image_id"])
    assert (layout["graph_key"] == written["graph_key"]).all() and np.isfinite(layout[["x", "y"]]).all().all()
    assert "layout" in r.timings


def test_refinement_does_not_hurt_and_chaining_is_already_close(registered):
    _, results = registered
    _, refined = results[("graph", True)]
    _, chained = results[("graph", False)]
    assert chained.max() < 5.0, chained
    assert refined.median() <= chained.median() + 0.05


def test_baselines_do_worse_on_a_changing_scene(registered):
    _, results = registered
    graph_r, graph_err = results[("graph", False)]
    a2o_r, a2o_err = results[("all-to-one", False)]
    seq_r, seq_err = results[("sequential", False)]
    # all-to-one: the last sessions look too different from the first (construction blend)
    assert a2o_r.table["registered"].sum() < len(a2o_r.table)
    assert a2o_r.reference_image == "s00_0.png" and seq_r.reference_image == "s00_0.png"
    # sequential chains through every session: it registers as much as the graph but with more hops
    assert seq_r.table["registered"].sum() >= a2o_r.table["registered"].sum()
    assert seq_r.table["hops"].max() > graph_r.table["hops"].max()
    for err in (a2o_err, seq_err):
        assert err.median() < 3.0  # what they do register is still roughly right


def test_incremental_rerun_only_does_new_work(timelapse, tmp_path):
    images, cat, truth = timelapse
    first = cat[cat["session"] < 4]
    p = new_project(tmp_path, images, first)
    r1 = register(p, small_options())
    assert r1.counts["extracted"] == len(first)
    # the same catalog again: nothing to extract or match
    r_same = register(p, small_options())
    assert r_same.counts["extracted"] == 0 and r_same.counts["pairs_matched"] == 0
    # a new session: only its images are extracted, only pairs involving them are matched
    p.write("catalog", cat)
    r2 = register(p, small_options())
    new = cat[cat["session"] == 4]
    assert r2.counts["extracted"] == len(new)
    assert 0 < r2.counts["pairs_matched"] < r2.counts["pairs_selected"]
    assert r2.table["registered"].all() and len(r2.table) == len(cat)
    assert corner_errors(r2.table, truth).max() < 2.0


def test_bad_input_is_reported_and_the_rest_registered(timelapse, tmp_path):
    images, cat, truth = timelapse
    work = tmp_path / "images"
    shutil.copytree(images, work)
    rows = [cat]
    nid = len(cat)
    # a night image with no features, an image deleted since ingest, a duplicate, an unrelated view
    cv2.imwrite(str(work / "night.png"), np.full((VIEW_H, VIEW_W), 3, np.uint8))
    other = texture(999)[:VIEW_H, :VIEW_W].astype(np.uint8)
    cv2.imwrite(str(work / "elsewhere.png"), other)
    cv2.imwrite(str(work / "elsewhere2.png"), cv2.warpAffine(other, np.float32([[1, 0, 7], [0, 1, 5]]),
                                                             (VIEW_W, VIEW_H), borderMode=cv2.BORDER_REFLECT))
    shutil.copy(work / "s01_1.png", work / "copy_of_s01_1.png")
    extra = []
    for k, (name, sess) in enumerate([("night.png", 5), ("gone.png", 5), ("copy_of_s01_1.png", 1),
                                      ("elsewhere.png", 6), ("elsewhere2.png", 6)]):
        row = cat.iloc[0].to_dict() | {"image_id": nid + k, "image": name, "session": sess,
                                      "is_primary": name in ("night.png", "elsewhere.png"),
                                      "sha1": f"x{k}"}
        extra.append(row)
    dup = cat.loc[cat["image"] == "s01_1.png"].iloc[0]
    extra[2]["sha1"] = dup["sha1"]
    rows.append(pd.DataFrame(extra))
    full = pd.concat(rows, ignore_index=True)
    p = new_project(tmp_path, work, full)
    r = register(p, small_options())
    t = r.table.set_index("image")
    notes = t["note"]
    assert "features" in notes["night.png"] and not t.loc["night.png", "registered"]
    assert "not found" in notes["gone.png"] and not t.loc["gone.png", "registered"]
    assert "duplicate of s01_1.png" in notes["copy_of_s01_1.png"] and t.loc["copy_of_s01_1.png", "registered"]
    for name in ("elsewhere.png", "elsewhere2.png"):
        assert not t.loc[name, "registered"] and "component" in notes[name] and "of 2 images" in notes[name]
    assert t.loc["elsewhere.png", "component"] == t.loc["elsewhere2.png", "component"] != 0
    assert t.loc[cat["image"], "registered"].all()
    summary = r.summary()
    assert "night.png" in summary and "gone.png" in summary and "session 6" in summary
    assert corner_errors(r.table[r.table["image_id"] < len(cat)], truth).max() < 2.0

    # a corrupt database is kept aside, rebuilt, and the registration still comes out
    p.colmap_db.write_bytes(b"this is not sqlite" * 100)
    r2 = register(p, small_options())
    assert any(q.name.startswith("colmap.db.corrupt-") for q in p.root.iterdir())
    assert any("corrupt" in msg for msg in r2.problems)
    assert r2.table["registered"].sum() == r.table["registered"].sum()


def test_cli_writes_csv_with_a_chosen_reference(timelapse, tmp_path, capsys):
    images, cat, truth = timelapse
    p = new_project(tmp_path, images, cat[cat["session"] < 2])
    out = tmp_path / "reg.csv"
    rc = cli_main(["register", str(p.root), "--max-image-size", "640", "--max-features", "1500",
                   "--reference", "s01_0.png", "--exhaustive", "--out", str(out)])
    assert rc == 0
    table = pd.read_csv(out)
    assert (table["reference"] == "s01_0.png").all() and table["registered"].all()
    assert "registered 6/6 images" in capsys.readouterr().out
    assert cli_main(["register", str(p.root), "--reference", "missing.png"]) == 1
