"""Graph export (node/edge arrays, path usage, layout cache) and the AlignmentGraphView's Python side."""

from __future__ import annotations

import io

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from ptl_core.project import Project
from ptl_core.registration.graph_arrays import ForceLayout, cached_layout, graph_from_tables, load_graph, subtree_sizes

# A hand-made alignment graph. Reference 10; tree 10-11, 11-12, 11-13, 10-14; a verified non-tree edge
# 12-13; image 15 matched nothing; 16-17 is a separate component without the reference.
TREE = [(10, 11), (11, 12), (11, 13), (10, 14)]
EDGES = TREE + [(12, 13), (16, 17)]


def hand_made(in_tree: bool = True) -> tuple[pd.DataFrame, pd.DataFrame]:
    ids = [10, 11, 12, 13, 14, 15, 16, 17]
    reg = pd.DataFrame({
        "image_id": ids,
        "image": [f"img{i}.png" for i in ids],
        "session": [0, 0, 1, 1, 2, 3, 4, 4],
        "registered": [True, True, True, True, True, False, False, False],
        "reference": ["img10.png"] * 5 + [None] * 3,
    })
    for k in range(9):
        reg[f"h{k}"] = np.nan
    edges = pd.DataFrame({
        "image_id1": [a for a, _ in EDGES], "image_id2": [b for _, b in EDGES],
        "inliers": [300, 120, 90, 200, 60, 40],
    })
    if in_tree:
        edges["in_tree"] = [e in TREE for e in EDGES]
    return reg, edges


def test_path_usage_counts_on_hand_made_graph():
    g = graph_from_tables(*hand_made())
    usage = {(int(g.image_id[a]), int(g.image_id[b])): int(u)
             for a, b, u in zip(g.edge_src, g.edge_dst, g.edge_usage, strict=True)}
    # 10-11 carries the paths of 11, 12 and 13; leaves carry their own; off-tree edges carry nothing.
    assert usage == {(10, 11): 3, (11, 12): 1, (11, 13): 1, (10, 14): 1, (12, 13): 0, (16, 17): 0}
    assert g.path(12) == [12, 11, 10]
    assert g.path(10) == [10]
    assert g.path(15) == [15]
    assert [int(g.inliers[e]) for e in g.path_edges(13)] == [90, 300]
    assert dict(zip(g.image_id.tolist(), g.hops.tolist(), strict=True)) == {
        10: 0, 11: 1, 12: 2, 13: 2, 14: 1, 15: -1, 16: -1, 17: -1}
    assert g.is_root.tolist() == [True] + [False] * 7


def test_arrays_and_components():
    g = graph_from_tables(*hand_made())
    assert g.n_nodes == 8 and g.n_edges == 6
    assert g.edge_src.dtype == np.int64 and g.edge_usage.dtype == np.int64
    comp = dict(zip(g.image_id.tolist(), g.component.tolist(), strict=True))
    assert comp[10] == comp[11] == comp[14] == 0  # the largest component is number 0
    assert comp[16] == comp[17] != comp[15] != 0
    assert g.registered.sum() == 5
    with pytest.raises(KeyError, match="image_id 99"):
        g.index_of(99)


def test_tree_recomputed_without_in_tree_column_prefers_strong_edges():
    reg, edges = hand_made(in_tree=False)
    g = graph_from_tables(reg, edges)
    # 13 is two hops away either way (via 11 or via 12): the fewest-hops tree keeps 11-13 (90 inliers),
    # and 12 via 11 (120); the weak 12-13 edge (60) stays off the tree.
    assert g.path(13) == [13, 11, 10]
    assert g.edge_usage[np.flatnonzero((g.image_id[g.edge_src] == 12) & (g.image_id[g.edge_dst] == 13))] == 0
    assert int(g.in_tree.sum()) == 4


def test_edges_naming_unknown_images_are_dropped():
    reg, edges = hand_made()
    edges = pd.concat([edges, pd.DataFrame({"image_id1": [10], "image_id2": [999], "inliers": [50],
                                            "in_tree": [False]})])
    assert graph_from_tables(reg, edges).n_edges == 6


def test_subtree_sizes_of_a_chain_and_a_star():
    assert subtree_sizes(np.array([-1, 0, 1, 2])).tolist() == [4, 3, 2, 1]
    assert subtree_sizes(np.array([3, 3, 3, -1, -1])).tolist() == [1, 1, 1, 4, 1]


