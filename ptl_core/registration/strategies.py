"""The paper's two baseline registration strategies, on the same verified edges as the alignment graph.

``all-to-one``
    Every primary is registered directly to the first session's primary (the reference); every secondary to
    its own primary. A primary that shares no verified homography with the reference stays unregistered, so
    sessions that look too different from the first one (night, snow, construction) fail.
``sequential``
    Primaries are taken in session order; each is registered to the primary of the last session that
    registered, chaining homographies; secondaries go to their own primary. Errors accumulate along the
    chain (drift).

Both return the same :class:`.graph.TreeResult` as the graph strategy so the rest of the pipeline
(refinement, output) does not care which strategy ran.
"""

from __future__ import annotations

import numpy as np

from ..homography import normalize
from .graph import AlignmentGraph, TreeResult

STRATEGIES = ("graph", "all-to-one", "sequential")


def _primaries(graph: AlignmentGraph) -> tuple[np.ndarray, dict[int, int]]:
    """Primaries in session order and a map image_id -> its session's primary."""
    nodes = graph.nodes.sort_values(["session", "is_primary"], ascending=[True, False], kind="stable")
    first = nodes.groupby("session", sort=True)["image_id"].first()
    prim_of = dict(zip(nodes["image_id"].astype(int), nodes["session"].map(first).astype(int), strict=True))
    return first.to_numpy(np.int64), prim_of


def _empty(graph: AlignmentGraph, reference: int) -> TreeResult:
    n = len(graph.node_ids)
    h = np.full((n, 3, 3), np.nan)
    hops = np.full(n, -1, dtype=np.int64)
    parent = np.full(n, -1, dtype=np.int64)
    r = graph.index.get_loc(reference)
    h[r] = np.eye(3)
    hops[r] = 0
    return TreeResult(reference=int(reference), H=h, registered=np.zeros(n, bool), hops=hops, parent=parent,
                      distance=np.full(n, np.inf))


def _link(graph: AlignmentGraph, res: TreeResult, child: int, par: int) -> bool:
    """Register ``child`` through its edge to the registered ``par``; False when there is no such edge."""
    p = graph.index.get_loc(par)
    if not np.isfinite(res.H[p]).all() or not graph.has_edge(child, par):
        return False
    k = graph.index.get_loc(child)
    res.H[k] = normalize(res.H[p] @ graph.homography(child, par))
    res.hops[k] = res.hops[p] + 1
    res.parent[k] = par
    return True


def _secondaries(graph: AlignmentGraph, res: TreeResult, prim_of: dict[int, int]) -> None:
    for image_id in graph.node_ids:
        par = prim_of[int(image_id)]
        if par != image_id:
            _link(graph, res, int(image_id), par)


def _finish(res: TreeResult) -> TreeResult:
    res.registered = np.isfinite(res.H).all(axis=(1, 2))
    res.distance = np.where(res.registered, res.hops.astype(float), np.inf)
    return res


def register_all_to_one(graph: AlignmentGraph) -> TreeResult:
    """All-to-one: primaries to the first primary, secondaries to their primary."""
    prims, prim_of = _primaries(graph)
    res = _empty(graph, int(prims[0]))
    for p in prims[1:]:
        _link(graph, res, int(p), int(prims[0]))
    _secondaries(graph, res, prim_of)
    return _finish(res)


def register_sequential(graph: AlignmentGraph) -> TreeResult:
    """Sequential-session: each primary to the last session that registered, secondaries to their primary."""
    prims, prim_of = _primaries(graph)
    res = _empty(graph, int(prims[0]))
    last = int(prims[0])
    for p in prims[1:]:
        if _link(graph, res, int(p), last):
            last = int(p)
    _secondaries(graph, res, prim_of)
    return _finish(res)
