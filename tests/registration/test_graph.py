"""Alignment graph, reference choice, chaining, baselines and refinement on small hand-made graphs."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from ptl_core.homography import H_COLS, corner_distance, homography_is_plausible
from ptl_core.registration.graph import (
    GraphOptions,
    build_graph,
    centrality_primaries,
    choose_reference,
    closeness,
    shortest_path_tree,
    tree_edge_mask,
)
from ptl_core.registration.refine import RefineOptions, refine_homographies, residual_norms
from ptl_core.registration.strategies import register_all_to_one, register_sequential

W, H = 640, 480


def random_h(rng: np.random.Generator, shift: float = 40.0, persp: float = 5e-5) -> np.ndarray:
    """A plausible view-to-view homography: small rotation/scale, a shift, a little perspective."""
    a = rng.normal(0, 0.03)
    s = 1 + rng.normal(0, 0.03)
    h = np.array([[s * np.cos(a), -s * np.sin(a), rng.normal(0, shift)],
                  [s * np.sin(a), s * np.cos(a), rng.normal(0, shift)],
                  [rng.normal(0, persp), rng.normal(0, persp), 1.0]])
    return h


def nodes_table(n: int, sessions: list[int] | None = None) -> pd.DataFrame:
    sessions = sessions if sessions is not None else list(range(n))
    first = {}
    prim = []
    for i, s in enumerate(sessions):
        prim.append(s not in first)
        first.setdefault(s, i)
    return pd.DataFrame({"image_id": np.arange(n, dtype=np.int64), "image": [f"im{i:03d}.jpg" for i in range(n)],
                         "session": np.asarray(sessions, dtype=np.int64), "is_primary": prim,
                         "width": W, "height": H})


def pair_rows(truth: dict[int, np.ndarray], edges: list[tuple[int, int]], inliers: dict | None = None,
              noise: dict | None = None) -> pd.DataFrame:
    """Pairwise homographies id1 -> id2 consistent with ``truth`` (image -> common frame)."""
    rows = []
    for a, b in edges:
        h = np.linalg.inv(truth[b]) @ truth[a]
        if noise and (a, b) in noise:
            h = noise[(a, b)] @ h
        h = h / h[2, 2]
        rows.append((a, b, (inliers or {}).get((a, b), 100), True, *h.ravel()))
    return pd.DataFrame(rows, columns=["image_id1", "image_id2", "inliers", "is_homography", *H_COLS])


def corner_error(h_est: np.ndarray, h_true: np.ndarray) -> float:
    return corner_distance(h_est, h_true, W, H)


def test_plausibility_rejects_flips_singular_and_extreme_scale():
    assert homography_is_plausible(np.eye(3), W, H)[0]
    assert homography_is_plausible(random_h(np.random.default_rng(0)), W, H)[0]
    flip = np.diag([-1.0, 1.0, 1.0])
    ok, why = homography_is_plausible(flip, W, H)
    assert not ok and "flip" in why
    singular = np.array([[1, 0, 0], [1, 0, 0], [0, 0, 1.0]])
    assert not homography_is_plausible(singular, W, H)[0]
    ok, why = homography_is_plausible(np.diag([10.0, 10.0, 1.0]), W, H)
    assert not ok and "scale" in why
    horizon = np.array([[1, 0, 0], [0, 1, 0], [-1.0 / 300, 0, 1]])  # sends x = 300 to infinity
    ok, why = homography_is_plausible(horizon, W, H)
    assert not ok and "infinity" in why
    assert not homography_is_plausible(np.full((3, 3), np.nan), W, H)[0]


def test_graph_edges_scores_and_rejections():
    rng = np.random.default_rng(1)
    truth = {i: random_h(rng) for i in range(4)}
    pairs = pair_rows(truth, [(0, 1), (1, 2), (2, 3)], inliers={(0, 1): 200, (1, 2): 100, (2, 3): 50})
    flipped = pairs.iloc[[0]].copy()
    flipped[["image_id1", "image_id2"]] = [0, 3]
    flipped[H_COLS] = np.diag([-1.0, 1, 1]).ravel()
    weak = pairs.iloc[[0]].copy()
    weak[["image_id1", "image_id2", "inliers"]] = [0, 2, 5]
    fundamental = pairs.iloc[[0]].copy()
    fundamental[["image_id1", "image_id2", "is_homography"]] = [1, 3, False]
    g = build_graph(nodes_table(4), pd.concat([pairs, flipped, weak, fundamental]), GraphOptions(min_inliers=15))
    assert len(g.edges) == 3
    assert g.edges["score"].tolist() == [1.0, 0.5, 0.25]
    np.testing.assert_allclose(g.edges["length"], [1.0, 2.0, 4.0])
    assert g.rejected[["image_id1", "image_id2"]].values.tolist() == [[0, 3]]
    nxg = g.to_networkx()
    assert nxg.number_of_edges() == 3 and nxg[1][2]["inliers"] == 100


def test_reference_is_the_most_central_node():
    rng = np.random.default_rng(2)
    truth = {i: random_h(rng) for i in range(7)}
    g = build_graph(nodes_table(7), pair_rows(truth, [(i, i + 1) for i in range(6)]))
    assert choose_reference(g) == 3  # middle of a path
    c = closeness(g, np.arange(7))
    assert np.argmax(c) == 3 and c[0] < c[1] < c[2] < c[3]
    assert choose_reference(g, GraphOptions(reference="im005.jpg")) == 5
    assert choose_reference(g, GraphOptions(reference=1)) == 1
    with pytest.raises(ValueError, match="not in the catalog"):
        choose_reference(g, GraphOptions(reference="nope.jpg"))


def test_reference_candidates_limited_to_primaries_on_big_components():
    rng = np.random.default_rng(3)
    n = 30
    truth = {i: random_h(rng) for i in range(n)}
    g = build_graph(nodes_table(n, sessions=[i // 3 for i in range(n)]),
                    pair_rows(truth, [(i, i + 1) for i in range(n - 1)]))
    ref = choose_reference(g, GraphOptions(exact_closeness_limit=10))
    assert g.nodes.set_index("image_id").loc[ref, "is_primary"]
    assert ref in (12, 15)  # the primaries nearest the middle (node 14.5)


def test_chaining_and_inversion_match_truth_and_components_are_reported():
    rng = np.random.default_rng(4)
    truth = {i: random_h(rng) for i in range(8)}
    # two pieces: 0-1-2-3-4 (edges in both directions of storage) and 5-6; 7 isolated
    edges = [(0, 1), (2, 1), (2, 3), (4, 3), (1, 3), (5, 6)]
    pairs = pair_rows(truth, edges)
    assert (pairs["image_id1"] > pairs["image_id2"]).sum() == 2  # build_graph stores them as id1 < id2
    g = build_graph(nodes_table(8), pairs)
    assert g.n_components == 3
    assert g.component.tolist() == [0, 0, 0, 0, 0, 1, 1, 2]
    assert g.component_size.tolist() == [5, 5, 5, 5, 5, 2, 2, 1]
    tree = shortest_path_tree(g, 0)
    assert tree.registered.tolist() == [True] * 5 + [False] * 3
    assert tree.hops.tolist()[:5] == [0, 1, 2, 2, 3]
    for i in range(5):
        expected = np.linalg.inv(truth[0]) @ truth[i]
        assert corner_error(tree.H[i], expected / expected[2, 2]) < 1e-6
    assert np.isnan(tree.H[5]).all()
    assert tree_edge_mask(g, tree).sum() == 4


def test_baselines_follow_the_paper():
    rng = np.random.default_rng(5)
    # sessions: 0 {0,1}, 1 {2,3}, 2 {4,5}, 3 {6,7}; primaries 0, 2, 4, 6
    truth = {i: random_h(rng) for i in range(8)}
    edges = [(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (2, 4), (4, 6), (0, 6)]
    g = build_graph(nodes_table(8, sessions=[0, 0, 1, 1, 2, 2, 3, 3]), pair_rows(truth, edges))
    a2o = register_all_to_one(g)
    # session 2's primary (4) has no edge to the first primary: it and its secondary stay unregistered
    assert a2o.registered.tolist() == [True, True, True, True, False, False, True, True]
    assert a2o.hops.tolist() == [0, 1, 1, 2, -1, -1, 1, 2]
    seq = register_sequential(g)
    assert seq.registered.all()
    assert seq.hops.tolist() == [0, 1, 1, 2, 2, 3, 3, 4]
    assert seq.parent[6] == 4  # the last session that registered, not the first
    for res in (a2o, seq):
        for i in np.flatnonzero(res.registered):
            expected = np.linalg.inv(truth[0]) @ truth[i]
            assert corner_error(res.H[i], expected / expected[2, 2]) < 1e-6


def test_sequential_skips_failed_sessions():
    rng = np.random.default_rng(6)
    truth = {i: random_h(rng) for i in range(4)}
    g = build_graph(nodes_table(4), pair_rows(truth, [(0, 1), (0, 3)]))  # session 2 matches nothing
    seq = register_sequential(g)
    # 3 links to the last registered session (1), and there is no 1-3 edge, so 3 fails although 0-3 exists
    assert seq.registered.tolist() == [True, True, False, False]


def test_centrality_primaries_picks_the_hub_of_each_session():
    rng = np.random.default_rng(7)
    truth = {i: random_h(rng) for i in range(6)}
    # session 0: star around 1; session 1: path 3-4-5 (centre 4)
    edges = [(0, 1), (1, 2), (3, 4), (4, 5)]
    nodes = nodes_table(6, sessions=[0, 0, 0, 1, 1, 1])
    g = build_graph(nodes, pair_rows(truth, edges))
    best = centrality_primaries(g, nodes.set_index("image_id")["session"])
    assert best == {0: 1, 1: 4}


def _points(truth: dict[int, np.ndarray], a: int, b: int, rng: np.random.Generator, n: int = 60,
            sigma: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    p = rng.uniform([0, 0], [W - 1, H - 1], size=(n, 2))
    m = np.linalg.inv(truth[b]) @ truth[a]
    q = np.c_[p, np.ones(n)] @ m.T
    q = q[:, :2] / q[:, 2:] + rng.normal(0, sigma, size=(n, 2))
    return p, q


def test_refinement_with_fixed_images_moves_only_the_others():
    # a local refinement: images 0-7 held where an earlier run put them (slightly off the truth), the new
    # images 8-11 start far off and are solved against them
    rng = np.random.default_rng(3)
    n = 12
    truth = {i: random_h(rng, shift=60) for i in range(n)}
    truth = {i: np.linalg.inv(truth[0]) @ truth[i] for i in range(n)}
    edges = [(i, i + 1) for i in range(n - 1)] + [(i, i + 2) for i in range(n - 2)]
    points = {e: _points(truth, *e, rng) for e in edges}
    held = set(range(1, 8))
    start = {}
    for i in range(n):
        d = np.eye(3)
        d[:2, 2] = rng.normal(0, 0.2 if i in held else 8.0, 2)
        start[i] = d @ truth[i]
    start[0] = np.eye(3)
    sizes = {i: (float(W), float(H)) for i in range(n)}
    refined, rep = refine_homographies(start, 0, sizes, points, RefineOptions(), fixed=held)
    for i in held:
        np.testing.assert_allclose(refined[i], start[i] / start[i][2, 2], rtol=0, atol=1e-12)
    assert max(corner_error(start[i], truth[i]) for i in range(8, n)) > 5
    assert max(corner_error(refined[i], truth[i]) for i in range(8, n)) < 1.5
    # edges between two held images are not part of the problem
    assert rep.n_edges == sum(1 for a, b in edges if not (a in held | {0} and b in held | {0}))


def test_refinement_removes_chain_drift_and_ignores_a_wrong_edge():
    rng = np.random.default_rng(8)
    n = 12
    truth = {i: random_h(rng, shift=60) for i in range(n)}
    truth = {i: np.linalg.inv(truth[0]) @ truth[i] for i in range(n)}  # reference 0 = common frame
    edges = [(i, i + 1) for i in range(n - 1)] + [(i, i + 2) for i in range(n - 2)] + [(0, n - 1)]
    points = {e: _points(truth, *e, rng) for e in edges}
    # drifted start: each chained homography perturbed more the further it is from the reference
    start = {}
    for i in range(n):
        d = np.eye(3)
        d[:2, 2] = rng.normal(0, 1.5 * i, 2)
        start[i] = d @ truth[i]
    # a wrong edge: its correspondences belong to a different geometry
    p, q = _points(truth, 2, 9, rng)
    points[(2, 9)] = (p, q + [80.0, -40.0])
    sizes = {i: (float(W), float(H)) for i in range(n)}
    refined, rep = refine_homographies(start, 0, sizes, points, RefineOptions())
    before = max(corner_error(start[i], truth[i]) for i in range(n))
    after = max(corner_error(refined[i], truth[i]) for i in range(n))
    assert before > 10
    assert after < 1.0, after
    assert (2, 9) in rep.dropped_edges
    assert rep.after_median < rep.before_median
    assert rep.after_median < 0.5
    np.testing.assert_allclose(refined[0], np.eye(3))
    norms = residual_norms(refined, {e: v for e, v in points.items() if e != (2, 9)})
    assert np.median(np.concatenate(list(norms.values()))) < 0.5