def test_key_ignores_edge_order_and_direction():
    reg, edges = hand_made()
    flipped = edges.rename(columns={"image_id1": "image_id2", "image_id2": "image_id1"}).iloc[::-1]
    assert graph_from_tables(reg, edges).key() == graph_from_tables(reg, flipped).key()
    assert graph_from_tables(reg, edges).key() != graph_from_tables(reg, edges.iloc[:-1]).key()


def _boxes_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    return not (a[:, 0].max() < b[:, 0].min() or b[:, 0].max() < a[:, 0].min()
                or a[:, 1].max() < b[:, 1].min() or b[:, 1].max() < a[:, 1].min())


def test_force_layout_separates_components_and_spreads_nodes():
    rng = np.random.default_rng(1)
    # Two grid-like components of 100 and 30 nodes plus 5 isolated nodes.
    ids, e1, e2 = [], [], []
    for base, side in ((0, 10), (1000, 5)):
        for r in range(side):
            for c in range(side if base == 0 else 6):
                i = base + r * 100 + c
                ids.append(i)
                if c > 0:
                    e1.append(i - 1)
                    e2.append(i)
                if r > 0:
                    e1.append(i - 100)
                    e2.append(i)
    ids += [5000, 5001, 5002, 5003, 5004]
    reg = pd.DataFrame({"image_id": ids, "image": [str(i) for i in ids]})
    reg["reference"] = "0"
    edges = pd.DataFrame({"image_id1": e1, "image_id2": e2, "inliers": rng.integers(20, 400, len(e1))})
    g = graph_from_tables(reg, edges)
    xy = ForceLayout(iterations=40).run(g)
    assert np.isfinite(xy).all()
    big, small = xy[g.component == 0], xy[g.component == 1]
    assert not _boxes_overlap(big, small)
    iso = xy[np.isin(g.image_id, [5000, 5001, 5002, 5003, 5004])]
    assert not _boxes_overlap(big, iso) and not _boxes_overlap(small, iso)
    # Neighbours end up near unit distance, and no two nodes collapse onto one point.
    d = np.linalg.norm(xy[g.edge_src] - xy[g.edge_dst], axis=1)
    assert 0.3 < np.median(d) < 3.0
    from scipy.spatial.distance import pdist

    assert pdist(big).min() > 0.05


def _make_project(tmp_path, images: dict[str, np.ndarray]) -> Project:
    img_dir = tmp_path / "photos"
    img_dir.mkdir()
    for name, arr in images.items():
        Image.fromarray(arr).save(img_dir / name)
    return Project.create(tmp_path / "proj", img_dir)


def test_layout_is_cached_and_recomputed_when_the_graph_changes(tmp_path):
    proj = _make_project(tmp_path, {})
    reg, edges = hand_made()
    proj.write("registration", reg)
    (proj.graph_dir).mkdir()
    edges.to_parquet(proj.graph_dir / "edges.parquet")
    xy = cached_layout(proj)
    path = proj.graph_dir / "layout.parquet"
    table = pd.read_parquet(path)
    assert list(table.columns) == ["image_id", "x", "y", "graph_key"]
    assert table["image_id"].tolist() == reg["image_id"].tolist()
    stamp = path.stat().st_mtime_ns
    again = cached_layout(proj, layout=ForceLayout())  # the same options: a cache hit
    assert path.stat().st_mtime_ns == stamp
    np.testing.assert_allclose(again, xy)
    # other options are a new layout (the registration step writes the default one: options must not be lost)
    other = cached_layout(proj, layout=ForceLayout(seed=5, iterations=5))
    assert pd.read_parquet(path)["graph_key"].iloc[0] != table["graph_key"].iloc[0]
    assert not np.allclose(other, xy)
    np.testing.assert_allclose(cached_layout(proj), xy)
    edges.iloc[:-1].to_parquet(proj.graph_dir / "edges.parquet")
    cached_layout(proj)
    assert pd.read_parquet(path)["graph_key"].iloc[0] != table["graph_key"].iloc[0]
    path.write_bytes(b"not parquet")  # a corrupt cache is recomputed, not an error
    assert np.isfinite(cached_layout(proj)).all()


