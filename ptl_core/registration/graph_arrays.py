"""The alignment graph as flat arrays for drawing: nodes, edges, registration paths and a cached layout.

The registration step writes the graph as tables (``graph/edges.parquet``: ``image_id1``, ``image_id2``,
``inliers``, ``score``, ``length``, ``in_tree``, ``h0..h8``; ``registration.parquet``: one row per image
with ``registered``, ``reference``, ``hops``, ``component``). A viewer needs the same graph as index arrays,
plus two things derived from it:

- each image's *path to the reference* along the shortest-path tree, as a parent index per node, and
- each edge's *path usage*: how many images' registration paths run through it (paper Fig. 1 draws edge width
  proportional to it). A tree edge (parent, child) is used by every image in the child's subtree, so the usage
  is the subtree size, computed in one pass from the deepest node up.

The layout (a position per node) is slow enough to compute once: ``cached_layout`` stores it in
``PROJECT/graph/layout.parquet`` (columns ``image_id``, ``x``, ``y``, ``graph_key``) and recomputes it only
when the set of nodes or edges changes (``graph_key`` is a hash of both).

Examples
--------
>>> graph = graph_from_tables(registration, edges)       # doctest: +SKIP
>>> usage = graph.edge_usage                             # doctest: +SKIP
>>> xy = ForceLayout(iterations=60).run(graph)           # doctest: +SKIP
"""

from __future__ import annotations

import hashlib
import os
from collections import deque
from dataclasses import dataclass, field

import networkx as nx
import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from ..project import Project, as_project, atomic_write_parquet, read_parquet

__all__ = [
    "GraphArrays",
    "ForceLayout",
    "cached_layout",
    "graph_from_tables",
    "load_graph",
    "path_to_root",
    "subtree_sizes",
    "tree_parents",
]


@dataclass
class GraphArrays:
    """The alignment graph as read back from the project's tables, in index form for drawing.

    Node ``i`` is ``image_id[i]``; edges are undirected. (The registration's own graph, with homographies and
    a sparse matrix for the shortest paths, is :class:`.graph.AlignmentGraph`.)

    Attributes
    ----------
    image_id : (N,) int64
    registered : (N,) bool
    component : (N,) int64
        Connected component over the verified edges, numbered by size (0 is the largest).
    is_root : (N,) bool
        The reference image of its component (at most one per component).
    edge_src, edge_dst : (E,) int64
        Node indices of each verified edge.
    inliers : (E,) int64
    in_tree : (E,) bool
        Whether the edge is on the shortest-path tree the registration used.
    parent : (N,) int64
        The next node on each node's path to its reference; -1 at roots and at nodes with no path.
    parent_edge : (N,) int64
        Index of the edge to ``parent`` (-1 where ``parent`` is -1).
    hops : (N,) int64
        Edges on the path to the reference (0 at roots, -1 where there is no path).
    edge_usage : (E,) int64
        How many nodes' paths to their reference use each edge (0 for edges off the tree).
    """

    image_id: np.ndarray
    registered: np.ndarray
    component: np.ndarray
    is_root: np.ndarray
    edge_src: np.ndarray
    edge_dst: np.ndarray
    inliers: np.ndarray
    in_tree: np.ndarray
    parent: np.ndarray = field(init=False)
    parent_edge: np.ndarray = field(init=False)
    hops: np.ndarray = field(init=False)
    edge_usage: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.parent, self.parent_edge, self.hops = tree_parents(
            len(self.image_id), self.edge_src, self.edge_dst, self.in_tree, np.flatnonzero(self.is_root))
        sizes = subtree_sizes(self.parent)
        self.edge_usage = np.zeros(len(self.edge_src), dtype=np.int64)
        has_parent = self.parent_edge >= 0
        self.edge_usage[self.parent_edge[has_parent]] = sizes[has_parent]

    @property
    def n_nodes(self) -> int:
        return len(self.image_id)

    @property
    def n_edges(self) -> int:
        return len(self.edge_src)

    def index_of(self, image_id: int) -> int:
        """Node index of an image id (KeyError naming the id when it is not in the graph)."""
        hits = np.flatnonzero(self.image_id == image_id)
        if len(hits) == 0:
            raise KeyError(f"image_id {image_id} is not in the alignment graph")
        return int(hits[0])

    def path(self, image_id: int) -> list[int]:
        """Image ids from ``image_id`` to its reference (just ``[image_id]`` when it has no path)."""
        return [int(self.image_id[i]) for i in path_to_root(self.parent, self.index_of(image_id))]

    def path_edges(self, image_id: int) -> list[int]:
        """Edge indices along ``path(image_id)``, in the same order."""
        out = []
        i = self.index_of(image_id)
        while self.parent[i] >= 0:
            out.append(int(self.parent_edge[i]))
            i = self.parent[i]
        return out

    def key(self) -> str:
        """A hash of the node ids and the edge list: the layout cache is valid while it is unchanged."""
        h = hashlib.sha1()
        h.update(np.ascontiguousarray(self.image_id, dtype=np.int64).tobytes())
        lo = np.minimum(self.image_id[self.edge_src], self.image_id[self.edge_dst])
        hi = np.maximum(self.image_id[self.edge_src], self.image_id[self.edge_dst])
        order = np.lexsort((hi, lo))
        h.update(np.ascontiguousarray(lo[order], dtype=np.int64).tobytes())
        h.update(np.ascontiguousarray(hi[order], dtype=np.int64).tobytes())
        return h.hexdigest()[:16]


