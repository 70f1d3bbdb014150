"""Rotation-model bundle adjustment (registration.bundle) against exact rotations and the synthetic time-lapse."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from ptl_core.registration.bundle import (
    RotationRefineOptions,
    camera_matrix,
    estimate_focal,
    nearest_rotation,
    refine_rotations,
    rotation_homography,
)
from ptl_core.synthetic.truth import corner_errors


def rotation_problem(n_images: int, focal: float = 460.0, size: tuple[int, int] = (640, 480), noise: float = 0.3,
                     points_per_edge: int = 200, perturb_deg: tuple[float, float] = (1.0, 3.0), seed: int = 0,
                     columns: int = 4, step: tuple[float, float] = (8.0, 6.0)):
    """Images on a grid of yaw/pitch (a hand-held sweep), their true homographies, noisy matches, a bad start.

    Returns ``(h_true, h_start, sizes, points)``; image 0 is the reference. Edges join grid neighbours
    (right, below, diagonal) with points drawn on the true rays both images see.
    """
    rng = np.random.default_rng(seed)
    w, h = size
    k = camera_matrix(focal, w, h)
    cols = min(columns, n_images)
    rot = {}
    for i in range(n_images):
        yaw, pitch = step[0] * (i % cols), -step[1] * (i // cols)
        jitter = rng.normal(0, 1.0, 3)
        rot[i] = Rotation.from_euler("yxz", [yaw + jitter[0], pitch + jitter[1], jitter[2]], degrees=True).as_matrix()
    r0 = rot[0]
    rot = {i: r0.T @ r for i, r in rot.items()}  # reference at identity
    h_true = {i: rotation_homography(k, r, k) for i, r in rot.items()}
    sizes = {i: (float(w), float(h)) for i in rot}
    points = {}
    for i in range(n_images):
        for j in (i + 1, i + cols, i + cols + 1):
            if j >= n_images or (j == i + 1 and j % cols == 0) or (j == i + cols + 1 and j % cols == 0):
                continue
            # pixels of image i, mapped to image j; keep those landing inside j
            p = rng.uniform([0, 0], [w - 1, h - 1], (2000, 2))
            hij = np.linalg.inv(h_true[j]) @ h_true[i]
            z = np.c_[p, np.ones(len(p))] @ hij.T
            ok = z[:, 2] > 0
            q = z[:, :2] / z[:, 2:]
            ok &= (q[:, 0] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] >= 0) & (q[:, 1] <= h - 1)
            if ok.sum() < 8:
                continue
            sel = np.flatnonzero(ok)[:points_per_edge]
            points[(i, j)] = (p[sel] + rng.normal(0, noise, (len(sel), 2)),
                              q[sel] + rng.normal(0, noise, (len(sel), 2)))
    h_start = {}
    for i, r in rot.items():
        if i == 0:
            h_start[i] = np.eye(3)
            continue
        axis = rng.normal(size=3)
        angle = np.radians(rng.uniform(*perturb_deg))
        dr = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()
        h_start[i] = rotation_homography(k, dr @ r, k)
    return h_true, h_start, sizes, points


def test_nearest_rotation_recovers_a_scaled_rotation():
    r = Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix()
    np.testing.assert_allclose(nearest_rotation(-2.5 * r), r, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_exact_rotations_recovered_to_subpixel(seed):
    h_true, h_start, sizes, points = rotation_problem(12, seed=seed)
    before = corner_errors(h_start, h_true, sizes)
    opts = RotationRefineOptions(max_points_per_edge=200)
    refined, rep = refine_rotations(h_start, 0, sizes, points, opts)
    after = corner_errors(refined, h_true, sizes)
    # the same with the focal known (an EXIF prior of 1e-6): what is left is the rotations' own noise
    known, _ = refine_rotations(h_start, 0, sizes, points, RotationRefineOptions(max_points_per_edge=200,
                                                                                 focal_prior_sigma=1e-6),
                                focal_guess=dict.fromkeys(h_start, 460.0))
    after_known = corner_errors(known, h_true, sizes)
    print(f"\nexact synthetic seed {seed}: corner error before median {before.median():.2f} max {before.max():.2f}"
          f" px; after median {after.median():.3f} max {after.max():.3f} px, focal {rep.focal[0]:.2f} (true 460);"
          f" focal known: median {after_known.median():.3f} max {after_known.max():.3f} px; {rep.seconds:.2f} s")
    assert rep.status == "ok" and rep.n_images == 12 and rep.n_edges == len(points)
    assert before.median() > 5.0  # the start really is off
    # far corners extrapolate beyond every overlap, and a 0.05 % focal error moves them by ~0.5 px
    assert after.median() < 0.3 and after.max() < 1.5
    assert after_known.max() < 0.3
    assert abs(rep.focal[0] / 460.0 - 1) < 0.01
    np.testing.assert_array_equal(refined[0], np.eye(3))
    assert rep.after_median < rep.before_median and rep.after_median < 0.6  # 0.3 px noise on both ends
    assert rep.dropped_edges == [] and rep.weak_images == []


def test_focal_estimated_without_a_guess():
    h_true, _, sizes, points = rotation_problem(8, focal=780.0, seed=2)
    f = estimate_focal(h_true, 0, sizes, points)
    assert abs(f / 780.0 - 1) < 0.03


def test_focal_guess_and_per_image_focals():
    h_true, h_start, sizes, points = rotation_problem(12, seed=3)
    opts = RotationRefineOptions(shared_focal=False, max_points_per_edge=200)
    refined, rep = refine_rotations(h_start, 0, sizes, points, opts, focal_guess=dict.fromkeys(h_start, 490.0))
    assert rep.focal_start == pytest.approx(490.0)
    err = corner_errors(refined, h_true, sizes)
    assert err.median() < 0.3 and err.max() < 1.5
    assert all(abs(f / 460.0 - 1) < 0.02 for f in rep.focal.values())


def test_wrong_edge_dropped_and_weak_image_kept_at_start():
    h_true, h_start, sizes, points = rotation_problem(16, seed=4)
    # a wrong link that verified: points of edge (1, 2) shifted by 40 px
    p, q = points[(1, 2)]
    points[(1, 2)] = (p, q + 40.0)
    # image 15 reached only by a 3-point edge
    for e in [e for e in points if 15 in e]:
        del points[e]
    p, q = points.get((14, 15), (None, None)) if (14, 15) in points else (None, None)
    pa = np.array([[100.0, 100.0], [200.0, 150.0], [300.0, 300.0]])
    qa = (np.c_[pa, np.ones(3)] @ (np.linalg.inv(h_true[15]) @ h_true[7]).T)
    points[(7, 15)] = (pa, qa[:, :2] / qa[:, 2:])
    refined, rep = refine_rotations(h_start, 0, sizes, points, RotationRefineOptions(max_points_per_edge=200))
    err = corner_errors(refined, h_true, sizes)
    assert (1, 2) in rep.dropped_edges
    assert rep.weak_images == [15]
    np.testing.assert_allclose(refined[15], h_start[15] / h_start[15][2, 2])
    assert err.drop(15).median() < 0.3 and err.drop(15).max() < 1.5


def test_jacobian_matches_finite_differences(monkeypatch):
    import ptl_core.registration.bundle as bundle

    h_true, h_start, sizes, points = rotation_problem(6, points_per_edge=10, seed=5)
    seen = {}
    real = bundle.least_squares

    def spy(fun, x0, jac, **kw):
        x = x0 + np.random.default_rng(0).normal(0, 0.02, len(x0))
        seen["analytic"] = jac(x).toarray()
        eps = 1e-6
        seen["numeric"] = np.stack([(fun(x + eps * e) - fun(x - eps * e)) / (2 * eps) for e in np.eye(len(x))], 1)
        return real(fun, x0, jac=jac, **kw)

    monkeypatch.setattr(bundle, "least_squares", spy)
    for shared in (True, False):
        # the spy sits on least_squares: the lsmr solver (the Jacobian is the same for both)
        refine_rotations(h_start, 0, sizes, points, RotationRefineOptions(shared_focal=shared, max_rounds=1,
                                                                          focal_prior_sigma=0.1, solver="lsmr"),
                         focal_guess=dict.fromkeys(h_start, 470.0))
        np.testing.assert_allclose(seen["analytic"], seen["numeric"], rtol=1e-4, atol=1e-4)


def test_bad_input_named():
    with pytest.raises(ValueError, match="reference 7"):
        refine_rotations({0: np.eye(3)}, 7, {0: (10.0, 10.0)}, {})
    with pytest.raises(ValueError, match="no image size"):
        refine_rotations({0: np.eye(3), 1: np.eye(3)}, 0, {0: (10.0, 10.0)}, {})
    with pytest.raises(ValueError, match="principal_point"):
        refine_rotations({0: np.eye(3)}, 0, {0: (10.0, 10.0)}, {}, RotationRefineOptions(principal_point="free"))


def test_focals_from_homography_closed_form():
    from ptl_core.registration.bundle import focals_from_homography

    k = np.diag([350.0, 350.0, 1.0])
    r = Rotation.from_euler("yx", [20, 5], degrees=True).as_matrix()
    f0, f1 = focals_from_homography(k @ r @ np.linalg.inv(k))
    assert f0 == pytest.approx(350.0, rel=1e-6) and f1 == pytest.approx(350.0, rel=1e-6)


def test_synthetic_timelapse_registration_refined(tiny_synth, tmp_path):
    """Chained COLMAP homographies of the synthetic time-lapse, refined as rotations, against the truth."""
    from ptl_core import synthetic
    from ptl_core.catalog import ingest
    from ptl_core.project import Project
    from ptl_core.registration import RegistrationOptions, register
    from ptl_core.registration.database import read_inlier_points
    from ptl_core.registration.features import colmap_names

    out = tiny_synth
    ingest(out / "images", tmp_path / "p")
    project = Project(tmp_path / "p")
    opts = RegistrationOptions()
    opts.features.max_image_size = 320
    opts.refine.enabled = False  # chained only
    register(project, opts)

    reg, cat = project.read("registration"), project.read("catalog")
    edges = pd.read_parquet(project.graph_dir / "edges.parquet")
    names = colmap_names(cat)
    id_of_name = {names[i]: int(i) for i in cat["image_id"]}
    ok = reg[reg["registered"]]
    h = dict(zip(ok["image_id"].astype(int), ok[[f"h{k}" for k in range(9)]].to_numpy(float).reshape(-1, 3, 3),
                 strict=True))
    reference = int(ok.loc[ok["image"] == ok["reference"].iloc[0], "image_id"].iloc[0])
    sizes = {int(i): (float(w), float(hh)) for i, w, hh in zip(cat["image_id"], cat["width"], cat["height"],
                                                                strict=True)}
    points = read_inlier_points(project.colmap_db, id_of_name,
                                zip(edges["image_id1"].astype(int), edges["image_id2"].astype(int), strict=True),
                                max_per_pair=60)
    truth = synthetic.load_truth(out).set_index("image")
    image_of = dict(zip(cat["image_id"].astype(int), cat["image"], strict=True))
    t_img = {i: synthetic.truth_homography(truth.loc[image_of[i]]) for i in h}
    h_true = {i: np.linalg.inv(t_img[reference]) @ t_img[i] for i in h}
    assert len(h) == len(cat) == 9 and len(points) >= 8

    refined, rep = refine_rotations(h, reference, sizes, points)
    chained, after = corner_errors(h, h_true, sizes), corner_errors(refined, h_true, sizes)
    f_true = float(json.loads((out / "scene.json").read_text())["K"][0][0])
    print(f"\nsynthetic time-lapse, {len(h)} images, {rep.n_edges} edges, {rep.n_points} points: corner error "
          f"chained median {chained.median():.3f} max {chained.max():.3f} px -> rotations median "
          f"{after.median():.3f} max {after.max():.3f} px; focal {rep.focal[reference]:.2f} (true {f_true:.2f}); "
          f"residual median {rep.before_median:.3f} -> {rep.after_median:.3f} px; {rep.seconds:.2f} s")
    assert rep.status == "ok" and rep.weak_images == []
    assert after.median() < 0.5 and after.max() < 1.5
    assert after.median() < 0.5 * chained.median() and after.max() < 0.5 * chained.max()
    assert abs(rep.focal[reference] / f_true - 1) < 0.01
    np.testing.assert_array_equal(refined[reference], np.eye(3))


def test_direct_solver_agrees_with_lsmr():
    """The sparse direct LM (default) and least_squares' LSMR trust region reach the same refinement."""
    h_true, h_start, sizes, points = rotation_problem(12, points_per_edge=30, seed=11)
    out = {s: refine_rotations(h_start, 0, sizes, points, RotationRefineOptions(solver=s))[0]
           for s in ("direct", "lsmr")}
    assert corner_errors(out["direct"], out["lsmr"], sizes).max() < 0.05
    err = {s: corner_errors(h, h_true, sizes) for s, h in out.items()}
    assert err["direct"].median() <= err["lsmr"].median() + 0.02 and err["direct"].max() < 2.0


