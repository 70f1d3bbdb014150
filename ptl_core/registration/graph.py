"""The alignment graph (paper Sec. 4): images are nodes, verified homography pairs are edges.

An edge joins two images whose two-view geometry is a homography (COLMAP's PLANAR, PANORAMIC or
PLANAR_OR_PANORAMIC) and whose homography is plausible for a hand-held phone revisiting one spot: not
near-singular, not orientation-flipping, not an extreme scale change
(:func:`ptl_core.homography.plausible_homographies`, in both directions).
Its ``score`` is ``inliers / max inliers`` over all edges and its ``length`` is ``1 / score``, so shortest
paths prefer few, strong links.

The reference image is the node of maximum closeness centrality in the largest component (or a user's
choice). Closeness needs one shortest-path search per candidate, so it runs on scipy.sparse.csgraph's C
Dijkstra, not networkx's Python loops, and for components of more than ``exact_closeness_limit`` nodes only
the primaries (evenly subsampled to ``max_reference_candidates``) are candidates: their closeness is exact
(distances to every node of the component), the others are not considered. Every image is then registered
along one shortest-path tree from the reference; its homography is the ordered product along its path.
Images in other components are reported as unregistered with the size of their component.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import networkx as nx
import numpy as np
import pandas as pd
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from ..homography import H_COLS, MAX_SCALE, from_table, normalize, plausible_homographies
from ..options import require


@dataclass
class GraphOptions:
    """Alignment-graph settings.

    Parameters
    ----------
    min_inliers : int
        Fewest verified inliers for an edge.
    max_scale : float
        Largest allowed change of linear scale between two images (area changes by its square).
    reference : int or str, optional
        Reference image (image_id or catalog ``image``); default: maximum closeness centrality.
    exact_closeness_limit : int
        Up to this many nodes in the component every node is a reference candidate.
    max_reference_candidates : int
        Above the limit, at most this many primaries (evenly spread) are candidates.
    """

    min_inliers: int = 15
    max_scale: float = MAX_SCALE
    reference: int | str | None = None
    exact_closeness_limit: int = 1000
    max_reference_candidates: int = 200

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first option with a bad value."""
        require(self.min_inliers >= 0, self, "min_inliers", "a count >= 0")
        require(self.max_scale > 1, self, "max_scale", "a scale factor > 1")
        require(self.exact_closeness_limit >= 1, self, "exact_closeness_limit", "a count >= 1")
        require(self.max_reference_candidates >= 1, self, "max_reference_candidates", "a count >= 1")


@dataclass
class AlignmentGraph:
    """Nodes (one row per image) and accepted edges, with a sparse view for the graph algorithms.

    ``edges`` has ``image_id1 < image_id2``, ``inliers``, ``score``, ``length`` and ``h0..h8``
    (the homography from image_id1 to image_id2, OpenCV pixels). ``rejected`` lists the homography pairs
    left out and why.
    """

    nodes: pd.DataFrame
    edges: pd.DataFrame
    rejected: pd.DataFrame = field(default_factory=pd.DataFrame)

    def __post_init__(self) -> None:
        self.node_ids = self.nodes["image_id"].to_numpy(np.int64)
        self.index = pd.Index(self.node_ids)
        n = len(self.node_ids)
        i = self.index.get_indexer(self.edges["image_id1"].to_numpy(np.int64))
        j = self.index.get_indexer(self.edges["image_id2"].to_numpy(np.int64))
        w = self.edges["length"].to_numpy(np.float64)
        self.matrix = coo_matrix((np.r_[w, w], (np.r_[i, j], np.r_[j, i])), shape=(n, n)).tocsr()
        self.n_components, labels = connected_components(self.matrix, directed=False)
        # relabel so component 0 is the largest
        sizes = np.bincount(labels, minlength=self.n_components)
        order = np.argsort(-sizes, kind="stable")
        remap = np.empty_like(order)
        remap[order] = np.arange(len(order))
        self.component = remap[labels]
        self.component_size = sizes[order][self.component]

    def homography(self, a: int, b: int) -> np.ndarray:
        """The edge's homography mapping image ``a``'s pixels to image ``b``'s."""
        k = self._edge_index(a, b)
        if k is None:
            raise KeyError(f"no edge between images {a} and {b}")
        h = self._h[k]
        if a < b:
            return h.copy()
        return normalize(np.linalg.inv(h))

    def _edge_index(self, a: int, b: int) -> int | None:
        if not hasattr(self, "_lookup"):
            e1 = self.edges["image_id1"].to_numpy(np.int64)
            e2 = self.edges["image_id2"].to_numpy(np.int64)
            self._lookup = {(int(x), int(y)): k for k, (x, y) in enumerate(zip(e1, e2, strict=True))}
            self._h = from_table(self.edges)
        return self._lookup.get((min(a, b), max(a, b)))

    def has_edge(self, a: int, b: int) -> bool:
        return self._edge_index(a, b) is not None

    def to_networkx(self) -> nx.Graph:
        """The graph as networkx (nodes keyed by image_id; edges carry inliers, score, length, H)."""
        g = nx.Graph()
        g.add_nodes_from(self.node_ids.tolist())
        hs = from_table(self.edges)
        g.add_edges_from((int(a), int(b), {"inliers": int(n), "score": float(s), "length": float(ln), "H": h})
                         for a, b, n, s, ln, h in zip(self.edges["image_id1"], self.edges["image_id2"],
                                                      self.edges["inliers"], self.edges["score"],
                                                      self.edges["length"], hs, strict=True))
        return g


