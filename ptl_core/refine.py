"""Global refinement: all images' homographies to the reference, jointly (beyond the paper).

Chaining along a tree compounds each edge's error with the hop count. Panorama tools instead adjust every
image at once against all the control points (Hugin's optimiser minimises their distance in the panorama).
Here each registered image ``i`` has an 8-dof homography ``H_i`` (its pixels -> reference pixels; the
reference stays the identity) and for every edge ``(i, j)`` of the graph and each of its verified inlier
correspondences ``(p, q)`` the residual is ``pi(H_i p) - pi(H_j q)`` in reference pixels.

The problem goes to ``scipy.optimize.least_squares`` (trust-region reflective, LSMR) with an analytic sparse
Jacobian (16 non-zeros per residual row), a robust loss and the chained result as the start, so it scales to
thousands of images; inliers are subsampled per edge. Coordinates are normalised per image (centre,
half the longer side) so all parameters have similar size.

Robustness: an edge whose correspondences disagree with the estimate (median residual) is a wrong link that
happened to verify (repeated structure, a moved object). Edges off by more than ``max_edge_error`` pixels at
the start are left out; a first robust solve (loss scale near the start's error) lets the consistent
majority win; then, in rounds, the edges still off by more than ``final_edge_error`` (and at least half the
worst) are left out and the rest solved again at the final loss scale. Left-out edges are reported.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import csr_matrix


@dataclass
class RefineOptions:
    """Settings of the joint refinement.

    Parameters
    ----------
    enabled : bool
        Run it at all (``--no-refine`` turns it off).
    max_points_per_edge : int
        Inlier correspondences kept per edge (seeded subsample).
    loss, f_scale : str, float
        Robust loss of ``least_squares`` and its scale in reference pixels.
    max_edge_error, final_edge_error : float
        Median residual (pixels) above which an edge is dropped, before and after the first solve.
    max_nfev : int
        Most function evaluations per solve.
    max_rounds : int
        Most solve / drop-inconsistent-edges rounds.
    """

    enabled: bool = True
    max_points_per_edge: int = 60
    loss: str = "huber"
    f_scale: float = 1.5
    max_edge_error: float = 150.0
    final_edge_error: float = 6.0
    max_nfev: int = 60
    max_rounds: int = 4


@dataclass
class RefineReport:
    """Residuals (reference pixels) over the used correspondences before and after, and what was dropped."""

    before_median: float = float("nan")
    before_p95: float = float("nan")
    after_median: float = float("nan")
    after_p95: float = float("nan")
    n_images: int = 0
    n_edges: int = 0
    n_points: int = 0
    dropped_edges: list[tuple[int, int]] = field(default_factory=list)
    seconds: float = 0.0
    status: str = ""


def _norm_matrix(width: float, height: float) -> np.ndarray:
    s = max(width, height) / 2.0
    return np.array([[1 / s, 0, -(width - 1) / 2 / s], [0, 1 / s, -(height - 1) / 2 / s], [0, 0, 1]])


def _project(m: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """pi(M p) for per-point 3x3 ``m`` (n, 3, 3) and points ``p`` (n, 2); also returns w and the result."""
    u = m[:, 0, 0] * p[:, 0] + m[:, 0, 1] * p[:, 1] + m[:, 0, 2]
    v = m[:, 1, 0] * p[:, 0] + m[:, 1, 1] * p[:, 1] + m[:, 1, 2]
    w = m[:, 2, 0] * p[:, 0] + m[:, 2, 1] * p[:, 1] + m[:, 2, 2]
    xy = np.stack([u / w, v / w], axis=1)
    return xy, w, xy


def _point_jacobian(p: np.ndarray, w: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """d pi(M p) / d (m0..m7) for each point: (n, 2, 8)."""
    n = len(p)
    j = np.zeros((n, 2, 8))
    x, y = p[:, 0], p[:, 1]
    j[:, 0, 0], j[:, 0, 1], j[:, 0, 2] = x / w, y / w, 1 / w
    j[:, 1, 3], j[:, 1, 4], j[:, 1, 5] = x / w, y / w, 1 / w
    j[:, 0, 6], j[:, 0, 7] = -xy[:, 0] * x / w, -xy[:, 0] * y / w
    j[:, 1, 6], j[:, 1, 7] = -xy[:, 1] * x / w, -xy[:, 1] * y / w
    return j


def residual_norms(h: dict[int, np.ndarray], points: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]],
                   ) -> dict[tuple[int, int], np.ndarray]:
    """Per edge, ``|pi(H_i p) - pi(H_j q)|`` (reference pixels) of its correspondences."""
    out = {}
    for (a, b), (p, q) in points.items():
        if a in h and b in h:
            pa = _apply(h[a], p)
            pb = _apply(h[b], q)
            out[(a, b)] = np.linalg.norm(pa - pb, axis=1)
    return out


def _apply(h: np.ndarray, p: np.ndarray) -> np.ndarray:
    q = np.c_[p, np.ones(len(p))] @ h.T
    return q[:, :2] / q[:, 2:]


def refine_homographies(h: dict[int, np.ndarray], reference: int, sizes: dict[int, tuple[float, float]],
                        points: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]],
                        options: RefineOptions | None = None) -> tuple[dict[int, np.ndarray], RefineReport]:
    """Jointly refine homographies to the reference.

    Parameters
    ----------
    h : dict
        image_id -> 3x3 homography (image pixels -> reference pixels), the start (e.g. chained).
    reference : int
        image_id of the reference; its homography stays the identity.
    sizes : dict
        image_id -> (width, height) in pixels.
    points : dict
        ``(id1, id2) -> (p1, p2)``: verified correspondences of graph edges, OpenCV pixels.
    options : RefineOptions

    Returns
    -------
    (dict, RefineReport)
        Refined homographies (same keys as ``h``) and the before/after residuals.
    """
    options = options or RefineOptions()
    t0 = time.perf_counter()
    rep = RefineReport()
    h = {k: np.asarray(v, float) / v[2, 2] for k, v in h.items()}
    h[reference] = np.eye(3)
    edges = {e: pq for e, pq in points.items() if e[0] in h and e[1] in h and len(pq[0])}
    norms = residual_norms(h, edges)
    rep.before_median, rep.before_p95 = _stats(np.concatenate(list(norms.values())) if norms else np.zeros(0))
    # gross outliers first (a chain can be off by tens of pixels, a wrong edge by hundreds)
    dropped = [e for e, r in norms.items() if np.median(r) > options.max_edge_error]
    for e in dropped:
        edges.pop(e)
    # Each round solves from the chained start: first with a loss scale near the start's own error, so the
    # drifted but right edges are not all treated as outliers, then at the final scale. While some edge
    # disagrees with the solution, the worst edges go and the round is repeated without them.
    start_r = np.concatenate([norms[e] for e in edges]) if edges else np.zeros(1)
    f_first = float(np.clip(np.percentile(start_r, 75), options.f_scale, 50.0))
    for round_ in range(options.max_rounds):
        result = _solve(h, reference, sizes, edges, options, f_scale=f_first)
        if f_first > options.f_scale:
            result = _solve(result, reference, sizes, edges, options, f_scale=options.f_scale)
        med = {e: float(np.median(r)) for e, r in residual_norms(result, edges).items()}
        worst = max(med.values(), default=0.0)
        if worst <= options.final_edge_error or round_ == options.max_rounds - 1:
            break
        bad = [e for e, m in med.items() if m > max(options.final_edge_error, 0.5 * worst)]
        dropped += bad
        for e in bad:
            edges.pop(e)
    rep.dropped_edges = [tuple(int(v) for v in e) for e in dropped]
    used = residual_norms(result, edges)
    rep.after_median, rep.after_p95 = _stats(np.concatenate(list(used.values())) if used else np.zeros(0))
    rep.n_edges = len(edges)
    rep.n_points = int(sum(len(p) for p, _ in edges.values()))
    rep.n_images = len(h)
    rep.seconds = time.perf_counter() - t0
    rep.status = "ok"
    return result, rep


def _stats(r: np.ndarray) -> tuple[float, float]:
    if len(r) == 0:
        return float("nan"), float("nan")
    return float(np.median(r)), float(np.percentile(r, 95))


def _solve(h: dict[int, np.ndarray], reference: int, sizes: dict[int, tuple[float, float]],
           edges: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]], options: RefineOptions,
           f_scale: float) -> dict[int, np.ndarray]:
    free = sorted(k for k in h if k != reference)
    if not free or not edges:
        return h
    col = {k: c for c, k in enumerate(free)}
    n_ref = _norm_matrix(*sizes[reference])
    s_ref = 1.0 / n_ref[0, 0]
    norm = {k: _norm_matrix(*sizes[k]) for k in h}
    # start: M_i = N_ref H_i N_i^-1, scaled so M[2, 2] == 1
    m0 = np.empty((len(free), 9))
    for k in free:
        m = n_ref @ h[k] @ np.linalg.inv(norm[k])
        m0[col[k]] = (m / m[2, 2]).ravel()
    x0 = m0[:, :8].ravel()

    ia, ib, pa, pb = [], [], [], []
    for (a, b), (p, q) in edges.items():
        ia.append(np.full(len(p), col.get(a, -1)))
        ib.append(np.full(len(p), col.get(b, -1)))
        pa.append(_apply(norm[a], p))
        pb.append(_apply(norm[b], q))
    ia, ib = np.concatenate(ia), np.concatenate(ib)
    pa, pb = np.concatenate(pa), np.concatenate(pb)
    n = len(ia)
    eye = np.eye(3)

    def mats(x: np.ndarray, idx: np.ndarray) -> np.ndarray:
        full = np.c_[x.reshape(-1, 8), np.ones(len(free))].reshape(-1, 3, 3)
        out = np.empty((len(idx), 3, 3))
        fixed = idx < 0
        out[fixed] = eye
        out[~fixed] = full[idx[~fixed]]
        return out

    def fun(x: np.ndarray) -> np.ndarray:
        xa, _, _ = _project(mats(x, ia), pa)
        xb, _, _ = _project(mats(x, ib), pb)
        return ((xa - xb) * s_ref).ravel()

    rows = np.repeat(np.arange(2 * n), 8).reshape(n, 2, 8)

    def jac(x: np.ndarray) -> csr_matrix:
        xa, wa, _ = _project(mats(x, ia), pa)
        xb, wb, _ = _project(mats(x, ib), pb)
        ja = _point_jacobian(pa, wa, xa) * s_ref
        jb = -_point_jacobian(pb, wb, xb) * s_ref
        parts_r, parts_c, parts_v = [], [], []
        for idx, jj in ((ia, ja), (ib, jb)):
            ok = idx >= 0
            cols = (idx[ok, None, None] * 8 + np.arange(8)[None, None, :]).repeat(2, axis=1)
            parts_r.append(rows[ok].ravel())
            parts_c.append(cols.ravel())
            parts_v.append(jj[ok].ravel())
        return csr_matrix((np.concatenate(parts_v), (np.concatenate(parts_r), np.concatenate(parts_c))),
                          shape=(2 * n, 8 * len(free)))

    sol = least_squares(fun, x0, jac=jac, method="trf", tr_solver="lsmr", loss=options.loss,
                        f_scale=f_scale, x_scale="jac", max_nfev=options.max_nfev)
    out = dict(h)
    full = np.c_[sol.x.reshape(-1, 8), np.ones(len(free))].reshape(-1, 3, 3)
    inv_ref = np.linalg.inv(n_ref)
    for k in free:
        hk = inv_ref @ full[col[k]] @ norm[k]
        out[k] = hk / hk[2, 2]
    return out