def _chain_of_sessions(n_sessions: int, per: int = 4) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Sessions of ``per`` photos, each a clique, each primary matched to the previous session's."""
    ids = np.arange(n_sessions * per) + 100
    reg = pd.DataFrame({"image_id": ids, "image": [f"img{i}.png" for i in ids], "registered": True,
                        "reference": "img100.png"})
    pairs = []
    for s in range(n_sessions):
        base = 100 + s * per
        pairs += [(base + a, base + b) for a in range(per) for b in range(a + 1, per)]
        if s:
            pairs.append((base - per, base))
    edges = pd.DataFrame({"image_id1": [a for a, _ in pairs], "image_id2": [b for _, b in pairs],
                          "inliers": 100})
    return reg, edges


def _write_graph_tables(proj: Project, reg: pd.DataFrame, edges: pd.DataFrame) -> None:
    proj.write("registration", reg)
    proj.graph_dir.mkdir(exist_ok=True)
    edges.to_parquet(proj.graph_dir / "edges.parquet")


def test_an_added_session_is_placed_among_the_old_nodes_which_keep_their_positions(tmp_path):
    proj = _make_project(tmp_path, {})
    reg, edges = _chain_of_sessions(30)
    _write_graph_tables(proj, reg.iloc[:-4], edges[(edges[["image_id1", "image_id2"]] < 216).all(axis=1)])
    before = cached_layout(proj)  # as the joint registration leaves it
    _write_graph_tables(proj, reg, edges)  # the last session appended, as a local re-run writes it
    g = load_graph(proj)
    xy = cached_layout(proj, graph=g, extend=True)
    assert len(xy) == 120 and np.isfinite(xy).all()
    np.testing.assert_array_equal(xy[:116], before)  # exactly where the user saw them
    new = xy[116:]
    from scipy.spatial.distance import cdist, pdist

    # next to the session they matched (the primary 212), apart from each other and from every old node
    assert np.linalg.norm(new[0] - xy[112]) < 3.0 and cdist(new, xy[112:116]).min() < 3.0
    assert pdist(new).min() > 0.05 and cdist(new, xy[:116]).min() > 0.05
    assert pd.read_parquet(proj.graph_dir / "layout.parquet")["graph_key"].iloc[0] == g.key()
    np.testing.assert_array_equal(cached_layout(proj), xy)  # the cache the view reads: a hit
    # without extend, or when the new photos are more than max_new_fraction, the graph is laid out again
    _write_graph_tables(proj, reg.iloc[:-4], edges[(edges[["image_id1", "image_id2"]] < 216).all(axis=1)])
    np.testing.assert_allclose(cached_layout(proj, extend=True), before)  # nodes removed: the rest stay
    _write_graph_tables(proj, reg, edges)
    again = cached_layout(proj, extend=True, max_new_fraction=0.01)
    assert not np.array_equal(again[:116], before)


def test_a_new_photo_that_matched_nothing_lays_the_graph_out_again():
    reg, edges = _chain_of_sessions(5)
    g = graph_from_tables(reg, edges[edges["image_id1"] != 116])  # the last session's primary matched nothing
    lay = ForceLayout()
    known = np.ones(g.n_nodes, bool)
    known[16:] = False
    xy = np.zeros((g.n_nodes, 2))
    assert lay.extend(g, xy, known) is None  # the new session is a component of its own
    g2 = graph_from_tables(reg, edges)
    assert lay.extend(g2, xy, np.ones(g2.n_nodes, bool)) is not None  # nothing new: the positions as they are


def test_load_graph_without_edges_draws_isolated_nodes(tmp_path):
    proj = _make_project(tmp_path, {})
    reg, _ = hand_made()
    proj.write("registration", reg)
    g = load_graph(proj)
    assert g.n_nodes == 8 and g.n_edges == 0
    with pytest.raises(FileNotFoundError, match="run `ptl register`"):
        load_graph(Project.create(tmp_path / "empty", tmp_path / "photos"))


# -- the widget's Python side ------------------------------------------------------------------------------