def test_sparse_lm_matches_least_squares_with_a_robust_loss():
    from scipy.optimize import least_squares
    from scipy.sparse import csr_matrix

    from ptl_core.registration.refine import sparse_lm

    rng = np.random.default_rng(2)
    t = np.linspace(0, 1, 200)
    y = 2.0 * np.exp(-1.5 * t) + 0.3 + rng.normal(0, 0.01, t.size)
    y[::17] += 1.0  # outliers

    def fun(x):
        return x[0] * np.exp(-x[1] * t) + x[2] - y

    def jac(x):
        e = np.exp(-x[1] * t)
        return csr_matrix(np.c_[e, -x[0] * t * e, np.ones_like(t)])

    for loss in ("linear", "soft_l1", "cauchy", "huber"):
        ref = least_squares(fun, [1.0, 1.0, 0.0], jac=lambda x: jac(x).toarray(), loss=loss, f_scale=0.05,
                            xtol=1e-12, ftol=1e-12, gtol=1e-12).x
        got = sparse_lm(fun, jac, np.array([1.0, 1.0, 0.0]), loss=loss, f_scale=0.05, tol=1e-12)
        np.testing.assert_allclose(got, ref, atol=1e-5, err_msg=loss)


@pytest.mark.parametrize("shared", [True, False])
def test_blocks_of_the_jacobian_give_the_same_solve(shared):
    """The normal equations summed over row blocks (bounded memory) equal those of the whole Jacobian."""
    from ptl_core.registration.refine import RefineOptions, refine_homographies

    h_true, h_start, sizes, points = rotation_problem(9, points_per_edge=40, seed=12)
    guess = dict.fromkeys(h_start, 470.0)
    out = {b: refine_rotations(h_start, 0, sizes, points, RotationRefineOptions(
        shared_focal=shared, focal_prior_sigma=0.1, points_per_block=b), focal_guess=guess)[0]
        for b in (7, 10**7)}  # 7: many blocks, a block boundary inside an edge; 10**7: one block
    assert corner_errors(out[7], out[10**7], sizes).max() < 1e-6
    assert corner_errors(out[7], h_true, sizes).median() < 0.5
    free = {b: refine_homographies(h_start, 0, sizes, points, RefineOptions(points_per_block=b))[0]
            for b in (7, 10**7)}
    assert corner_errors(free[7], free[10**7], sizes).max() < 1e-6


def test_local_solve_holds_earlier_rotations_and_focal():
    """New images solved as rotations against held ones under the earlier focal; the held ones do not move."""
    h_true, h_start, sizes, points = rotation_problem(12, seed=13)
    new = {10, 11}
    start = {i: (h_start[i] if i in new else h_true[i]) for i in h_true}
    held = set(h_true) - new - {0}
    with pytest.raises(ValueError, match="focal"):
        refine_rotations(start, 0, sizes, points, RotationRefineOptions(), fixed=held)
    refined, rep = refine_rotations(start, 0, sizes, points, RotationRefineOptions(), fixed=held, focal=460.0)
    before = corner_errors(start, h_true, sizes)
    err = corner_errors(refined, h_true, sizes)
    assert before[sorted(new)].min() > 5.0  # the start of the new ones is far off
    assert err[sorted(new)].max() < 0.5
    assert err[sorted(held)].max() < 1e-6
    assert set(rep.focal.values()) == {460.0}
    # only edges with a new image were used
    assert rep.n_edges == sum(1 for e in points if set(e) & new)