def build_graph(nodes: pd.DataFrame, pairs: pd.DataFrame, options: GraphOptions | None = None,
                ) -> AlignmentGraph:
    """Build the alignment graph from verified pairs.

    Parameters
    ----------
    nodes : DataFrame
        One row per image: ``image_id``, ``image``, ``session``, ``is_primary``, ``width``, ``height``.
    pairs : DataFrame
        From :func:`ptl_core.registration.database.read_pair_geometries`: ``image_id1``, ``image_id2``, ``inliers``,
        ``is_homography`` (optional, default True), ``h0..h8`` (image_id1 -> image_id2).
    options : GraphOptions
    """
    options = options or GraphOptions()
    nodes = nodes.reset_index(drop=True)
    size = nodes.set_index("image_id")[["width", "height"]]
    p = pairs.copy()
    if "is_homography" not in p:
        p["is_homography"] = True
    p = p[p["image_id1"].isin(size.index) & p["image_id2"].isin(size.index)]
    hom = p[p["is_homography"].astype(bool) & (p["inliers"] >= options.min_inliers)].copy()
    swap = (hom["image_id1"] > hom["image_id2"]).to_numpy()
    if swap.any():  # store every edge as image_id1 < image_id2, with the homography inverted to match
        hs_sw = np.linalg.inv(from_table(hom.loc[swap]))
        hom.loc[swap, H_COLS] = normalize(hs_sw).reshape(-1, 9)
        hom.loc[swap, ["image_id1", "image_id2"]] = hom.loc[swap, ["image_id2", "image_id1"]].to_numpy()
    hom = hom.drop_duplicates(["image_id1", "image_id2"])
    hs = from_table(hom)
    w1 = size.loc[hom["image_id1"], "width"].to_numpy(float)
    h1 = size.loc[hom["image_id1"], "height"].to_numpy(float)
    w2 = size.loc[hom["image_id2"], "width"].to_numpy(float)
    h2 = size.loc[hom["image_id2"], "height"].to_numpy(float)
    # the scale limit is about zoom, not pixel counts: a 200 MP and a 12 MP photo of one view differ by 4x in
    # pixels, so each homography is judged as if both images had the same size
    r = np.sqrt((w1 * h1) / np.maximum(w2 * h2, 1.0))
    to_same = np.zeros((len(r), 3, 3))
    to_same[:, 0, 0] = to_same[:, 1, 1] = r
    to_same[:, 2, 2] = 1.0
    keep, reasons = plausible_homographies(to_same @ hs, w1, h1, options.max_scale)
    # the inverse must be sane on the other image too (catches folds outside image 1)
    det = np.linalg.det(np.where(keep[:, None, None], hs, np.eye(3)))
    keep &= np.abs(det) > 1e-12
    inv = np.linalg.inv(np.where(keep[:, None, None], hs, np.eye(3)))
    from_same = to_same.copy()
    from_same[:, 0, 0] = from_same[:, 1, 1] = 1.0 / r
    keep2, reasons2 = plausible_homographies(from_same @ inv, w2, h2, options.max_scale)
    reasons = np.where(keep, reasons2, reasons)
    keep &= keep2
    rejected = hom.loc[~keep, ["image_id1", "image_id2", "inliers"]].copy()
    rejected["reason"] = [str(r) or "singular" for r in reasons[~keep]]
    edges = hom.loc[keep, ["image_id1", "image_id2", "inliers", *H_COLS]].copy()
    edges[H_COLS] = normalize(from_table(edges)).reshape(-1, 9)
    max_inl = edges["inliers"].max() if len(edges) else 1
    edges.insert(3, "score", edges["inliers"] / max_inl)
    edges.insert(4, "length", 1.0 / edges["score"])
    edges = edges.sort_values(["image_id1", "image_id2"]).reset_index(drop=True)
    return AlignmentGraph(nodes=nodes, edges=edges, rejected=rejected.reset_index(drop=True))


def closeness(graph: AlignmentGraph, candidates: np.ndarray) -> np.ndarray:
    """Closeness centrality (within each candidate's component) of ``candidates`` (image_ids).

    ``(n - 1) / sum of shortest-path lengths`` to the other ``n - 1`` nodes of the component, with
    scipy.sparse.csgraph's Dijkstra (one run per candidate).
    """
    idx = graph.index.get_indexer(np.asarray(candidates, dtype=np.int64))
    if len(idx) == 0:
        return np.zeros(0)
    dist = dijkstra(graph.matrix, directed=False, indices=idx)
    finite = np.isfinite(dist)
    total = np.where(finite, dist, 0.0).sum(axis=1)
    n = finite.sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(total > 0, (n - 1) / total, 0.0)