def _textured(h: int, w: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, size=(h // 8, w // 8, 3), dtype=np.uint8)
    return np.asarray(Image.fromarray(small).resize((w, h), Image.Resampling.BILINEAR))


@pytest.fixture
def graph_project(tmp_path):
    return make_graph_project(tmp_path)


def make_graph_project(tmp_path) -> Project:
    """The hand-made graph as a project with photos; img12 is the reference shifted by 16 px."""
    reg, edges = hand_made()
    ref = _textured(96, 128, 0)
    images = {name: ref for name in reg["image"]}
    # img12 is the reference shifted left by 16 px, so H(img12 -> ref) is a +16 px translation.
    shifted = np.zeros_like(ref)
    shifted[:, :-16] = ref[:, 16:]
    images["img12.png"] = shifted
    proj = _make_project(tmp_path, images)
    eye = np.eye(3).ravel()
    for k in range(9):
        reg.loc[reg["registered"], f"h{k}"] = eye[k]
    h12 = np.array([[1, 0, 16], [0, 1, 0], [0, 0, 1.0]]).ravel()
    for k in range(9):
        reg.loc[reg["image_id"] == 12, f"h{k}"] = h12[k]
    reg["width"], reg["height"] = 128, 96
    proj.write("registration", reg)
    proj.graph_dir.mkdir()
    edges.to_parquet(proj.graph_dir / "edges.parquet")
    return proj


def test_widget_sends_binary_arrays(graph_project):
    from ptl_widgets.graphview import NODE_REGISTERED, NODE_ROOT, AlignmentGraphView

    view = AlignmentGraphView(graph_project, color_by="session")
    ids = np.frombuffer(view.node_ids, np.float64)
    assert ids.tolist() == [10, 11, 12, 13, 14, 15, 16, 17]
    assert np.frombuffer(view.node_xy, np.float32).shape == (16,)
    flags = np.frombuffer(view.node_flags, np.uint8)
    assert flags[0] == NODE_REGISTERED | NODE_ROOT and flags[5] & NODE_REGISTERED == 0
    assert np.frombuffer(view.edge_usage, np.float32).tolist() == [3, 1, 1, 1, 0, 0]
    assert np.frombuffer(view.edge_nodes, np.uint32).reshape(-1, 2)[0].tolist() == [0, 1]
    assert np.frombuffer(view.parent, np.int32).tolist() == [-1, 0, 1, 1, 0, -1, -1, -1]
    assert np.frombuffer(view.node_value, np.float32).tolist() == [0, 0, 1, 1, 2, 3, 4, 4]
    assert view.value_range == [0.0, 4.0]
    assert "8 images, 5 registered, 3 components" in view.summary
    assert {"session", "component", "hops", "registered"} <= set(view.color_options)
    assert not {"image", "h0", "reference"} & set(view.color_options)
    with pytest.raises(ValueError, match="color_by='nope'"):
        view.color_by = "nope"


def test_widget_reads_the_cached_layout(graph_project, monkeypatch):
    from ptl_widgets.graphview import AlignmentGraphView

    xy = cached_layout(graph_project)  # as `ptl register` leaves it

    def no_layout(self, graph):
        raise AssertionError("the layout was computed again")

    monkeypatch.setattr(ForceLayout, "run", no_layout)
    view = AlignmentGraphView(graph_project)
    np.testing.assert_allclose(np.frombuffer(view.node_xy, np.float32).reshape(-1, 2), xy, rtol=1e-6)


def test_click_reports_path_inliers_and_images(graph_project):
    from ptl_widgets.graphview import AlignmentGraphView

    view = AlignmentGraphView(graph_project)
    view.clicked = 12
    assert view.path == [12, 11, 10]
    assert view.info["hops"] == 2 and view.info["path_inliers"] == [120, 300]
    assert view.info["session"] == 1 and view.info["image"] == "img12.png"
    thumb = np.asarray(Image.open(io.BytesIO(view.image_jpeg)))
    assert thumb.shape == (96, 128, 3)
    # The warped preview puts img12 back on the reference: where both overlap the blend equals the reference.
    warped = np.asarray(Image.open(io.BytesIO(view.warp_jpeg))).astype(float)
    ref = _textured(96, 128, 0).astype(float)
    assert np.abs(warped[:, 20:-4] - ref[:, 20:-4]).mean() < 6  # JPEG noise only
    assert np.abs(warped[:, :12] - ref[:, :12] * 0.5).mean() < 6  # outside the image: dimmed reference
    view.clicked = 15  # unregistered: path is itself, no warp
    assert view.path == [15] and view.info["hops"] is None and view.warp_jpeg == b""
    view.clicked = -1
    assert view.path == [] and view.info == {}


def test_missing_photo_is_reported_not_raised(graph_project):
    from ptl_widgets.graphview import AlignmentGraphView

    (graph_project.images_dir / "img14.png").unlink()
    view = AlignmentGraphView(graph_project)
    view.clicked = 14
    assert view.path == [14, 10]
    assert "img14.png" in view.info["error"] and "not found" in view.info["error"]


def test_selection_is_the_shared_id_array_api(graph_project):
    from ptl_widgets.graphview import AlignmentGraphView

    view = AlignmentGraphView(graph_project)
    view.selected_ids = [16, 13, 13]
    assert view.selected_ids.dtype == np.int64 and view.selected_ids.tolist() == [13, 16]
    sel = view.selected
    assert sel["image_id"].tolist() == [13, 16]
    assert sel["registered"].tolist() == [True, False]
    # int64 bytes on the wire both ways, as the explorer's and the label tool's
    state = view.get_state(["selected_ids"])
    assert np.frombuffer(state["selected_ids"], "<i8").tolist() == [13, 16]
    view.set_state({"selected_ids": memoryview(np.array([17, 10], "<i8").tobytes())})
    assert view.selected["image_id"].tolist() == [10, 17]
    assert view.select("registered and session == 1").tolist() == [12, 13]
    assert view.select([11, 999]).tolist() == [11]  # ids not in the graph are dropped
    view.clear()
    assert view.selected.empty


def test_label_values_for_dates_and_categories():
    from ptl_widgets.graphview import label_values

    times = pd.Series(pd.to_datetime(["2024-01-01", "2024-01-11", None], utc=True))
    v, legend, rng = label_values(times)
    assert v[:2].tolist() == [0.0, 10.0] and np.isnan(v[2])
    assert legend == ["2024-01-01", "2024-01-11"] and rng == [0.0, 10.0]
    v, legend, rng = label_values(pd.Series(["b", "a", None]))
    assert v[:2].tolist() == [1.0, 0.0] and np.isnan(v[2]) and legend == ["a", "b"]


def test_large_components_start_spectral_and_do_not_fold():
    """A 25 x 25 grid graph must come out as a flat sheet: layout distance follows grid distance."""
    side = 25
    ids = np.arange(side * side)
    r, c = np.divmod(ids, side)
    right = ids[c < side - 1]
    down = ids[r < side - 1]
    edges = pd.DataFrame({"image_id1": np.r_[right, down], "image_id2": np.r_[right + 1, down + side],
                          "inliers": 100})
    reg = pd.DataFrame({"image_id": ids, "image": ids.astype(str), "reference": "312"})
    g = graph_from_tables(reg, edges)
    xy = ForceLayout(iterations=30).run(g)
    rng = np.random.default_rng(0)
    a, b = rng.integers(0, len(ids), (2, 3000))
    grid = np.hypot(r[a] - r[b], c[a] - c[b])
    lay = np.linalg.norm(xy[a] - xy[b], axis=1)
    from scipy.stats import spearmanr

    assert spearmanr(grid, lay).statistic > 0.95
    # and the radial start alone (no spectral) is what folds: the option matters
    folded = ForceLayout(iterations=30, spectral_min_nodes=10**9).run(g)
    assert spearmanr(grid, np.linalg.norm(folded[a] - folded[b], axis=1)).statistic < 0.95


def test_many_small_components_are_each_compact_and_apart():
    n = 600  # 300 matched pairs, nothing else: a graph in pieces
    ids = np.arange(n)
    edges = pd.DataFrame({"image_id1": ids[0::2], "image_id2": ids[1::2], "inliers": 50})
    reg = pd.DataFrame({"image_id": ids, "image": ids.astype(str), "reference": "0"})
    g = graph_from_tables(reg, edges)
    assert len(np.unique(g.component)) == 300
    xy = ForceLayout().run(g)
    pair = np.linalg.norm(xy[0::2] - xy[1::2], axis=1)
    assert 0.3 < pair.min() and pair.max() < 3.0
    centres = (xy[0::2] + xy[1::2]) / 2
    from scipy.spatial.distance import pdist

    assert pdist(centres).min() > pair.max() / 2  # no two pairs drawn on top of each other


def test_hubs_pull_less_so_a_dense_alignment_graph_does_not_collapse():
    """Session cliques, a window of earlier primaries and global primaries (degree ~50, as in the real
    alignment graph) pulled at full strength crowd every node into a blob whose repulsion pairs grow with
    the degree; with ``hub_degree`` the layout spreads out, and a session's photos still sit together."""
    sessions, per, window, hubs = 300, 4, 10, 10
    ids = np.arange(sessions * per)
    session = ids // per
    primary = ids[ids % per == 0]
    e1, e2 = [], []
    for s in range(sessions):
        members = ids[session == s]
        for a in range(per):
            for b in range(a + 1, per):
                e1.append(members[a])
                e2.append(members[b])
        for w in range(1, window + 1):
            if s - w >= 0:
                e1.append(primary[s - w])
                e2.append(primary[s])
    glob = primary[:: sessions // hubs]
    for g_ in glob:
        for p_ in primary:
            if p_ != g_:
                e1.append(g_)
                e2.append(p_)
    edges = pd.DataFrame({"image_id1": e1, "image_id2": e2, "inliers": 100}).drop_duplicates()
    reg = pd.DataFrame({"image_id": ids, "image": ids.astype(str), "reference": "0"})
    g = graph_from_tables(reg, edges)
    from scipy.spatial import cKDTree

    def crowding(xy):
        return len(cKDTree(xy).query_pairs(3.0, output_type="ndarray")) / len(xy)

    spread = ForceLayout().run(g)
    blob = ForceLayout(hub_degree=0).run(g)
    assert np.isfinite(spread).all()
    assert crowding(spread) < 0.6 * crowding(blob)  # measured 34 against 77 pairs a node
    sid = session[g.image_id]
    rng = np.random.default_rng(0)
    a, b = rng.integers(0, len(ids), (2, 5000))
    same = [np.linalg.norm(spread[i] - spread[j]) for i, j in zip(g.edge_src, g.edge_dst, strict=True)
            if sid[i] == sid[j]]
    assert np.median(same) < np.median(np.linalg.norm(spread[a] - spread[b], axis=1)) / 3


def test_grid_repulsion_gives_the_pair_sums_and_the_same_layout():
    """Past ``grid_min_nodes`` the repulsion between one and ``cutoff`` ideal lengths comes from a grid: its
    forces are close to the exact pair sums, and a dense alignment-like graph comes out the same."""
    from scipy.spatial import cKDTree

    from ptl_core.registration.graph_arrays import pair_repulsion, ring_repulsion

    rng = np.random.default_rng(3)
    xy = np.concatenate([rng.normal(scale=6.0, size=(3000, 2)), rng.uniform(-30, 30, (1000, 2))])
    exact, grid = pair_repulsion(xy, 3.0), ring_repulsion(xy, 3.0)
    scale = np.median(np.linalg.norm(exact, axis=1))
    err = np.linalg.norm(grid - exact, axis=1) / scale
    assert np.median(err) < 0.15 and np.percentile(err, 95) < 0.35, (np.median(err), np.percentile(err, 95))
    # a layout spread too thin for a grid (many far-apart pieces) is summed exactly
    far = np.c_[np.arange(50) * 1e4, np.zeros(50)]
    assert np.array_equal(ring_repulsion(far, 3.0), pair_repulsion(far, 3.0))

    sessions, per = 600, 4  # 2400 nodes: session cliques, a window of primaries, global primaries
    ids = np.arange(sessions * per)
    primary = ids[::per]
    e1, e2 = [], []
    for s in range(sessions):
        m = ids[s * per:(s + 1) * per]
        i, j = np.triu_indices(per, 1)
        e1 += list(m[i])
        e2 += list(m[j])
        for w in range(1, 6):
            if s - w >= 0:
                e1.append(primary[s - w])
                e2.append(primary[s])
    for h in primary[::60]:
        e1 += [h] * len(primary)
        e2 += list(primary)
    edges = pd.DataFrame({"image_id1": e1, "image_id2": e2, "inliers": 100})
    edges = edges[edges["image_id1"] != edges["image_id2"]].drop_duplicates()
    g = graph_from_tables(pd.DataFrame({"image_id": ids, "image": ids.astype(str), "reference": "0"}), edges)

    def stats(lay):
        d = np.linalg.norm(lay[g.edge_src] - lay[g.edge_dst], axis=1)
        return (np.ptp(lay, 0).mean(), len(cKDTree(lay).query_pairs(1.0, output_type="ndarray")) / len(lay),
                np.median(d))

    a = stats(ForceLayout().run(g))
    b = stats(ForceLayout(grid_min_nodes=10**9).run(g))
    assert np.allclose(a, b, rtol=0.15), (a, b)
