"""Time splatting: rasteriser, label covariance, training, baselines, save/load, export, resume, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ptl_core.splat import baselines, export, train
from ptl_core.splat.data import SplatDataError, TrainingSet, moving_shadow_scene
from ptl_core.splat.evaluate import heldout_scores, intrinsic_scores
from ptl_core.splat.model import (
    ModelFileError,
    ldl_matrices,
    ldl_solve_norm,
    load_model,
    save_model,
    wrapped_difference,
)
from ptl_core.splat.raster import conic_from_scales, rasterize_dense, rasterize_tiles, rasterize_windows


def _random_gaussians(n=40, h=18, w=23, seed=0):
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 2, generator=g, dtype=torch.float64) * torch.tensor([w + 4.0, h + 4.0]) - 2)
    scales = torch.rand(n, 2, generator=g, dtype=torch.float64) * 3 + 0.3
    angles = torch.rand(n, generator=g, dtype=torch.float64) * 3
    amps = torch.randn(n, 3, generator=g, dtype=torch.float64)
    return means, scales, angles, amps


@pytest.mark.parametrize("fn", [rasterize_windows, rasterize_tiles])
def test_rasterisers_match_dense_forward_and_gradients(fn):
    h, w = 18, 23
    means, scales, angles, amps = _random_gaussians(h=h, w=w)
    means.requires_grad_(True)
    amps.requires_grad_(True)
    scales.requires_grad_(True)
    conic, half = conic_from_scales(scales, angles)
    go = torch.randn(3, h, w, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    dense = rasterize_dense(means, conic, amps, h, w)
    fast = fn(means, conic, amps, half, h, w)
    assert dense.abs().max() > 0.1  # the scene is not empty
    assert torch.allclose(dense, fast, atol=1e-12)
    gd = torch.autograd.grad((dense * go).sum(), (means, amps, scales), retain_graph=True)
    gf = torch.autograd.grad((fast * go).sum(), (means, amps, scales))
    for a, b in zip(gd, gf, strict=True):
        assert torch.allclose(a, b, atol=1e-10)


def test_window_rasteriser_gradcheck():
    means, scales, angles, amps = _random_gaussians(n=5, h=7, w=8, seed=3)
    conic, half = conic_from_scales(scales, angles)
    conic = conic.detach().requires_grad_(True)
    means.requires_grad_(True)
    amps.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda m, c, a: rasterize_windows(m, c, a, half, 7, 8), (means, conic, amps),
                                    eps=1e-6, atol=1e-5)


def test_ldl_gives_positive_definite_covariances_and_matching_norms():
    g = torch.Generator().manual_seed(0)
    n, k = 50, 4
    lower = torch.randn(n, k * (k - 1) // 2, generator=g, dtype=torch.float64) * 2
    diag = torch.exp(torch.randn(n, k, generator=g, dtype=torch.float64))
    cov, prec = ldl_matrices(lower, diag)
    assert torch.linalg.eigvalsh(cov).min() > 0
    assert torch.allclose(cov @ prec, torch.eye(k, dtype=torch.float64).expand(n, k, k), atol=1e-8)
    assert (cov - torch.diag_embed(torch.diagonal(cov, dim1=1, dim2=2))).abs().max() > 0.1  # really full
    dl = torch.randn(n, k, generator=g, dtype=torch.float64)
    expected = torch.einsum("ni,nij,nj->n", dl, prec, dl)
    assert torch.allclose(ldl_solve_norm(dl, lower, diag), expected, rtol=1e-9)


def test_wrapped_label_differences():
    periodic = torch.tensor([False, True])
    a = torch.tensor([[0.95, 0.95]])
    b = torch.tensor([[0.05, 0.05]])
    d = wrapped_difference(a, b, periodic)
    assert torch.allclose(d, torch.tensor([[0.9, -0.1]]), atol=1e-6)
    assert torch.allclose(wrapped_difference(b, a, periodic), torch.tensor([[-0.9, 0.1]]), atol=1e-6)


def _two_image_set():
    h, w = 16, 20
    yy, xx = np.mgrid[0:h, 0:w]
    a = np.stack([0.4 + 0.15 * np.sin(xx / 3.0), 0.4 + 0.15 * np.cos(yy / 4.0), 0.3 + 0.1 * np.sin((xx + yy) / 5.0)],
                 -1).astype(np.float32)
    b = a.copy()
    b[4:12, 5:15] = (0.7, 0.2, 0.1)
    import pandas as pd

    labels = pd.DataFrame({"session": [0, 1], "t": [0.0, 1.0], "sun_azimuth": [180.0, 180.0],
                           "sun_altitude": [40.0, 40.0], "cloud_cover": [50.0, 50.0]})
    return TrainingSet(np.stack([a, b]), np.ones((2, h, w), bool), labels)


def test_tiny_model_learns_a_two_image_blend():
    data = _two_image_set()
    opts = train.TrainOptions(gaussians=300, iterations=200, long_side=20, densify_every=0, coarse_fraction=0,
                              label_noise=0.0, reflectance_min_sigma_t=0.05, checkpoint_every=0)
    model = train.fit(data, opts)
    from ptl_core.splat.evaluate import render_like

    for i in range(2):
        img = render_like(model, data, i)["image"]
        other = data.images[1 - i]
        err_own = np.abs(img - data.images[i]).mean()
        assert err_own < 0.03
        assert err_own < 0.5 * np.abs(img - other).mean()  # it tells the two moments apart


@pytest.fixture(scope="module")
def shadow_fit():
    data, scene, truth = moving_shadow_scene(n_images=20, height=30, width=40, seed=2)
    held = [4, 10, 15]
    tr, te = data.split(held)
    keep = np.nonzero(~np.isin(data.sessions, held))[0]
    opts = train.TrainOptions(gaussians=1000, iterations=450, long_side=40, densify_every=100,
                              checkpoint_every=0)
    model = train.fit(tr, opts)
    return model, tr, te, {k: v[keep] for k, v in truth.items()}


def test_reflectance_times_shading_beats_baselines_on_a_moving_shadow(shadow_fit):
    model, tr, te, truth = shadow_fit
    scores = heldout_scores(model, tr, te)
    for name in ("nearest_time", "lowpass_time", "nearest_labels"):
        assert scores["splat"]["psnr"] > scores[name]["psnr"], (name, scores)
    # Intrinsic images are scored against Weiss in benchmarks/splat.py; here only that they are sane:
    # shading is darker inside cast shadows than outside.
    intrinsic = intrinsic_scores(model, tr, truth)
    assert np.isfinite(intrinsic["splat"]["si_mse_shad"])
    from ptl_core.splat.evaluate import render_like

    inside, outside = [], []
    for i in range(len(tr)):
        shading = render_like(model, tr, i)["shading"][..., 0]
        sh, m = truth["shadow"][i] & tr.masks[i], ~truth["shadow"][i] & tr.masks[i]
        if sh.sum() > 5 and tr.labels["cloud_cover"].iloc[i] < 50:
            inside.append(shading[sh].mean())
            outside.append(shading[m].mean())
    assert inside and np.mean(inside) < 0.8 * np.mean(outside)


def test_save_load_round_trip(shadow_fit, tmp_path):
    model, tr, _, _ = shadow_fit
    path = tmp_path / "model.pt"
    save_model(model, path, project_id="p1")
    again = load_model(path, project_id="p1")
    with torch.no_grad():
        a = model.render(tr.reflectance_labels[3], tr.shading_labels[3])
        b = again.render(tr.reflectance_labels[3], tr.shading_labels[3])
    for key in ("image", "reflectance", "shading"):
        assert torch.equal(a[key], b[key])
    with pytest.raises(ModelFileError, match="another project"):
        load_model(path, project_id="p2")
    (tmp_path / "junk.pt").write_bytes(b"not a model")
    with pytest.raises(ModelFileError, match="junk.pt"):
        load_model(tmp_path / "junk.pt")


def test_export_round_trip_matches_model_render(shadow_fit, tmp_path):
    model, tr, _, _ = shadow_fit
    export.write_export(model, tmp_path / "exp", tr)
    meta = export.read_export(tmp_path / "exp")
    assert meta["sets"]["shading"]["arrays"]["amp"]["dtype"] == "float16"
    for i in (0, 7):
        for long_side in (None, 80):
            with torch.no_grad():
                ref = model.render(tr.reflectance_labels[i], tr.shading_labels[i], long_side=long_side)["image"]
            got = export.render_export(meta, tr.reflectance_labels[i], tr.shading_labels[i], long_side)
            assert got.shape == tuple(ref.shape)
            assert np.abs(got - ref.numpy()).max() < 5e-3 * max(1.0, float(ref.max()))


def test_moving_mean_export_round_trip(tmp_path):
    data = _two_image_set()
    opts = train.TrainOptions(gaussians=200, iterations=30, long_side=20, moving_mean=True, densify_every=0,
                              checkpoint_every=0)
    model = train.fit(data, opts)
    assert model.shading.shift.abs().max() > 0  # the option really trains the shift
    export.write_export(model, tmp_path, data)
    meta = export.read_export(tmp_path)
    with torch.no_grad():
        ref = model.render([0.3], data.shading_labels[0] + 0.05)["image"].numpy()
    got = export.render_export(meta, [0.3], data.shading_labels[0] + 0.05)
    assert np.abs(got - ref).max() < 5e-3


def test_killed_run_resumes_from_checkpoint(tmp_path, monkeypatch):
    data = _two_image_set()
    opts = train.TrainOptions(gaussians=150, iterations=40, long_side=20, densify_every=15, checkpoint_every=20)
    straight = train.fit(data, opts)
    real_save = train._save_checkpoint

    def save_then_die(*args, **kwargs):
        real_save(*args, **kwargs)
        raise KeyboardInterrupt  # the process is killed right after its checkpoint

    monkeypatch.setattr(train, "_save_checkpoint", save_then_die)
    ckpt = tmp_path / "checkpoint.pt"
    with pytest.raises(KeyboardInterrupt):
        train.fit(data, opts, checkpoint=ckpt)
    monkeypatch.setattr(train, "_save_checkpoint", real_save)
    assert ckpt.exists()
    resumed = train.fit(data, opts, checkpoint=ckpt)
    assert resumed.report.resumed_from == 20
    with torch.no_grad():
        a = straight.render([0.5], data.shading_labels[0])["image"]
        b = resumed.render([0.5], data.shading_labels[0])["image"]
    assert torch.allclose(a, b, atol=1e-4)
    other = train.TrainOptions(**{**opts.__dict__, "gaussians": 151})
    with pytest.raises(train.TrainingError, match="other data or options"):
        train.fit(data, other, checkpoint=ckpt)


def test_bad_input_messages():
    data = _two_image_set()
    with pytest.raises(train.TrainingError, match="CUDA is not available") if not torch.cuda.is_available() \
            else pytest.raises(train.TrainingError, match="unknown device"):
        train.fit(data, train.TrainOptions(device="cuda" if not torch.cuda.is_available() else "tpu",
                                           iterations=1))
    with pytest.raises(SplatDataError, match="at least 2"):
        train.fit(data.subset([0]), train.TrainOptions(iterations=1))
    bad = data.subset([0, 1])
    bad.labels.loc[1, "sun_altitude"] = np.nan
    with pytest.raises(SplatDataError, match="NaN"):
        train.fit(bad, train.TrainOptions(iterations=1))
    with pytest.raises(SplatDataError, match=r"holdout sessions \[7\]"):
        data.split([7])


def test_nan_during_training_stops_with_the_step():
    data = _two_image_set()
    with pytest.raises(train.TrainingError, match="diverged at step"):
        train.fit(data, train.TrainOptions(gaussians=100, iterations=20, long_side=20, lr_scale=1e30,
                                           densify_every=0, checkpoint_every=0))


def test_weiss_recovers_a_static_reflectance_under_moving_shadows():
    from ptl_core.metrics import scale_invariant_mse

    data, _, truth = moving_shadow_scene(n_images=12, height=24, width=32, seed=1)
    masks = np.ones_like(data.masks)
    refl, shading = baselines.weiss_intrinsic(data.images, masks)
    # Most captures come after the object appears (t >= 0.5): the median sees that reflectance.
    err = scale_invariant_mse(refl, truth["reflectance"][-1])
    naive = np.mean([scale_invariant_mse(data.images[i], truth["reflectance"][i]) for i in range(len(data))])
    assert err < 0.5 * naive
    assert shading.shape == data.masks.shape


def test_poisson_integration_inverts_forward_differences():
    f = np.random.default_rng(0).random((12, 17))
    gx, gy = np.zeros_like(f), np.zeros_like(f)
    gx[:, :-1] = np.diff(f, axis=1)
    gy[:-1] = np.diff(f, axis=0)
    g = baselines.poisson_integrate(gx, gy)
    assert np.abs((g - g.mean()) - (f - f.mean())).max() < 1e-10
