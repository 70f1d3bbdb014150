"""Global refinement: all images' homographies to the reference, jointly (beyond the paper).

Chaining along a tree compounds each edge's error with the hop count. Panorama tools instead adjust every
image at once against all the control points, as in bundle adjustment. Here each registered image ``i`` has
an 8-dof homography ``H_i`` (its pixels -> reference pixels; the reference stays the identity) and for every
edge ``(i, j)`` of the graph and each of its verified inlier correspondences ``(p, q)`` the residuals are
the reprojection errors in both images: ``pi(H_j^-1 H_i p) - q`` in image j's pixels and
``pi(H_i^-1 H_j q) - p`` in image i's. (Residuals measured in the reference frame instead, as
``pi(H_i p) - pi(H_j q)``, let every image far from the reference shrink towards a point: measured here,
that biased the solution by several pixels.)

The problem goes to ``scipy.optimize.least_squares`` (trust-region reflective, LSMR) with an analytic sparse
Jacobian (16 non-zeros per residual row, derived through ``d(M^-1) = -M^-1 dM M^-1``), robust losses and the
chained result as the start, so it scales to thousands of images; inliers are subsampled per edge.
Coordinates are normalised per image (centre, half the longer side) so all parameters have similar size.

Robustness: an edge whose correspondences disagree with the estimate (median residual) is a wrong link that
happened to verify (repeated structure, a moved object). Edges off by more than ``max_edge_error`` pixels at
the start are left out; a first robust solve (loss scale near the start's error) lets the consistent
majority win; then, in rounds, the edges still off by more than ``final_edge_error`` (and at least half the
worst) are left out and the rest solved again at the final loss scale. Left-out edges are reported.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass, field, fields

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix, csc_matrix, diags, issparse, vstack
from scipy.sparse.linalg import spsolve

from ..homography import apply_homography, normalize
from ..options import require

REFINE_MODELS = ("auto", "rotation", "homography")
LOSSES = ("linear", "soft_l1", "huber", "cauchy", "arctan")  # scipy.optimize.least_squares's


@dataclass
class RobustSolveOptions:
    """What both joint refinements (free homographies here, rotations in :mod:`.bundle`) share.

    Parameters
    ----------
    max_points_per_edge, max_points_total, min_points_per_edge : int
        Inlier correspondences kept per edge: ``max_points_per_edge``, fewer (evenly strided, at least
        ``min_points_per_edge``) when the edges together would exceed ``max_points_total``.
    first_loss, loss, f_scale : str, str, float
        Robust losses of ``least_squares``: ``first_loss`` (convex, converges fast from a far start) at a
        scale near the start's error, then ``loss`` (redescending: matched inliers have a long tail, measured
        p95 2 px on synthetic data) at ``f_scale`` pixels.
    max_edge_error, final_edge_error : float
        Median residual (pixels) above which an edge is dropped, at the start and after each solve.
    max_rounds : int
        Most solve / drop-inconsistent-edges rounds.
    tol : float
        ``least_squares``'s ftol/xtol/gtol.
    points_per_block : int
        Correspondences (one direction each) per row block of the Jacobian: the solve builds its normal
        equations block by block, so memory stays bounded by this, not by the number of points (the whole
        Jacobian at once took 2.4 GB at 2477 photos, 478k points).
    finest_points : bool
        Take each edge's points from the finer half of its inliers by SIFT scale
        (``read_inlier_points(finest=True)``), instead of from all of them. A blob's position is
        biased under the strong foreshortening of a turned photo, more the coarser it is: on the synthetic
        street's in-session pairs, each pair's finer half prefers a focal 1.4e-4 above the truth and the
        coarser half 4.2e-4 (``benchmarks/focal_bias.py``). The one shared focal follows: at 10k photos a
        uniform subsample solved it 4.1e-4 long, 97.7 % of sessions within 2 px; the finer half 1.3e-4,
        99.97 %.
    solver : str
        ``direct`` (default): robust Levenberg-Marquardt on the sparse normal equations, factorised by SuperLU
        (:func:`sparse_lm`), whose cost grows about linearly with the images; ``lsmr``: ``least_squares``'
        trust region with the iterative LSMR inner solver, whose iterations grow with the graph's chains
        (measured 6-7x slower at 100-400 images, same result within 0.06 px).
    """

    max_points_per_edge: int = 60
    max_points_total: int = 100_000
    min_points_per_edge: int = 8
    first_loss: str = "soft_l1"
    loss: str = "cauchy"
    f_scale: float = 1.0
    max_edge_error: float = 150.0
    final_edge_error: float = 6.0
    max_rounds: int = 4
    tol: float = 1e-6
    points_per_block: int = 65_536
    solver: str = "direct"
    finest_points: bool = True

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first option with a bad value."""
        for name in ("first_loss", "loss"):
            require(getattr(self, name) in LOSSES, self, name, "one of " + ", ".join(LOSSES))
        require(self.solver in ("direct", "lsmr"), self, "solver", "direct or lsmr")
        for name in ("max_points_per_edge", "max_points_total", "min_points_per_edge", "max_rounds",
                     "points_per_block"):
            require(getattr(self, name) >= 1, self, name, "a count >= 1")
        for name in ("f_scale", "max_edge_error", "final_edge_error", "tol"):
            require(getattr(self, name) > 0, self, name, "a positive number")

    def subsample(self, points: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]],
                  ) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]:
        """Every edge's correspondences evenly strided down to the point budget."""
        # bound the problem size: thousands of images with tens of edges each would give millions of residuals
        cap = max(self.min_points_per_edge, min(self.max_points_per_edge, self.max_points_total // max(len(points), 1)))
        return {e: (p[:: max(1, -(-len(p) // cap))], q[:: max(1, -(-len(p) // cap))]) for e, (p, q) in points.items()}

    def first_scale(self, start_residuals: list[np.ndarray]) -> float:
        """The first solve's loss scale: near the start's own error, so drifted but right edges are not all
        treated as outliers (the 75th percentile, between ``f_scale`` and 50 px)."""
        r = np.concatenate(start_residuals) if start_residuals else np.zeros(1)
        return float(np.clip(np.percentile(r, 75), self.f_scale, 50.0))

    def inconsistent_edges(self, residuals: dict[tuple[int, int], np.ndarray], round_: int) -> list[tuple[int, int]]:
        """After round ``round_``'s solve, the edges to leave out: those whose median residual exceeds
        ``final_edge_error`` and half the worst's; none once every edge fits or the last round is done."""
        med = {e: float(np.median(r)) for e, r in residuals.items()}
        worst = max(med.values(), default=0.0)
        if worst <= self.final_edge_error or round_ == self.max_rounds - 1:
            return []
        return [e for e, m in med.items() if m > max(self.final_edge_error, 0.5 * worst)]

    def solver_options(self) -> dict:
        """These settings by name (what the registration step hands from one model's options to the other's)."""
        return {f.name: getattr(self, f.name) for f in fields(RobustSolveOptions)}


@dataclass
class RefineOptions(RobustSolveOptions):
    """Settings of the joint refinement (and, through :class:`RobustSolveOptions`, of both its models).

    Parameters
    ----------
    enabled : bool
        Run it at all (``--no-refine`` turns it off).
    model : str
        ``rotation``: every image is the one camera turned, ``H_i = K R_i K^-1`` with a shared focal length
        (:mod:`.bundle`), the physical model of a hand-held panorama, with 4 unknowns per image instead of
        8, which keeps corners outside small overlaps in place; ``homography``: a free 8-dof homography per
        image (this module), for planar scenes seen from moving positions; ``auto`` (default): the rotation
        model unless its median residual exceeds ``rotation_max_residual`` pixels, then whichever of the two
        fits the correspondences better.
    rotation_max_residual : float
        See ``model``.
    max_nfev : int
        Most function evaluations per solve of the homography model (the rotation model keeps its own
        ``RotationRefineOptions.max_nfev``: its focal length converges more slowly).
    x_scale : float
        ``least_squares``'s parameter scale (parameters are normalised, so 1 suits).
    lsmr_maxiter : int
        Iterations of the inner LSMR solve per step (an inexact step is enough; unbounded, thousands of
        images made each step take minutes).
    """

    enabled: bool = True
    model: str = "auto"
    rotation_max_residual: float = 1.0
    max_nfev: int = 20
    x_scale: str | float = 1.0
    lsmr_maxiter: int = 100

    def validate(self) -> None:
        """Raise ValueError naming the first option with a bad value."""
        super().validate()
        require(self.model in REFINE_MODELS, self, "model", "one of " + ", ".join(REFINE_MODELS))
        require(self.rotation_max_residual > 0, self, "rotation_max_residual", "a positive number of pixels")
        require(self.max_nfev >= 1, self, "max_nfev", "a count >= 1")
        require(self.lsmr_maxiter >= 1, self, "lsmr_maxiter", "a count >= 1")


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
    model: str = "homography"
    scope: str = "all"  # "local": only images added since an earlier run were solved, the rest held

    def finish(self, edges: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]], dropped: list, t0: float,
               status: str = "ok") -> None:
        """Record the edges and points used, the edges left out, the time since ``t0`` and the status."""
        self.dropped_edges = [tuple(int(v) for v in e) for e in dropped]
        self.n_edges = len(edges)
        self.n_points = int(sum(len(p) for p, _ in edges.values()))
        self.seconds = time.perf_counter() - t0
        self.status = status


def _norm_matrix(width: float, height: float) -> np.ndarray:
    s = max(width, height) / 2.0
    return np.array([[1 / s, 0, -(width - 1) / 2 / s], [0, 1 / s, -(height - 1) / 2 / s], [0, 0, 1]])


def _transfer(m_a: np.ndarray, g_b: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``pi(G_b M_a p)`` for per-point matrices and its Jacobians w.r.t. the 8 parameters of M_a and M_b.

    With ``z = G_b M_a p`` and ``G_b = M_b^-1``: ``dz/dM_a[r, c] = G_b[:, r] p_c`` and
    ``dz/dM_b[r, c] = -G_b[:, r] z_c`` (from ``dG = -G dM G``).
    """
    n = len(p)
    ph = np.c_[p, np.ones(n)]
    z = np.einsum("nij,nj->ni", g_b @ m_a, ph)
    w = z[:, 2]
    xy = z[:, :2] / w[:, None]
    proj = np.zeros((n, 2, 3))
    proj[:, 0, 0] = proj[:, 1, 1] = 1 / w
    proj[:, 0, 2] = -z[:, 0] / w**2
    proj[:, 1, 2] = -z[:, 1] / w**2
    ja = (g_b[:, :, :, None] * ph[:, None, None, :]).reshape(n, 3, 9)[:, :, :8]
    jb = -(g_b[:, :, :, None] * z[:, None, None, :]).reshape(n, 3, 9)[:, :, :8]
    return xy, proj @ ja, proj @ jb


def residual_norms(h: dict[int, np.ndarray], points: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]],
                   ) -> dict[tuple[int, int], np.ndarray]:
    """Per edge, the transfer error ``|pi(H_j^-1 H_i p) - q|`` (pixels of image j) of its correspondences."""
    out = {}
    for (a, b), (p, q) in points.items():
        if a in h and b in h:
            out[(a, b)] = np.linalg.norm(apply_homography(np.linalg.inv(h[b]) @ h[a], p) - q, axis=1)
    return out


def refine_homographies(h: dict[int, np.ndarray], reference: int, sizes: dict[int, tuple[float, float]],
                        points: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]],
                        options: RefineOptions | None = None, fixed: set[int] | None = None,
                        ) -> tuple[dict[int, np.ndarray], RefineReport]:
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
    fixed : set of int, optional
        Images whose homographies stay exactly as given (besides the reference): a local refinement of the
        others against them, e.g. a few photos added to a registered project. Edges between two fixed images
        are left out (they constrain nothing that moves).

    Returns
    -------
    (dict, RefineReport)
        Refined homographies (same keys as ``h``) and the before/after residuals.
    """
    options = options or RefineOptions()
    t0 = time.perf_counter()
    rep = RefineReport()
    h = {k: normalize(v) for k, v in h.items()}
    h[reference] = np.eye(3)
    held = {reference} | {k for k in (fixed or ()) if k in h}
    edges = {e: pq for e, pq in points.items() if e[0] in h and e[1] in h and len(pq[0])
             and not (e[0] in held and e[1] in held)}
    edges = options.subsample(edges)
    norms = residual_norms(h, edges)
    rep.before_median, rep.before_p95 = residual_stats(norms)
    # gross outliers first (a chain can be off by tens of pixels, a wrong edge by hundreds)
    dropped = [e for e, r in norms.items() if np.median(r) > options.max_edge_error]
    for e in dropped:
        edges.pop(e)
    # Each round solves from the chained start: first with a loss scale near the start's own error, so the
    # drifted but right edges are not all treated as outliers, then at the final scale. While some edge
    # disagrees with the solution, the worst edges go and the round is repeated without them.
    f_first = options.first_scale([norms[e] for e in edges])
    for round_ in range(options.max_rounds):
        result = _solve(h, reference, sizes, edges, options, f_first, options.first_loss, held)
        result = _solve(result, reference, sizes, edges, options, options.f_scale, options.loss, held)
        bad = options.inconsistent_edges(residual_norms(result, edges), round_)
        if not bad:
            break
        dropped += bad
        for e in bad:
            edges.pop(e)
    rep.after_median, rep.after_p95 = residual_stats(residual_norms(result, edges))
    rep.n_images = len(h)
    rep.finish(edges, dropped, t0)
    return result, rep


def residual_stats(residuals: dict[tuple[int, int], np.ndarray]) -> tuple[float, float]:
    """Median and 95th percentile over every edge's residuals (NaN, NaN when there are none)."""
    r = np.concatenate(list(residuals.values())) if residuals else np.zeros(0)
    if len(r) == 0:
        return float("nan"), float("nan")
    return float(np.median(r)), float(np.percentile(r, 95))


def _solve(h: dict[int, np.ndarray], reference: int, sizes: dict[int, tuple[float, float]],
           edges: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]], options: RefineOptions,
           f_scale: float, loss: str, held: set[int]) -> dict[int, np.ndarray]:
    free = sorted(k for k in h if k not in held)
    if not free or not edges:
        return h
    n_ref = _norm_matrix(*sizes[reference])
    norm = {k: _norm_matrix(*sizes[k]) for k in h}
    # start: M_i = N_ref H_i N_i^-1, scaled so M[2, 2] == 1; held images (the reference's is the identity)
    # come after the free ones and keep their matrices
    still = sorted({i for e in edges for i in e} & held)
    col = {k: c for c, k in enumerate(free + still)}
    m_all = np.stack([normalize(n_ref @ h[k] @ np.linalg.inv(norm[k])) for k in free + still])
    x0 = m_all[:len(free)].reshape(-1, 9)[:, :8].ravel()
    fixed_m = m_all[len(free):]
    n_free = len(free)

    # both directions of every correspondence: p (image a) -> image b and q (image b) -> image a
    src, dst, pts, obs, scale = [], [], [], [], []
    for (a, b), (p, q) in edges.items():
        pa, pb = apply_homography(norm[a], p), apply_homography(norm[b], q)
        for i, j, x, y in ((a, b, pa, pb), (b, a, pb, pa)):
            src.append(np.full(len(x), col[i]))
            dst.append(np.full(len(x), col[j]))
            pts.append(x)
            obs.append(y)
            scale.append(np.full(len(x), 1.0 / norm[j][0, 0]))  # back to pixels of the target image
    src, dst = np.concatenate(src), np.concatenate(dst)
    pts, obs = np.concatenate(pts), np.concatenate(obs)
    scale = np.concatenate(scale)[:, None]
    n = len(src)

    def mats(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        full = np.c_[x.reshape(-1, 8), np.ones(n_free)].reshape(-1, 3, 3)
        full = np.concatenate([full, fixed_m])
        return full, np.linalg.inv(full)

    def fun(x: np.ndarray) -> np.ndarray:
        full, inv = mats(x)
        out = np.empty((n, 2))
        for sl in row_blocks(n, options.points_per_block):
            z = np.einsum("nij,nj->ni", inv[dst[sl]] @ full[src[sl]], np.c_[pts[sl], np.ones(len(pts[sl]))])
            out[sl] = (z[:, :2] / z[:, 2:] - obs[sl]) * scale[sl]
        return out.ravel()

    par = np.arange(8)[None, None, :]

    def jac(x: np.ndarray):
        # row blocks of the Jacobian (see sparse_lm): its values and indices are built per block, never whole
        full, inv = mats(x)
        for sl in row_blocks(n, options.points_per_block):
            s_, d_, m = src[sl], dst[sl], len(pts[sl])
            _, ja, jb = _transfer(full[s_], inv[d_], pts[sl])
            rows = np.arange(2 * m).reshape(m, 2, 1)
            r_, c_, v_ = [], [], []
            for jj, idx in ((ja, s_), (jb, d_)):
                keep = idx < n_free
                k = int(keep.sum())
                r_.append(np.broadcast_to(rows[keep], (k, 2, 8)).ravel())
                c_.append(np.broadcast_to(idx[keep, None, None] * 8 + par, (k, 2, 8)).ravel())
                v_.append((jj[keep] * scale[sl][keep, :, None]).ravel())
            yield 2 * sl.start, coo_matrix((np.concatenate(v_), (np.concatenate(r_), np.concatenate(c_))),
                                           shape=(2 * m, 8 * n_free)).tocsr()

    if options.solver == "direct":
        x_opt = sparse_lm(fun, jac, x0, loss=loss, f_scale=f_scale, max_nfev=options.max_nfev, tol=options.tol)
    else:
        x_opt = least_squares(fun, x0, jac=full_jacobian(jac), method="trf", tr_solver="lsmr", loss=loss,
                              f_scale=f_scale, x_scale=options.x_scale, max_nfev=options.max_nfev,
                              ftol=options.tol, xtol=options.tol, gtol=options.tol,
                              tr_options={"maxiter": options.lsmr_maxiter}).x
    out = dict(h)
    full = np.c_[x_opt.reshape(-1, 8), np.ones(n_free)].reshape(-1, 3, 3)
    inv_ref = np.linalg.inv(n_ref)
    for k in free:
        out[k] = normalize(inv_ref @ full[col[k]] @ norm[k])
    return out


def _loss_weight(loss: str, z: np.ndarray) -> np.ndarray:
    """``rho'(z)`` of ``least_squares``' robust losses at ``z = (r / f_scale)^2`` (IRLS weights)."""
    if loss == "linear":
        return np.ones_like(z)
    if loss == "soft_l1":
        return 1.0 / np.sqrt(1.0 + z)
    if loss == "huber":
        return np.where(z <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z, 1.0)))
    if loss == "cauchy":
        return 1.0 / (1.0 + z)
    if loss == "arctan":
        return 1.0 / (1.0 + z * z)
    raise ValueError(f"unknown loss {loss!r}")


def _loss_cost(loss: str, z: np.ndarray) -> float:
    if loss == "linear":
        rho = z
    elif loss == "soft_l1":
        rho = 2.0 * (np.sqrt(1.0 + z) - 1.0)
    elif loss == "huber":
        rho = np.where(z <= 1.0, z, 2.0 * np.sqrt(np.maximum(z, 1.0)) - 1.0)
    elif loss == "cauchy":
        rho = np.log1p(z)
    elif loss == "arctan":
        rho = np.arctan(z)
    else:
        raise ValueError(f"unknown loss {loss!r}")
    return float(0.5 * rho.sum())


def row_blocks(n: int, size: int) -> Iterator[slice]:
    """Slices of ``size`` correspondences over ``n``: per-point 3x3 matrices of all of them at once are large."""
    return (slice(lo, min(n, lo + size)) for lo in range(0, n, size))


def jacobian_blocks(jac, x: np.ndarray):
    """``(first_row, csr)`` blocks of ``jac(x)``: a sparse matrix is one block, a generator gives its own."""
    j = jac(x)
    if issparse(j):
        yield 0, j.tocsr()
    else:
        yield from j


def full_jacobian(jac_blocks):
    """A ``jac`` for ``least_squares`` from one that yields row blocks: the blocks stacked."""
    return lambda x: vstack([b for _, b in jac_blocks(x)], format="csr")


def normal_equations(jac, x: np.ndarray, w: np.ndarray, r: np.ndarray) -> tuple[csc_matrix, np.ndarray]:
    """``J^T W J`` and ``J^T W r`` summed block by block, so the whole Jacobian never needs to be in memory."""
    a, g = None, np.zeros(len(x))
    for start, jb in jacobian_blocks(jac, x):
        sl = slice(start, start + jb.shape[0])
        jw = diags(w[sl]) @ jb
        g += jw.T @ r[sl]
        ab = (jb.T @ jw).tocsc()
        a = ab if a is None else a + ab
    return a, g


def sparse_lm(fun, jac, x0: np.ndarray, loss: str = "linear", f_scale: float = 1.0, max_nfev: int = 100,
              tol: float = 1e-6) -> np.ndarray:
    """Robust Levenberg-Marquardt on the sparse normal equations, solved directly (SuperLU).

    Minimises ``sum f_scale^2 rho((fun(x) / f_scale)^2) / 2`` like ``least_squares(loss=...)``, by iteratively
    reweighted Gauss-Newton steps ``(J^T W J + lambda diag) dx = -J^T W r``. ``J^T W J`` has one block per
    pair of images that share an edge (the alignment graph's adjacency), so with the session-banded pair
    selection its factorisation grows about linearly with the images; an iterative inner solver (LSMR) needs
    more iterations the longer the graph's chains are, which is what made large refinements super-linear.
    ``jac(x)`` returns the sparse Jacobian or yields it as ``(first_row, csr)`` row blocks, which bounds the
    memory: the normal equations are summed block by block. Stops when the cost falls by less than ``tol``
    relatively, the step is below ``tol`` relative to ``x``, or after ``max_nfev`` evaluations of ``fun``.
    """
    x = np.asarray(x0, dtype=np.float64).copy()
    s2 = float(f_scale) ** 2
    r = fun(x)
    cost = s2 * _loss_cost(loss, r * r / s2)
    lam, nfev = 1e-4, 1
    while nfev < max_nfev:
        a, g = normal_equations(jac, x, _loss_weight(loss, r * r / s2), r)
        d = np.maximum(a.diagonal(), 1e-12)
        if np.abs(g).max() <= tol * max(1.0, cost) * 1e-3:
            break
        improved = False
        while nfev < max_nfev:
            step = spsolve((a + diags(lam * d)).tocsc(), -g)
            if not np.all(np.isfinite(step)):
                lam *= 10.0
                continue
            x_new = x + step
            r_new = fun(x_new)
            nfev += 1
            cost_new = s2 * _loss_cost(loss, r_new * r_new / s2)
            if cost_new < cost:
                done = (cost - cost_new) <= tol * cost or np.linalg.norm(step) <= tol * (np.linalg.norm(x) + tol)
                x, r, cost = x_new, r_new, cost_new
                lam = max(lam / 3.0, 1e-12)
                improved = True
                break
            lam *= 4.0
            if lam > 1e12:
                break
        if not improved or done:
            break
    return x