def tree_parents(n_nodes: int, edge_src: np.ndarray, edge_dst: np.ndarray, in_tree: np.ndarray,
                 roots: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Orient the tree edges away from the roots: each node's parent, edge to the parent and hop count.

    Breadth-first from every root over the edges marked ``in_tree``. Nodes not reached keep parent -1 and
    hops -1. Should the tree edges contain a cycle (a malformed table), the first path found wins.

    Returns
    -------
    parent, parent_edge, hops : (N,) int64
    """
    parent = np.full(n_nodes, -1, dtype=np.int64)
    parent_edge = np.full(n_nodes, -1, dtype=np.int64)
    hops = np.full(n_nodes, -1, dtype=np.int64)
    adjacency: list[list[tuple[int, int]]] = [[] for _ in range(n_nodes)]
    for e in np.flatnonzero(in_tree):
        a, b = int(edge_src[e]), int(edge_dst[e])
        adjacency[a].append((b, int(e)))
        adjacency[b].append((a, int(e)))
    queue: deque[int] = deque()
    for r in roots:
        hops[r] = 0
        queue.append(int(r))
    while queue:
        a = queue.popleft()
        for b, e in adjacency[a]:
            if hops[b] < 0:
                hops[b] = hops[a] + 1
                parent[b] = a
                parent_edge[b] = e
                queue.append(b)
    return parent, parent_edge, hops


def subtree_sizes(parent: np.ndarray) -> np.ndarray:
    """Number of nodes in each node's subtree (itself included), for a forest given by parent indices."""
    n = len(parent)
    depth = np.zeros(n, dtype=np.int64)
    # Depth by pointer jumping is overkill here; one walk per node with memoised depths is linear.
    known = parent < 0
    for i in range(n):
        if known[i]:
            continue
        chain = []
        j = i
        while not known[j]:
            chain.append(j)
            j = parent[j]
        d = depth[j]
        for k in reversed(chain):
            d += 1
            depth[k] = d
            known[k] = True
    sizes = np.ones(n, dtype=np.int64)
    for i in np.argsort(-depth, kind="stable"):
        if parent[i] >= 0:
            sizes[parent[i]] += sizes[i]
    return sizes


def path_to_root(parent: np.ndarray, i: int) -> list[int]:
    """Node indices from ``i`` up to its root (inclusive)."""
    out = [int(i)]
    while parent[out[-1]] >= 0:
        out.append(int(parent[out[-1]]))
        if len(out) > len(parent):
            raise ValueError("parent array has a cycle")
    return out


def graph_from_tables(registration: pd.DataFrame, edges: pd.DataFrame) -> GraphArrays:
    """Build the index form from ``registration.parquet`` and ``graph/edges.parquet`` tables.

    Parameters
    ----------
    registration : DataFrame
        One row per image: ``image_id`` and, when present, ``image``, ``registered``, ``reference``.
        Roots are the rows whose ``image`` equals their ``reference``.
    edges : DataFrame
        ``image_id1``, ``image_id2``, ``inliers`` and, when present, ``in_tree``. Edges naming an image not in
        ``registration`` are dropped (they cannot be drawn). Without ``in_tree`` the tree is recomputed as
        the fewest-hops tree from the roots, ties broken by more inliers.
    """
    for col in ("image_id",):
        if col not in registration.columns:
            raise ValueError(f"registration table has no column {col!r}")
    for col in ("image_id1", "image_id2", "inliers"):
        if col not in edges.columns:
            raise ValueError(f"edges table has no column {col!r}")
    image_id = registration["image_id"].to_numpy(np.int64)
    order = {int(v): i for i, v in enumerate(image_id)}
    src = edges["image_id1"].map(order)
    dst = edges["image_id2"].map(order)
    keep = (src.notna() & dst.notna()).to_numpy()
    src = src[keep].to_numpy(np.int64)
    dst = dst[keep].to_numpy(np.int64)
    inliers = edges["inliers"].to_numpy()[keep].astype(np.int64)
    n = len(image_id)

    if "registered" in registration.columns:
        registered = registration["registered"].fillna(False).to_numpy(bool).copy()
    else:
        registered = np.zeros(n, dtype=bool)
    if {"image", "reference"} <= set(registration.columns):
        is_root = ((registration["image"].astype(str) == registration["reference"].astype(str))
                   & registration["reference"].notna()).to_numpy(bool).copy()
    else:
        is_root = np.zeros(n, dtype=bool)

    component = _components(n, src, dst)
    if "in_tree" in edges.columns:
        in_tree = edges["in_tree"].fillna(False).to_numpy(bool)[keep].copy()
    else:
        in_tree = _fewest_hops_tree(n, src, dst, inliers, np.flatnonzero(is_root))
    if "registered" not in registration.columns:
        registered = is_root.copy()
        reach, _, _ = tree_parents(n, src, dst, in_tree, np.flatnonzero(is_root))
        registered |= reach >= 0
    return GraphArrays(image_id=image_id, registered=registered, component=component, is_root=is_root,
                          edge_src=src, edge_dst=dst, inliers=inliers, in_tree=in_tree)


def _components(n: int, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Connected components numbered by size, largest first; isolated nodes get their own numbers."""
    g = nx.Graph()
    g.add_nodes_from(range(n))
    g.add_edges_from(zip(src.tolist(), dst.tolist(), strict=True))
    comp = np.empty(n, dtype=np.int64)
    parts = sorted(nx.connected_components(g), key=lambda c: (-len(c), min(c)))
    for k, nodes in enumerate(parts):
        comp[list(nodes)] = k
    return comp


def _fewest_hops_tree(n: int, src: np.ndarray, dst: np.ndarray, inliers: np.ndarray,
                      roots: np.ndarray) -> np.ndarray:
    """Fewest-hops tree from the roots over all edges; among equal hop counts prefer more inliers."""
    adjacency: list[list[tuple[int, int]]] = [[] for _ in range(n)]
    for e in np.argsort(-inliers, kind="stable"):  # strongest edges first, so BFS keeps them on ties
        adjacency[src[e]].append((int(dst[e]), int(e)))
        adjacency[dst[e]].append((int(src[e]), int(e)))
    seen = np.zeros(n, dtype=bool)
    in_tree = np.zeros(len(src), dtype=bool)
    queue: deque[int] = deque(int(r) for r in roots)
    seen[roots] = True
    while queue:
        a = queue.popleft()
        for b, e in adjacency[a]:
            if not seen[b]:
                seen[b] = True
                in_tree[e] = True
                queue.append(b)
    return in_tree


def load_graph(project: Project | str | os.PathLike) -> GraphArrays:
    """Read a project's alignment graph (``registration.parquet`` + ``graph/edges.parquet``).

    Without ``graph/edges.parquet`` every image is drawn as an isolated node; without
    ``registration.parquet`` the node list is ``graph/nodes.parquet`` (or the catalog).
    """
    proj = as_project(project)
    edges_path = proj.graph_dir / "edges.parquet"
    if proj.has("registration"):
        nodes = proj.read("registration")
    elif (proj.graph_dir / "nodes.parquet").exists():
        nodes = read_parquet(proj.graph_dir / "nodes.parquet")
    elif proj.has("catalog"):
        nodes = proj.read("catalog")
    else:
        raise FileNotFoundError(f"{proj.root}: no registration.parquet, graph/nodes.parquet or "
                                "catalog.parquet to draw a graph from (run `ptl register`)")
    empty = np.zeros(0, np.int64)
    edges = read_parquet(edges_path) if edges_path.exists() else pd.DataFrame(
        {"image_id1": empty, "image_id2": empty, "inliers": empty})
    return graph_from_tables(nodes, edges)


# -- layout -------------------------------------------------------------------------------------------------


@dataclass
class ForceLayout:
    """Force-directed layout (Fruchterman-Reingold) that scales to 10k nodes and 100k edges on a CPU.

    Each component is laid out on its own and the components are packed side by side, largest first, with
    nodes that have no edges at all in a grid below them. Repulsion acts only between nodes closer than
    ``cutoff`` ideal edge lengths (found with a k-d tree), which keeps each iteration near linear. The start
    is already a good layout, so few iterations are needed: for large components the spectral layout (the
    two smoothest eigenvectors of the normalised Laplacian, by shift-invert Lanczos), which does not fold
    large meshes as force layouts from a poor start do; for small ones a radial layout of the tree.

    Parameters
    ----------
    iterations : int
        Force iterations per component.
    cutoff : float
        Repulsion range, in ideal edge lengths.
    tree_only : bool
        Attract along shortest-path-tree edges only (clearer trees); False uses every verified edge.
    seed : int
        Seed for the jitter that separates nodes starting at the same place.
    spectral_min_nodes : int
        Components of at least this many nodes start from the spectral layout.
    hub_degree : float
        An edge pulls with weight ``min(1, hub_degree / sqrt(deg_i * deg_j))`` (ForceAtlas2's "dissuade
        hubs"): sparse graphs are laid out as before, but the alignment graph's session cliques and global
        primaries (degree about 50) would otherwise pull everything into a dense blob, where the repulsion
        pairs within ``cutoff`` grow with the degree (578k at 2482 photos against 152k). 0 turns it off.
    grid_min_nodes : int
        Layouts of at least this many nodes take the repulsion between one ideal length and ``cutoff`` from
        a grid (:func:`ring_repulsion`) and only the closer pairs exactly. At 10k photos the layout holds
        113 pairs within ``cutoff`` a node and 13 within one; the grid's forces are within about 10 % of the
        pair sums and the layout came out the same (extent, crowding and edge lengths within 3 %) in a third
        of the time (8.1 s against 24.5 s).
    """

    iterations: int = 60
    cutoff: float = 3.0
    tree_only: bool = False
    seed: int = 0
    spectral_min_nodes: int = 200
    hub_degree: float = 4.0
    grid_min_nodes: int = 2000

    def run(self, graph: GraphArrays) -> np.ndarray:
        """Positions, (N, 2) float64, roughly unit spacing between neighbours."""
        rng = np.random.default_rng(self.seed)
        n = graph.n_nodes
        xy = np.zeros((n, 2))
        use = graph.in_tree if self.tree_only else np.ones(graph.n_edges, dtype=bool)
        degree = np.bincount(np.r_[graph.edge_src, graph.edge_dst], minlength=n)
        isolated = degree == 0
        boxes = []
        # Group nodes and edges by component once (many small components must not cost O(C * E)).
        local = np.zeros(n, dtype=np.int64)
        node_order = np.argsort(graph.component, kind="stable")
        node_comp = graph.component[node_order]
        edge_comp = graph.component[graph.edge_src]
        edge_order = np.argsort(edge_comp, kind="stable")
        small: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (nodes, start, attracting edges)
        for c in np.unique(graph.component[~isolated]):
            nodes = node_order[np.searchsorted(node_comp, c):np.searchsorted(node_comp, c, side="right")]
            nodes = np.sort(nodes[~isolated[nodes]])
            local[nodes] = np.arange(len(nodes))
            edges = edge_order[np.searchsorted(edge_comp, c, sorter=edge_order):
                               np.searchsorted(edge_comp, c, side="right", sorter=edge_order)]
            attract = edges[use[edges]]
            if len(nodes) < self.spectral_min_nodes:
                small.append((nodes, _radial_start(graph, nodes, rng), attract))
                continue
            start = _spectral_start(len(nodes), local[graph.edge_src[edges]], local[graph.edge_dst[edges]])
            if start is None:
                start = _radial_start(graph, nodes, rng)
            else:  # a spectral layout crowds most nodes near its centre: start at about one node per unit area
                start = start * max(1.0, np.sqrt(len(nodes)) / max(float(np.ptp(start, axis=0).max()), 1e-9))
            boxes.append((nodes, self._relax(start, local[graph.edge_src[attract]],
                                             local[graph.edge_dst[attract]], rng)))
        boxes += self._relax_together(small, local, graph, rng)
        xy = _pack(boxes, xy)
        if isolated.any():
            iso = np.flatnonzero(isolated)
            side = int(np.ceil(np.sqrt(len(iso))))
            top = xy[~isolated, 1].max() + 3.0 if (~isolated).any() else 0.0
            left = xy[~isolated, 0].min() if (~isolated).any() else 0.0
            k = np.arange(len(iso))
            xy[iso, 0] = left + (k % side) * 1.5
            xy[iso, 1] = top + (k // side) * 1.5
        return xy

    def extend(self, graph: GraphArrays, xy: np.ndarray, known: np.ndarray, iterations: int = 20) -> np.ndarray | None:
        """Positions for ``graph`` where the nodes ``known`` keep theirs (``xy``, (N, 2); the other rows are
        ignored) and the others are placed among their neighbours: a photo or a session added to a large
        project moves nothing the user has seen. None when some new node has no path of new nodes to a
        known one (a new component, a photo that matched nothing): lay the graph out again then.

        Each new node starts at the mean of its placed neighbours (placed in rings outward from the known
        nodes), then ``iterations`` force steps move the new nodes only, against every node within ``cutoff``.
        """
        n = graph.n_nodes
        xy = np.asarray(xy, np.float64).copy()
        placed = np.asarray(known, bool).copy()
        new = np.flatnonzero(~placed)
        if len(new) == 0:
            return xy
        if not placed.any():
            return None
        es, ed = graph.edge_src, graph.edge_dst
        rng = np.random.default_rng(self.seed)
        while not placed.all():
            ring = (placed[es] & ~placed[ed]) | (placed[ed] & ~placed[es])
            if not ring.any():
                return None
            a = np.r_[es[ring], ed[ring]]  # (node, neighbour) both ways; keep where the neighbour is placed
            b = np.r_[ed[ring], es[ring]]
            take = placed[b] & ~placed[a]
            a, b = a[take], b[take]
            count = np.bincount(a, minlength=n)
            step = np.flatnonzero(count > 0)
            xy[step] = _scatter_sum(a, xy[b], n)[step] / count[step, None]
            xy[step] += rng.normal(scale=0.3, size=(len(step), 2))  # apart from each other and the mean
            placed[step] = True
        moving = np.zeros(n, bool)
        moving[new] = True
        touch = moving[es] | moving[ed]
        es_m, ed_m = es[touch], ed[touch]
        degree = np.bincount(np.r_[es, ed], minlength=n).astype(np.float64)
        pull = self._pull(degree, es_m, ed_m)
        temperature = 0.5
        for _ in range(iterations):
            disp = np.zeros((len(new), 2))
            tree = cKDTree(xy)
            for k, near in enumerate(tree.query_ball_point(xy[new], self.cutoff)):
                d = xy[new[k]] - xy[np.asarray(near, np.int64)]
                d2 = (d * d).sum(1)
                ok = d2 > 0
                disp[k] = (d[ok] / np.maximum(d2[ok], 1e-6)[:, None]).sum(0)
            d = xy[es_m] - xy[ed_m]
            f = d * (np.sqrt(np.maximum((d * d).sum(1), 1e-12)) * pull)[:, None]
            full = _scatter_sum(ed_m, f, n) - _scatter_sum(es_m, f, n)
            disp += full[new]
            length = np.sqrt(np.maximum((disp * disp).sum(1), 1e-12))
            xy[new] += disp / length[:, None] * np.minimum(length, temperature)[:, None]
            temperature -= 0.5 / (iterations + 1)
        return xy

    def _relax_together(self, parts, local: np.ndarray, graph: GraphArrays, rng: np.random.Generator):
        """Relax many small components in one run (per-component runs cost milliseconds each): their starts
        sit in grid cells far beyond the repulsion range, so they do not interact; then split them again."""
        if not parts:
            return []
        cell = max(float(np.ptp(start, axis=0).max()) for _, start, _ in parts) + 4 * self.cutoff + 10.0
        side = int(np.ceil(np.sqrt(len(parts))))
        offsets = np.cumsum([0] + [len(nodes) for nodes, _, _ in parts])
        xy = np.concatenate([start - start.mean(0) + cell * np.array([k % side, k // side])
                             for k, (_, start, _) in enumerate(parts)])
        es = np.concatenate([local[graph.edge_src[a]] + off for (_, _, a), off in zip(parts, offsets, strict=False)])
        ed = np.concatenate([local[graph.edge_dst[a]] + off for (_, _, a), off in zip(parts, offsets, strict=False)])
        largest = max(len(nodes) for nodes, _, _ in parts)
        xy = self._relax(xy, es, ed, rng, size=largest, centre=False)
        return [(nodes, xy[offsets[k]:offsets[k + 1]]) for k, (nodes, _, _) in enumerate(parts)]

    def _pull(self, degree: np.ndarray, es: np.ndarray, ed: np.ndarray) -> np.ndarray:
        """Each edge's attraction weight: ``min(1, hub_degree / sqrt(deg_i * deg_j))`` (see ``hub_degree``)."""
        if self.hub_degree <= 0:
            return np.ones(len(es))
        return np.minimum(1.0, self.hub_degree / np.sqrt(np.maximum(degree[es] * degree[ed], 1.0)))

    def _relax(self, xy: np.ndarray, es: np.ndarray, ed: np.ndarray, rng: np.random.Generator,
               size: int | None = None, centre: bool = True) -> np.ndarray:
        n = len(xy)
        if n <= 1:
            return np.zeros((n, 2))
        xy = xy + rng.normal(scale=1e-3, size=xy.shape)
        degree = np.bincount(np.r_[es, ed], minlength=n).astype(np.float64)
        pull = self._pull(degree, es, ed)
        temperature = 0.1 * np.sqrt(size or n)  # the largest step shrinks from here to 0
        cool = temperature / (self.iterations + 1)
        for _ in range(self.iterations):
            if n >= self.grid_min_nodes:
                disp = ring_repulsion(xy, self.cutoff)
            else:
                disp = pair_repulsion(xy, self.cutoff)
            if len(es):
                d = xy[es] - xy[ed]
                dist = np.sqrt(np.maximum((d * d).sum(1), 1e-12))
                f = d * (dist * pull)[:, None]  # FR attraction d^2/k along the unit vector, weighted
                disp += _scatter_sum(ed, f, n) - _scatter_sum(es, f, n)
            length = np.sqrt(np.maximum((disp * disp).sum(1), 1e-12))
            xy += disp / length[:, None] * np.minimum(length, temperature)[:, None]
            temperature -= cool
        return xy - xy.mean(0) if centre else xy


def pair_repulsion(xy: np.ndarray, cutoff: float) -> np.ndarray:
    """Fruchterman-Reingold repulsion (k = 1): per node, the sum of ``(x_i - x_j) / |x_i - x_j|^2`` over the
    nodes ``j`` closer than ``cutoff``, found with a k-d tree. (n, 2) float64."""
    n = len(xy)
    out = np.zeros((n, 2))
    pairs = cKDTree(xy).query_pairs(cutoff, output_type="ndarray")
    if len(pairs):
        d = xy[pairs[:, 0]] - xy[pairs[:, 1]]
        f = d / np.maximum((d * d).sum(1), 1e-6)[:, None]  # k^2/d along the unit vector
        out += _scatter_sum(pairs[:, 0], f, n) - _scatter_sum(pairs[:, 1], f, n)
    return out


def ring_repulsion(xy: np.ndarray, cutoff: float, exact_within: float = 1.0, cell: float = 0.25,
                   max_cells_per_node: int = 256) -> np.ndarray:
    """:func:`pair_repulsion`, with the pairs between ``exact_within`` and ``cutoff`` apart taken from a grid.

    The nodes are spread over grid cells of side ``cell`` (bilinear weights), the density convolved (FFT)
    with the repulsion kernel restricted to that ring, and the field read back at each node with the same
    weights; pairs closer than ``exact_within``, where the force is largest and the grid coarsest, are summed
    exactly. The cost is that of the near pairs plus the grid, not of every pair within ``cutoff``. A layout
    spread so thin that the grid would have more than ``max_cells_per_node`` cells a node (many small
    components side by side, with few pairs anyway) gets the exact sum.
    """
    from scipy.signal import fftconvolve

    n = len(xy)
    exact_within = min(exact_within, cutoff)
    lo = xy.min(0)
    g = (xy - lo) / cell
    i0 = np.floor(g).astype(np.int64)
    shape = (int(i0[:, 0].max()) + 2, int(i0[:, 1].max()) + 2)
    if n == 0 or shape[0] * shape[1] > max_cells_per_node * n:
        return pair_repulsion(xy, cutoff)
    fr = g - i0
    corners = [((1 - fr[:, 0]) * (1 - fr[:, 1]), 0, 0), (fr[:, 0] * (1 - fr[:, 1]), 1, 0),
               ((1 - fr[:, 0]) * fr[:, 1], 0, 1), (fr[:, 0] * fr[:, 1], 1, 1)]
    flat = [(i0[:, 0] + dx) * shape[1] + i0[:, 1] + dy for _, dx, dy in corners]
    rho = sum(np.bincount(f, weights=w, minlength=shape[0] * shape[1])
              for f, (w, _, _) in zip(flat, corners, strict=True)).reshape(shape)
    k = int(np.ceil(cutoff / cell))
    offsets = np.arange(-k, k + 1) * cell
    ox, oy = np.meshgrid(offsets, offsets, indexing="ij")
    r2 = ox * ox + oy * oy
    ring = (r2 >= exact_within ** 2) & (r2 < cutoff ** 2)
    inv = np.where(ring, 1.0 / np.where(r2 > 0, r2, 1.0), 0.0)
    # the force at x from density at y is K(x - y): a convolution of the density with K
    fx = fftconvolve(rho, ox * inv, mode="same").ravel()
    fy = fftconvolve(rho, oy * inv, mode="same").ravel()
    out = pair_repulsion(xy, exact_within)
    for f, (w, _, _) in zip(flat, corners, strict=True):
        out[:, 0] += w * fx[f]
        out[:, 1] += w * fy[f]
    return out


def _scatter_sum(index: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """(n, 2) sums of the rows of ``values`` by ``index`` (``np.add.at``'s result, several times faster)."""
    return np.stack([np.bincount(index, weights=values[:, 0], minlength=n),
                     np.bincount(index, weights=values[:, 1], minlength=n)], axis=1)


def _spectral_start(n: int, src: np.ndarray, dst: np.ndarray) -> np.ndarray | None:
    """Spectral layout of one connected component scaled to unit median edge length; None if it fails."""
    from scipy.sparse import coo_matrix, csgraph
    from scipy.sparse.linalg import ArpackError, ArpackNoConvergence, eigsh

    adjacency = coo_matrix((np.ones(len(src)), (src, dst)), shape=(n, n))
    adjacency = ((adjacency + adjacency.T) > 0).astype(np.float64).tocsr()
    laplacian = csgraph.laplacian(adjacency, normed=True)
    try:
        _, vecs = eigsh(laplacian, k=3, sigma=-1e-3, which="LM")
    except (ArpackError, ArpackNoConvergence, RuntimeError):
        return None
    # Back from the normalised to the random-walk eigenvectors, then drop the constant one.
    degree = np.asarray(adjacency.sum(1)).ravel()
    xy = vecs[:, 1:3] / np.sqrt(np.maximum(degree, 1))[:, None]
    length = np.median(np.linalg.norm(xy[src] - xy[dst], axis=1))
    if not np.isfinite(length) or length <= 0:
        return None
    return xy / length


def _radial_start(graph: GraphArrays, nodes: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Radial tree layout of one component: hop count as radius, angle shares proportional to subtree size."""
    n = len(nodes)
    local = {int(v): i for i, v in enumerate(nodes)}
    parent = np.array([local.get(int(graph.parent[v]), -1) for v in nodes], dtype=np.int64)
    root = np.flatnonzero(parent < 0)
    if len(root) != 1:  # no tree through this component: a random disc
        r = np.sqrt(rng.uniform(size=n)) * np.sqrt(n)
        a = rng.uniform(0, 2 * np.pi, size=n)
        return np.c_[r * np.cos(a), r * np.sin(a)]
    sizes = subtree_sizes(parent)
    children: list[list[int]] = [[] for _ in range(n)]
    for i in np.flatnonzero(parent >= 0):
        children[parent[i]].append(int(i))
    lo = np.zeros(n)
    hi = np.zeros(n)
    depth = np.zeros(n)
    hi[root[0]] = 2 * np.pi
    queue = deque([int(root[0])])
    while queue:
        a = queue.popleft()
        start = lo[a]
        for b in children[a]:
            share = (hi[a] - lo[a]) * sizes[b] / max(sizes[a] - 1, 1)
            lo[b], hi[b] = start, start + share
            start += share
            depth[b] = depth[a] + 1
            queue.append(b)
    angle = (lo + hi) / 2
    radius = depth * max(1.0, np.sqrt(n) / max(depth.max(), 1))
    return np.c_[radius * np.cos(angle), radius * np.sin(angle)]


def _pack(boxes: list[tuple[np.ndarray, np.ndarray]], xy: np.ndarray) -> np.ndarray:
    """Place component layouts left to right on shelves, largest first, with a gap between them."""
    if not boxes:
        return xy
    widths = [float(np.ptp(p[:, 0])) + 2.0 for _, p in boxes]
    total = sum(w * (float(np.ptp(p[:, 1])) + 2.0) for w, (_, p) in zip(widths, boxes, strict=True))
    shelf_width = max(max(widths), np.sqrt(total) * 1.5)
    x = y = shelf_height = 0.0
    for (nodes, p), w in zip(boxes, widths, strict=True):
        h = float(np.ptp(p[:, 1])) + 2.0
        if x > 0 and x + w > shelf_width:
            x, y, shelf_height = 0.0, y + shelf_height, 0.0
        xy[nodes] = p - p.min(0) + [x + 1.0, y + 1.0]
        x += w
        shelf_height = max(shelf_height, h)
    return xy


def cached_layout(project: Project | str | os.PathLike, graph: GraphArrays | None = None,
                  layout: ForceLayout | None = None, recompute: bool = False, extend: bool = False,
                  max_new_fraction: float = 0.1) -> np.ndarray:
    """The layout of the project's graph from ``graph/layout.parquet``, computed and written when stale.

    Returns positions (N, 2) in the node order of ``graph``. The cache is keyed by ``GraphArrays.key()`` and
    the layout options, so adding images or edges, or other options, trigger a new layout (the registration
    step writes the default one); the write is atomic.

    ``extend``: where the cache is stale but holds, laid out with the same options, all but at most
    ``max_new_fraction`` of the nodes, keep their positions and place the new nodes among their neighbours
    (:meth:`ForceLayout.extend`) instead of laying everything out again. For a re-run that only added photos
    (their edges all touch a new photo): at 10k photos 0.5-1 s with reading and writing the cache, not 13 s,
    and the view does not move.
    """
    proj = as_project(project)
    graph = load_graph(proj) if graph is None else graph
    path = proj.graph_dir / "layout.parquet"
    default = layout is None or layout == ForceLayout()
    options = "" if default else "-" + hashlib.sha1(repr(layout).encode()).hexdigest()[:8]
    graph_key = graph.key()
    key = graph_key + options
    xy = None
    if path.exists() and not recompute:
        try:
            cached = read_parquet(path)
        except Exception:  # a corrupt cache is only a cache: recompute it
            cached = None
        if cached is not None and len(cached) == graph.n_nodes and (cached["graph_key"] == key).all():
            cached = cached.set_index("image_id").reindex(graph.image_id)
            if not cached[["x", "y"]].isna().any().any():
                return cached[["x", "y"]].to_numpy(np.float64)
        if extend and cached is not None and len(cached) and cached["graph_key"].nunique() == 1 \
                and str(cached["graph_key"].iloc[0])[len(graph_key):] == options:
            old = cached.set_index("image_id")[["x", "y"]]
            old = old[~old.index.duplicated()].reindex(graph.image_id)
            known = old.notna().all(axis=1).to_numpy()
            if (~known).sum() <= max_new_fraction * graph.n_nodes:
                xy = (layout or ForceLayout()).extend(graph, old.fillna(0.0).to_numpy(np.float64), known)
    if xy is None:
        xy = (layout or ForceLayout()).run(graph)
    atomic_write_parquet(pd.DataFrame({"image_id": graph.image_id, "x": xy[:, 0], "y": xy[:, 1],
                                       "graph_key": key}), path)
    return xy