def choose_reference(graph: AlignmentGraph, options: GraphOptions | None = None) -> int:
    """The reference image_id: the user's choice, else maximum closeness in the largest component."""
    options = options or GraphOptions()
    ref = options.reference
    if ref is not None:
        if isinstance(ref, str) and not ref.lstrip("-").isdigit():
            hit = graph.nodes.loc[graph.nodes["image"] == ref, "image_id"]
            if hit.empty:
                raise ValueError(f"reference image {ref!r} is not in the catalog")
            return int(hit.iloc[0])
        if int(ref) not in graph.index:
            raise ValueError(f"reference image_id {ref} is not in the catalog")
        return int(ref)
    in_main = graph.component == 0
    cand = graph.node_ids[in_main]
    if len(cand) > options.exact_closeness_limit:
        prim = graph.nodes["is_primary"].to_numpy(bool)[in_main]
        if prim.any():
            cand = cand[prim]
        if len(cand) > options.max_reference_candidates:
            cand = cand[np.unique(np.linspace(0, len(cand) - 1, options.max_reference_candidates).astype(int))]
    c = closeness(graph, cand)
    return int(cand[int(np.argmax(c))])


@dataclass
class TreeResult:
    """Homographies to the reference along the shortest-path tree, per node (aligned with graph.nodes)."""

    reference: int
    H: np.ndarray          # (N, 3, 3), NaN for unregistered
    registered: np.ndarray  # bool
    hops: np.ndarray        # int, -1 unregistered
    parent: np.ndarray      # image_id of the tree parent, -1 for the reference / unregistered
    distance: np.ndarray    # path length (sum of edge lengths), inf unregistered


def shortest_path_tree(graph: AlignmentGraph, reference: int) -> TreeResult:
    """Register every node of the reference's component along one shortest-path tree.

    Each image's homography (its pixels -> reference pixels) is the ordered product of the edge homographies
    along its path: ``H_i = H_parent @ H_(i -> parent)``.
    """
    r = int(graph.index.get_loc(reference))
    dist, pred = dijkstra(graph.matrix, directed=False, indices=r, return_predecessors=True)
    n = len(graph.node_ids)
    h = np.full((n, 3, 3), np.nan)
    hops = np.full(n, -1, dtype=np.int64)
    parent = np.full(n, -1, dtype=np.int64)
    h[r] = np.eye(3)
    hops[r] = 0
    for k in np.argsort(dist, kind="stable"):  # parents come before children
        if k == r or not np.isfinite(dist[k]):
            continue
        p = pred[k]
        child, par = int(graph.node_ids[k]), int(graph.node_ids[p])
        h[k] = normalize(h[p] @ graph.homography(child, par))
        hops[k] = hops[p] + 1
        parent[k] = par
    return TreeResult(reference=int(reference), H=h, registered=np.isfinite(dist), hops=hops, parent=parent,
                      distance=dist)


def tree_edge_mask(graph: AlignmentGraph, tree: TreeResult) -> np.ndarray:
    """Boolean per row of ``graph.edges``: is the edge in the tree."""
    child = graph.node_ids[tree.parent >= 0]
    par = tree.parent[tree.parent >= 0]
    tree_pairs = set(zip(np.minimum(child, par).tolist(), np.maximum(child, par).tolist(), strict=True))
    return np.array([(int(a), int(b)) in tree_pairs for a, b in
                     zip(graph.edges["image_id1"], graph.edges["image_id2"], strict=True)], dtype=bool)


def centrality_primaries(graph: AlignmentGraph, session: pd.Series) -> dict[int, int]:
    """Per session, the image of maximum closeness inside the session's own subgraph (for unlabelled data).

    ``session`` maps image_id -> session. Returns ``{session: image_id}``.
    """
    out = {}
    sess = session.reindex(graph.node_ids).to_numpy()
    e1 = graph.index.get_indexer(graph.edges["image_id1"])
    e2 = graph.index.get_indexer(graph.edges["image_id2"])
    for s in pd.unique(sess):
        members = np.flatnonzero(sess == s)
        if len(members) == 1:
            out[int(s)] = int(graph.node_ids[members[0]])
            continue
        inside = np.isin(e1, members) & np.isin(e2, members)
        local = pd.Index(members)
        w = graph.edges["length"].to_numpy(float)[inside]
        a, b = local.get_indexer(e1[inside]), local.get_indexer(e2[inside])
        m = coo_matrix((np.r_[w, w], (np.r_[a, b], np.r_[b, a])), shape=(len(members),) * 2).tocsr()
        d = dijkstra(m, directed=False)
        fin = np.isfinite(d)
        total = np.where(fin, d, 0).sum(1)
        reach = fin.sum(1)
        # most reachable first, then closest
        score = reach * 1e6 - np.where(total > 0, total / np.maximum(reach - 1, 1), 0)
        out[int(s)] = int(graph.node_ids[members[int(np.argmax(score))]])
    return out
