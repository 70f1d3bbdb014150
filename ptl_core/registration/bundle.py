"""Rotation-model bundle adjustment: every image as a rotation of one camera about its centre.

A hand-held panorama is taken by a camera turning about (nearly) one point, so image ``i``'s pixels map to
the reference's by ``H_i = K_ref R_i K_i^-1`` with ``R_ref = I`` (Szeliski & Shum 1997; the model of Hugin's
and OpenCV's ``stitching_detail`` bundle adjusters). That is 3 parameters per image plus the focal length(s)
instead of a free homography's 8, so poorly overlapping pairs cannot bend the solution the way chained or
freely refined homographies drift.

For every edge ``(a, b)`` and each inlier correspondence ``(p, q)`` the residuals are the symmetric transfer
errors in pixels: ``pi(K_b R_b^T R_a K_a^-1 p) - q`` in image b and ``pi(K_a R_a^T R_b K_b^-1 q) - p`` in
image a. Principal points are the image centres ``((w-1)/2, (h-1)/2)`` (OpenCV pixel centres). The unknowns are
a rotation vector per image, applied on the left of its start rotation (``R_i = exp([w_i]) R_i0``, so they stay
small), and the log focal length (one shared, or one per image). ``scipy.optimize.least_squares`` (trust-region
reflective, LSMR) gets an analytic sparse Jacobian: ``dR = [J_l(w) dw]_x R`` with the SO(3) left Jacobian, so
each residual row has 6 rotation entries plus the focal(s), and thousands of images stay feasible.

Start: the focal from ``focal_guess`` (e.g. EXIF) or, without one, the candidate with the lowest residual among
Shum & Szeliski's closed form (``focals_from_homography``) on the start's pairwise homographies and a
logarithmic grid; rotations are ``K_ref^-1 H_i K_i`` projected to the nearest rotation (SVD).

Robustness follows :mod:`.refine`: edges off by more than ``max_edge_error`` at the start are left out, a
convex-loss solve at a scale near the start's error is followed by a redescending one at ``f_scale`` pixels,
and, in rounds, edges whose median residual stays above ``final_edge_error`` (and at least half the worst) are
left out. An image left with fewer than ``min_points_per_image`` correspondences (a single weak edge, or none
after dropping) is not solved for: it keeps its start homography and is reported in ``weak_images``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix, csr_matrix
from scipy.spatial.transform import Rotation

from ..homography import apply_homography, normalize
from ..options import require
from .refine import RefineReport, RobustSolveOptions, full_jacobian, residual_stats, row_blocks, sparse_lm


@dataclass
class RotationRefineOptions(RobustSolveOptions):
    """Settings of the rotation-model bundle adjustment (the shared ones: :class:`.refine.RobustSolveOptions`).

    Parameters
    ----------
    enabled : bool
        Run it at all.
    shared_focal : bool
        One focal length for all images (one phone, one zoom); otherwise one per image.
    principal_point : str
        Only ``"centre"``: ``((w-1)/2, (h-1)/2)`` of each image, fixed (phones do not report it and it is poorly
        constrained by rotations alone).
    min_points_per_image : int
        Images with fewer correspondences in all their edges together are left at their start.
    max_nfev : int
        Most function evaluations per solve.
    focal_prior_sigma : float or None
        With ``focal_guess`` given: a prior on the log focal length with this standard deviation (e.g. 0.05 for
        5 %), weighted like one pixel residual per sigma. None: the guess is only the start.
    lsmr_tol : float
        Tolerance of the inner LSMR solves. The focal length and the rotations are strongly correlated (a
        longer focal looks much like larger turns); with LSMR's default 1e-6 the steps along that direction
        were measured to crawl for 100 evaluations and leave the focal 0.1 % off; with 1e-12 it converges in a
        few (1e-14: same result, 3x slower).
    """

    enabled: bool = True
    shared_focal: bool = True
    principal_point: str = "centre"
    min_points_per_image: int = 6
    max_nfev: int = 100
    focal_prior_sigma: float | None = None
    lsmr_tol: float = 1e-12

    def validate(self) -> None:
        """Raise ValueError naming the first option with a bad value."""
        super().validate()
        require(self.principal_point == "centre", self, "principal_point", "'centre' (the only one supported)")
        require(self.min_points_per_image >= 1, self, "min_points_per_image", "a count >= 1")
        require(self.max_nfev >= 1, self, "max_nfev", "a count >= 1")
        require(self.focal_prior_sigma is None or self.focal_prior_sigma > 0, self, "focal_prior_sigma",
                "None or a positive standard deviation")
        require(self.lsmr_tol > 0, self, "lsmr_tol", "a positive tolerance")


@dataclass
class RotationRefineReport(RefineReport):
    """A ``RefineReport`` plus what only the rotation model knows."""

    focal: dict[int, float] = field(default_factory=dict)
    focal_start: float = float("nan")
    weak_images: list[int] = field(default_factory=list)


def camera_matrix(focal: float, width: float, height: float) -> np.ndarray:
    """``K`` with the principal point at the image centre, OpenCV pixel centres (``(w-1)/2, (h-1)/2``)."""
    return np.array([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]])


def nearest_rotation(m: np.ndarray) -> np.ndarray:
    """The rotation closest (Frobenius) to ``m`` up to scale and sign."""
    if np.linalg.det(m) < 0:
        m = -m
    u, _, vt = np.linalg.svd(m)
    r = u @ vt
    if np.linalg.det(r) < 0:  # a reflection: flip the weakest direction
        u[:, -1] *= -1
        r = u @ vt
    return r


def rotation_homography(k_ref: np.ndarray, r: np.ndarray, k_img: np.ndarray) -> np.ndarray:
    """``K_ref R K_img^-1`` normalised so ``H[2, 2] == 1`` (image pixels -> reference pixels)."""
    return normalize(k_ref @ r @ np.linalg.inv(k_img))


def _skew(v: np.ndarray) -> np.ndarray:
    s = np.zeros(v.shape[:-1] + (3, 3))
    s[..., 0, 1], s[..., 0, 2] = -v[..., 2], v[..., 1]
    s[..., 1, 0], s[..., 1, 2] = v[..., 2], -v[..., 0]
    s[..., 2, 0], s[..., 2, 1] = -v[..., 1], v[..., 0]
    return s


def _left_jacobian(w: np.ndarray) -> np.ndarray:
    """SO(3) left Jacobians of rotation vectors ``w`` (n, 3): ``d exp([w]) = [J_l(w) dw]_x exp([w])``."""
    theta = np.linalg.norm(w, axis=1)[:, None, None]
    k = _skew(w)
    small = theta < 1e-6
    t = np.where(small, 1.0, theta)
    a = np.where(small, 0.5, (1 - np.cos(t)) / t**2)
    b = np.where(small, 1.0 / 6.0, (t - np.sin(t)) / t**3)
    return np.eye(3)[None] + a * k + b * (k @ k)


def transfer_errors(h: dict[int, np.ndarray], points: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]],
                    ) -> dict[tuple[int, int], np.ndarray]:
    """Per edge, the symmetric transfer errors (pixels): ``|pi(H_b^-1 H_a p) - q|`` then ``|pi(H_a^-1 H_b q) - p|``."""
    out = {}
    for (a, b), (p, q) in points.items():
        if a in h and b in h:
            h_ab = np.linalg.inv(h[b]) @ h[a]
            with np.errstate(divide="ignore", invalid="ignore"):
                e = np.r_[np.linalg.norm(apply_homography(h_ab, p) - q, axis=1),
                          np.linalg.norm(apply_homography(np.linalg.inv(h_ab), q) - p, axis=1)]
            out[(a, b)] = np.where(np.isfinite(e), e, 1e9)
    return out


def _rotation_start(h: dict[int, np.ndarray], reference: int, sizes: dict[int, tuple[float, float]],
                    focal: dict[int, float]) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
    """Camera matrices and the nearest rotations ``R_i`` of the start homographies under these focals."""
    k = {i: camera_matrix(focal[i], *sizes[i]) for i in h}
    k_ref_inv = np.linalg.inv(k[reference])
    r = {i: (np.eye(3) if i == reference else nearest_rotation(k_ref_inv @ h[i] @ k[i])) for i in h}
    return k, r


def _homographies(k: dict[int, np.ndarray], r: dict[int, np.ndarray], reference: int) -> dict[int, np.ndarray]:
    out = {i: rotation_homography(k[reference], r[i], k[i]) for i in r}
    out[reference] = np.eye(3)
    return out


def _focal_candidate(d1: float, d2: float, v1: float, v2: float) -> float:
    v1, v2 = max(v1, v2), min(v1, v2)
    if v1 > 0 and v2 > 0:
        return float(np.sqrt(v1 if abs(d1) > abs(d2) else v2))
    return float(np.sqrt(v1)) if v1 > 0 else float("nan")


def focals_from_homography(h: np.ndarray) -> tuple[float, float]:
    """Focal lengths ``(f0, f1)`` of a rotation homography with principal points at the origin (NaN: none).

    Shum & Szeliski's closed form, as OpenCV's ``cv2.detail.focalsFromHomography`` (whose Python binding
    cannot return its outputs: it asks for them as arguments).
    """
    h = np.asarray(h, float).ravel()
    with np.errstate(divide="ignore", invalid="ignore"):
        d1, d2 = h[6] * h[7], (h[7] - h[6]) * (h[7] + h[6])
        f1 = _focal_candidate(d1, d2, -(h[0] * h[1] + h[3] * h[4]) / d1,
                              (h[0] ** 2 + h[3] ** 2 - h[1] ** 2 - h[4] ** 2) / d2)
        d1, d2 = h[0] * h[3] + h[1] * h[4], h[0] ** 2 + h[1] ** 2 - h[3] ** 2 - h[4] ** 2
        f0 = _focal_candidate(d1, d2, -h[2] * h[5] / d1, (h[5] ** 2 - h[2] ** 2) / d2)
    return f0, f1


def estimate_focal(h: dict[int, np.ndarray], reference: int, sizes: dict[int, tuple[float, float]],
                   points: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]], max_edges: int = 300) -> float:
    """One focal length (pixels) for all images from start homographies and their correspondences.

    Candidates: ``focals_from_homography`` of every edge's start homography (principal points moved to
    the origin first, as it assumes) and a logarithmic grid from 0.3 to 5 times the longer image side; the
    winner has the lowest median transfer error once every start homography is replaced by its nearest
    rotation under that focal. At most ``max_edges`` edges (evenly strided) are used.
    """
    side = float(np.median([max(sizes[i]) for i in h]))
    cands = list(side * np.geomspace(0.3, 5.0, 25))
    # a few hundred edges tell the focal as well as thousands, and the score loops over them
    keys = [e for e in points if e[0] in h and e[1] in h]
    keys = keys[:: max(1, len(keys) // max_edges)]
    points = {e: points[e] for e in keys}
    closed = []
    for a, b in keys:
        ta, tb = camera_matrix(1.0, *sizes[a]), camera_matrix(1.0, *sizes[b])
        h_ab = np.linalg.inv(tb) @ np.linalg.inv(h[b]) @ h[a] @ ta
        f0, f1 = focals_from_homography(normalize(h_ab))
        if np.isfinite(f0) and np.isfinite(f1):
            closed.append(float(np.sqrt(f0 * f1)))
    if closed:  # their median and spread, not each of them
        cands += list(np.percentile(closed, [10, 25, 50, 75, 90]))
    cands = [c for c in cands if 0.1 * side < c < 20 * side]

    def score(f: float) -> float:
        k, r = _rotation_start(h, reference, sizes, dict.fromkeys(h, f))
        e = transfer_errors(_homographies(k, r, reference), points)
        return float(np.median(np.concatenate(list(e.values())))) if e else 0.0

    scores = np.array([score(c) for c in cands])
    best = cands[int(np.argmin(scores))]
    # polish on a fine grid around the winner (the score is cheap: no solve)
    fine = best * np.geomspace(0.9, 1.1, 21)
    return float(fine[int(np.argmin([score(c) for c in fine]))])


def refine_rotations(h: dict[int, np.ndarray], reference: int, sizes: dict[int, tuple[float, float]],
                     points: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]],
                     options: RotationRefineOptions | None = None,
                     focal_guess: dict[int, float] | None = None, fixed: set[int] | None = None,
                     focal: float | None = None,
                     ) -> tuple[dict[int, np.ndarray], RotationRefineReport]:
    """Refine homographies to the reference as rotations of one camera: ``H_i = K_ref R_i K_i^-1``.

    Parameters
    ----------
    h : dict
        image_id -> 3x3 start homography (image pixels -> reference pixels, OpenCV convention), e.g. chained.
    reference : int
        image_id of the reference (``R = I``; its homography stays exactly the identity).
    sizes : dict
        image_id -> (width, height) in pixels.
    points : dict
        ``(a, b) -> (p, q)``: inlier correspondences of graph edges, (n, 2) OpenCV pixels in images a and b.
    options : RotationRefineOptions
    focal_guess : dict, optional
        image_id -> focal length in pixels (e.g. from EXIF ``focal_35mm``); the start, and with
        ``options.focal_prior_sigma`` a prior. Without it the focal is estimated from ``h``.
    fixed : set of int, optional
        Images whose rotations stay as given (besides the reference): a local refinement of the others
        against them, e.g. a few photos added to a registered project. Edges between two fixed images are
        left out. Needs ``focal``: their rotations are only defined under the focal they were solved with.
    focal : float, optional
        Hold the (shared) focal length at this value instead of solving for it.

    Returns
    -------
    (dict, RotationRefineReport)
        Refined homographies for every image of ``h`` and the before/after symmetric transfer errors (pixels).
    """
    options = options or RotationRefineOptions()
    options.validate()
    if reference not in h:
        raise ValueError(f"the reference {reference} has no start homography")
    missing = [i for i in h if i not in sizes]
    if missing:
        raise ValueError(f"no image size for images {missing[:10]}")
    if fixed and focal is None:
        raise ValueError("holding images fixed needs the focal length their rotations were solved with")
    held = {int(i) for i in (fixed or ()) if i in h} | {reference}
    t0 = time.perf_counter()
    rep = RotationRefineReport()
    h = {int(k): normalize(v) for k, v in h.items()}
    h[reference] = np.eye(3)
    edges = {(int(a), int(b)): (np.asarray(p, float), np.asarray(q, float)) for (a, b), (p, q) in points.items()
             if a in h and b in h and a != b and len(p) and not (a in held and b in held)}
    edges = options.subsample(edges)
    start_err = transfer_errors(h, edges)
    rep.before_median, rep.before_p95 = residual_stats(start_err)
    rep.n_images = len(h)
    dropped = [e for e, r in start_err.items() if np.median(r) > options.max_edge_error]
    for e in dropped:
        edges.pop(e)
    if not options.enabled or not edges:
        rep.after_median, rep.after_p95 = rep.before_median, rep.before_p95
        rep.finish(edges, dropped, t0, "ok" if options.enabled else "disabled")
        return h, rep

    if focal is not None:
        guess, f_start = {}, float(focal)
    elif focal_guess:
        guess = {i: float(focal_guess[i]) for i in h if i in focal_guess and np.isfinite(focal_guess[i])}
        f_start = float(np.median(list(guess.values()))) if guess else estimate_focal(h, reference, sizes, edges)
    else:
        guess = {}
        f_start = estimate_focal(h, reference, sizes, edges)
    solve_focal = focal is None
    focal = {i: (f_start if options.shared_focal or not solve_focal else guess.get(i, f_start)) for i in h}
    rep.focal_start = f_start
    k, r = _rotation_start(h, reference, sizes, focal)

    f_first = options.first_scale([start_err[e] for e in edges])
    weak: list[int] = []
    for round_ in range(options.max_rounds):
        edges, weak = _strong_part(edges, h, held, options.min_points_per_image)
        for scale, loss in ((f_first, options.first_loss), (options.f_scale, options.loss)):
            r, focal = _solve(r, focal, held, sizes, edges, options, scale, loss, guess, solve_focal)
        k = {i: camera_matrix(focal[i], *sizes[i]) for i in h}
        bad = options.inconsistent_edges(transfer_errors(_homographies(k, r, reference), edges), round_)
        if not bad:
            break
        dropped += bad
        for e in bad:
            edges.pop(e)

    out = _homographies(k, r, reference)
    for i in weak:
        out[i] = h[i]
    rep.weak_images = sorted(weak)
    rep.after_median, rep.after_p95 = residual_stats(transfer_errors(out, edges))
    rep.focal = {i: float(focal[i]) for i in h}
    rep.finish(edges, dropped, t0)
    return out, rep


def _strong_part(edges: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]], h: dict[int, np.ndarray],
                 held: set[int], min_points: int) -> tuple[dict, list[int]]:
    """Leave out images with too few correspondences (and their edges), until none is left; return the weak.
    ``held`` images (the reference, fixed ones) are never left out: they do not move.

    One edge with a handful of points fixes a rotation only loosely and its noise goes straight into that
    image; such an image keeps its start instead of being solved for.
    """
    edges = dict(edges)
    weak: list[int] = []
    while True:
        count = dict.fromkeys(h, 0)
        for (a, b), (p, _) in edges.items():
            count[a] += len(p)
            count[b] += len(p)
        new = [i for i, c in count.items() if c < min_points and i not in held and i not in weak]
        if not new:
            return edges, weak
        weak += new
        edges = {e: pq for e, pq in edges.items() if e[0] not in new and e[1] not in new}


def _solve(r: dict[int, np.ndarray], focal: dict[int, float], held: set[int],
           sizes: dict[int, tuple[float, float]], edges: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]],
           options: RotationRefineOptions, f_scale: float, loss: str, guess: dict[int, float],
           solve_focal: bool = True) -> tuple[dict[int, np.ndarray], dict[int, float]]:
    """One robust least-squares solve over the rotations (and log focals, with ``solve_focal``) of the images
    in ``edges``; ``held`` (the reference among them) keep theirs."""
    active = sorted({i for e in edges for i in e})
    free = [i for i in active if i not in held]
    if not free:
        return r, focal
    rcol = {i: 3 * c for c, i in enumerate(free)}
    n_rot = 3 * len(free)
    fimg = [active[0]] if options.shared_focal else active
    fcol = {i: n_rot + (0 if options.shared_focal else c) for c, i in enumerate(active)}
    n_par = n_rot + (len(fimg) if solve_focal else 0)
    slot = {i: c for c, i in enumerate(active)}
    r0 = np.stack([r[i] for i in active])
    s0 = np.log(np.array([focal[i] for i in active]))
    centre = np.array([[(sizes[i][0] - 1) / 2, (sizes[i][1] - 1) / 2] for i in active])

    # both directions of every correspondence: p (src image) observed as q in the dst image
    src, dst, pts, obs = [], [], [], []
    for (a, b), (p, q) in edges.items():
        for i, j, x, y in ((a, b, p, q), (b, a, q, p)):
            src.append(np.full(len(x), slot[i]))
            dst.append(np.full(len(x), slot[j]))
            pts.append(x)
            obs.append(y)
    src, dst = np.concatenate(src), np.concatenate(dst)
    pts, obs = np.concatenate(pts), np.concatenate(obs)
    n = len(src)
    free_slot = np.array([slot[i] for i in free])
    prior_slots, prior_target = np.zeros(0, int), np.zeros(0)
    if options.focal_prior_sigma is not None and guess and solve_focal:
        if options.shared_focal:
            prior_slots, prior_target = np.array([0]), np.log([np.median(list(guess.values()))])
        else:
            with_guess = [i for i in active if i in guess]
            prior_slots = np.array([slot[i] for i in with_guess], dtype=int)
            prior_target = np.log([guess[i] for i in with_guess])
    n_prior = len(prior_slots)

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        w = np.zeros((len(active), 3))
        w[free_slot] = x[:n_rot].reshape(-1, 3)
        rot = Rotation.from_rotvec(w).as_matrix() @ r0  # held images: w = 0, their start (the reference: I)
        if not solve_focal:
            s = s0
        else:
            s = np.full(len(active), x[n_rot]) if options.shared_focal else x[n_rot:]
        return w, rot, s

    col_of_slot = np.full(len(active), -1)
    col_of_slot[free_slot] = [rcol[i] for i in free]
    fcol_of_slot = np.array([fcol[i] for i in active])

    def model(x: np.ndarray, sl: slice):
        w, rot, s = unpack(x)
        f = np.exp(s)
        s_, d_ = src[sl], dst[sl]
        u = np.c_[(pts[sl] - centre[s_]) / f[s_, None], np.ones(len(s_))]
        v = np.einsum("nij,nj->ni", rot[s_], u)
        wv = np.einsum("nji,nj->ni", rot[d_], v)  # R_dst^T v
        xy = f[d_, None] * wv[:, :2] / wv[:, 2:] + centre[d_]
        return w, rot, f, u, v, wv, xy

    def fun(x: np.ndarray) -> np.ndarray:
        res = np.concatenate([(model(x, sl)[-1] - obs[sl]).ravel()
                              for sl in row_blocks(n, options.points_per_block)])
        if n_prior:
            _, _, s = unpack(x)
            res = np.r_[res, (s[prior_slots] - prior_target) / options.focal_prior_sigma]
        return res

    def jac(x: np.ndarray):
        # the Jacobian in row blocks (see refine.sparse_lm), each built from its own values and indices
        for sl in row_blocks(n, options.points_per_block):
            w, rot, f, u, v, wv, _ = model(x, sl)
            s_, d_ = src[sl], dst[sl]
            m = len(s_)
            jl = _left_jacobian(w)
            fd = f[d_]
            proj = np.zeros((m, 2, 3))
            proj[:, 0, 0] = proj[:, 1, 1] = fd / wv[:, 2]
            proj[:, :, 2] = -fd[:, None] * wv[:, :2] / wv[:, 2:] ** 2
            rdt = np.transpose(rot[d_], (0, 2, 1))
            # dw/dw_src = -R_dst^T [v]_x J_src,  dw/dw_dst = R_dst^T [v]_x J_dst
            a = proj @ rdt @ _skew(v)
            rows = np.arange(2 * m).reshape(m, 2)
            r_, c_, v_ = [], [], []
            for sign, idx in ((-1.0, s_), (1.0, d_)):
                keep = np.isin(idx, free_slot)
                k = int(keep.sum())
                r_.append(np.broadcast_to(rows[keep][:, :, None], (k, 2, 3)).ravel())
                c_.append(np.broadcast_to(col_of_slot[idx[keep]][:, None, None] + np.arange(3), (k, 2, 3)).ravel())
                v_.append((sign * (a[keep] @ jl[idx[keep]])).ravel())
            if solve_focal:
                # d/ds_src: u moves by -(u0, u1, 0); d/ds_dst: xy - c scales with f
                du = -np.c_[u[:, :2], np.zeros(m)]
                d_src = np.einsum("nij,nj->ni", proj @ rdt @ rot[s_], du)
                d_dst = fd[:, None] * wv[:, :2] / wv[:, 2:]
                r_ += [rows.ravel(), rows.ravel()]
                if options.shared_focal:  # one column for both terms (coo -> csr sums the duplicates)
                    c_ += [np.full(2 * m, n_rot), np.full(2 * m, n_rot)]
                else:
                    c_ += [np.repeat(fcol_of_slot[s_], 2), np.repeat(fcol_of_slot[d_], 2)]
                v_ += [d_src.ravel(), d_dst.ravel()]
            yield 2 * sl.start, coo_matrix((np.concatenate(v_), (np.concatenate(r_), np.concatenate(c_))),
                                           shape=(2 * m, n_par)).tocsr()
        if n_prior:
            yield 2 * n, csr_matrix((np.full(n_prior, 1.0 / options.focal_prior_sigma),
                                     (np.arange(n_prior), fcol_of_slot[prior_slots])), shape=(n_prior, n_par))

    x0 = np.r_[np.zeros(n_rot), (s0[:1] if options.shared_focal else s0) if solve_focal else []]
    if options.solver == "direct":
        x_opt = sparse_lm(fun, jac, x0, loss=loss, f_scale=f_scale, max_nfev=options.max_nfev, tol=options.tol)
    else:
        x_opt = least_squares(fun, x0, jac=full_jacobian(jac), method="trf", tr_solver="lsmr", loss=loss,
                              f_scale=f_scale, x_scale=1.0, max_nfev=options.max_nfev, ftol=options.tol,
                              xtol=options.tol, gtol=options.tol,
                              tr_options={"atol": options.lsmr_tol, "btol": options.lsmr_tol}).x
    _, rot, s = unpack(x_opt)
    r_out, f_out = dict(r), dict(focal)
    for i in active:
        r_out[i] = rot[slot[i]]
    for i in r if solve_focal else ():  # a held focal stays exactly as given
        if options.shared_focal:
            f_out[i] = float(np.exp(s[0]))
        elif i in slot:
            f_out[i] = float(np.exp(s[slot[i]]))
    return r_out, f_out
