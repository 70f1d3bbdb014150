"""Time splatting: rasteriser, label covariance, training, baselines, save/load, export, resume, bad input."""

from __future__ import annotations

import shutil
from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

from ptl_core.splat import baselines, compiled, export, raster, train
from ptl_core.splat.data import SplatDataError, TrainingSet, moving_shadow_scene
from ptl_core.splat.evaluate import heldout_scores, intrinsic_scores, shadow_reflectance_error
from ptl_core.splat.model import (
    ModelFileError,
    ldl_matrices,
    ldl_precision_times,
    ldl_solve_norm,
    load_model,
    save_model,
    wrapped_difference,
)
from ptl_core.splat.raster import (
    conic_from_scales,
    rasterize,
    rasterize_dense,
    rasterize_tiles,
    rasterize_windows,
)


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
    # Intrinsic images: better than Weiss (2001) overall and inside cast shadows (the temporal TV prior on R
    # is what wins the shadows; benchmarks/splat.py measures it at size), and sane: shading is darker inside
    # cast shadows than outside.
    intrinsic = intrinsic_scores(model, tr, truth)
    assert np.isfinite(intrinsic["splat"]["si_mse_shad"])
    for key in ("si_mse_refl", "si_mse_shad", "si_mse_refl_shadow"):
        assert intrinsic["splat"][key] < intrinsic["weiss"][key], (key, intrinsic)
    from ptl_core.splat.evaluate import render_like

    inside, outside = [], []
    for i in range(len(tr)):
        shading = render_like(model, tr, i)["shading"][..., 0]
        sh, m = truth["shadow"][i] & tr.masks[i], ~truth["shadow"][i] & tr.masks[i]
        if sh.sum() > 5 and tr.labels["cloud_cover"].iloc[i] < 50:
            inside.append(shading[sh].mean())
            outside.append(shading[m].mean())
    assert inside and np.mean(inside) < 0.8 * np.mean(outside)


def test_reflectance_priors_keep_shadows_out_of_reflectance(shadow_fit):
    model, tr, _, truth = shadow_fit
    opts = train.TrainOptions(**{**model.train_options, "reflectance_tv": 0.0, "reflectance_prior": 0.0})
    plain = train.fit(tr, opts)
    with_priors = intrinsic_scores(model, tr, truth)["splat"]["si_mse_refl_shadow"]
    without = intrinsic_scores(plain, tr, truth)["splat"]["si_mse_refl_shadow"]
    assert with_priors < 0.8 * without, (with_priors, without)


def test_reflectance_rate_is_the_time_derivative_of_reflectance(shadow_fit):
    model = shadow_fit[0]
    with torch.no_grad():
        out = model.render([0.4], [0.4, 0.5, 0.4, 0.3], reflectance_rate=True)
        eps = 1e-3
        hi = model.render([0.4 + eps], [0.4, 0.5, 0.4, 0.3])["reflectance"]
        lo = model.render([0.4 - eps], [0.4, 0.5, 0.4, 0.3])["reflectance"]
        plain = model.render([0.4], [0.4, 0.5, 0.4, 0.3])
    numeric = (hi - lo) / (2 * eps)
    assert torch.allclose(out["reflectance"], plain["reflectance"], atol=1e-6)
    scale = float(numeric.abs().max())
    assert scale > 0
    assert float((out["reflectance_rate"] - numeric).abs().max()) < 0.02 * scale


def test_ldl_precision_times_matches_the_explicit_precision():
    g = torch.Generator().manual_seed(3)
    n, k = 6, 4
    dl = torch.randn(n, k, generator=g, dtype=torch.float64)
    lower = torch.randn(n, k * (k - 1) // 2, generator=g, dtype=torch.float64)
    diag = torch.rand(n, k, generator=g, dtype=torch.float64) + 0.1
    _, prec = ldl_matrices(lower, diag)
    assert torch.allclose(ldl_precision_times(dl, lower, diag), (prec @ dl[:, :, None])[..., 0], atol=1e-10)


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


# --- the compiled window rasteriser (ptl_core.splat.compiled) against the PyTorch reference ---------------

needs_compiler = pytest.mark.skipif(shutil.which(compiled.CXX) is None,
                                    reason=f"C++ compiler {compiled.CXX!r} not found: the compiled rasteriser "
                                           "cannot be built here (install g++)")


def _mixed_gaussians(n, h, w, channels, seed, max_scale=30.0):
    """float32 Gaussians: some partly or wholly outside the image, tiny (sigma 0.05 px), elongated, large."""
    g = torch.Generator().manual_seed(seed)
    means = torch.rand(n, 2, generator=g) * torch.tensor([w + 16.0, h + 16.0]) - 8
    log_s = torch.empty(n, 2).uniform_(np.log(0.05), np.log(max_scale), generator=g)
    scales = torch.exp(log_s)
    angles = torch.rand(n, generator=g) * 3
    amps = torch.randn(n, channels, generator=g)
    conic, half = conic_from_scales(scales, angles)
    return means, conic, amps, half


def _render_and_grads(fn, means, conic, amps, half, h, w, go, dtype=torch.float32):
    ins = [t.detach().to(dtype).requires_grad_(True) for t in (means, conic, amps)]
    out = fn(*ins, half.to(dtype), h, w)
    grads = torch.autograd.grad((out * go.to(dtype)).sum(), ins)
    return [t.detach().double() for t in (out, *grads)]


def _assert_close(got, want, rel, names=("image", "d means", "d conic", "d amps")):
    for name, a, b in zip(names, got, want, strict=True):
        err = float((a - b).abs().max() / b.abs().max().clamp(min=1e-30))
        assert err < rel, f"{name}: max error {err:.2e} of the largest value (allowed {rel:.0e})"


@needs_compiler
@pytest.mark.parametrize("channels", [1, 3])
def test_compiled_rasteriser_matches_windows_and_dense(channels):
    h, w = 20, 27
    means, conic, amps, half = _mixed_gaussians(60, h, w, channels, seed=channels)
    go = torch.randn(channels, h, w, generator=torch.Generator().manual_seed(5))
    got = _render_and_grads(compiled.rasterize_compiled, means, conic, amps, half, h, w, go)
    assert got[0].abs().max() > 0.1 and (got[1] != 0).any()  # not an empty scene
    _assert_close(got, _render_and_grads(rasterize_windows, means, conic, amps, half, h, w, go), 2e-5)
    # float64 dense: exactly the same support (every Gaussian here fits the largest window)
    want = _render_and_grads(lambda m, c, a, _hw, hh, ww: rasterize_dense(m, c, a, hh, ww), means, conic, amps,
                             half, h, w, go, torch.float64)
    _assert_close(got, want, 1e-4)


@needs_compiler
def test_compiled_rasteriser_cuts_gaussians_larger_than_the_biggest_window_like_windows():
    h, w = 40, 300
    means, conic, amps, half = _mixed_gaussians(12, h, w, 3, seed=7, max_scale=150.0)
    assert (half + 0.5 > max(raster.WINDOW_HALF_WIDTHS)).any()
    go = torch.randn(3, h, w, generator=torch.Generator().manual_seed(1))
    got = _render_and_grads(compiled.rasterize_compiled, means, conic, amps, half, h, w, go)
    _assert_close(got, _render_and_grads(rasterize_windows, means, conic, amps, half, h, w, go), 2e-5)


@needs_compiler
def test_compiled_rasteriser_matches_windows_on_a_larger_scene_at_one_and_two_threads():
    h, w = 48, 64
    means, conic, amps, half = _mixed_gaussians(2000, h, w, 3, seed=11, max_scale=6.0)
    go = torch.randn(3, h, w, generator=torch.Generator().manual_seed(2))
    want = _render_and_grads(rasterize_windows, means, conic, amps, half, h, w, go)
    threads = torch.get_num_threads()
    try:
        for n in (1, 2):  # 2 threads: per-thread images summed, and Gaussians split between the threads
            torch.set_num_threads(n)
            _assert_close(_render_and_grads(compiled.rasterize_compiled, means, conic, amps, half, h, w, go), want,
                          1e-5)
    finally:
        torch.set_num_threads(threads)


@needs_compiler
def test_compiled_exp_is_accurate():
    # One wide Gaussian of amplitude 1: the image is exp(-q/2) itself, q computed as the reference does.
    h, w = 48, 64
    means = torch.tensor([[31.3, 23.6]])
    conic, half = conic_from_scales(torch.tensor([[9.0, 5.0]]), torch.tensor([0.4]))
    img = compiled.rasterize_compiled(means, conic, torch.ones(1, 1), half, h, w)[0].double()
    dx = torch.arange(w, dtype=torch.float32)[None, :] - means[0, 0]
    dy = torch.arange(h, dtype=torch.float32)[:, None] - means[0, 1]
    a, b, c = conic[0]
    q = a * (dx * dx) + c * (dy * dy) + (2.0 * b * dy) * dx  # (h, w), in the reference's order
    keep = q <= raster.CUTOFF_Q
    assert keep.sum() > 500
    exact = torch.exp(-0.5 * q.double())
    assert torch.equal(img > 0, keep)
    assert float(((img - exact).abs() / exact)[keep].max()) < 3e-7  # 2.5 ulp of float32


@needs_compiler
def test_auto_takes_the_compiled_path_on_cpu_float32_and_windows_otherwise(monkeypatch):
    h, w = 20, 27
    means, conic, amps, half = _mixed_gaussians(30, h, w, 3, seed=3)
    assert compiled.available()
    calls = []
    real = compiled.rasterize_compiled
    monkeypatch.setattr(compiled, "rasterize_compiled", lambda *a: calls.append(1) or real(*a))
    out = rasterize(means, conic, amps, half, h, w)  # the default method is "auto"
    assert calls and torch.allclose(out, rasterize_windows(means, conic, amps, half, h, w), atol=1e-5)
    calls.clear()
    args64 = [t.double() for t in (means, conic, amps, half)]
    assert torch.equal(rasterize(*args64, h, w, method="auto"), rasterize_windows(*args64, h, w))
    assert not calls
    with pytest.raises(TypeError, match="CPU float32"):
        rasterize(*args64, h, w, method="compiled")


@pytest.fixture
def fresh_compiled(monkeypatch, tmp_path):
    """An empty build cache and no library loaded; restored afterwards."""
    monkeypatch.setenv("PTL_CACHE_DIR", str(tmp_path / "cache"))
    compiled._reset()
    yield tmp_path / "cache"
    monkeypatch.undo()
    compiled._reset()


def test_compiled_rasteriser_falls_back_to_pytorch_without_a_compiler(fresh_compiled, monkeypatch, caplog):
    monkeypatch.setattr(compiled, "CXX", "ptl-no-such-compiler++")
    h, w = 12, 15
    means, conic, amps, half = _mixed_gaussians(20, h, w, 3, seed=4)
    with caplog.at_level("WARNING", logger="ptl_core.splat.compiled"):
        assert not compiled.available()
        assert not compiled.available()  # tried once, warned once
        out = rasterize(means, conic, amps, half, h, w, method="auto")
    assert "ptl-no-such-compiler++" in compiled.unavailable_reason()
    warnings = [r for r in caplog.records if r.name == "ptl_core.splat.compiled"]
    assert len(warnings) == 1 and "ptl-no-such-compiler++" in warnings[0].getMessage()
    assert torch.equal(out, rasterize_windows(means, conic, amps, half, h, w))
    with pytest.raises(compiled.BuildError, match="not found"):
        rasterize(means, conic, amps, half, h, w, method="compiled")


@needs_compiler
def test_compiled_rasteriser_reports_a_compile_error(fresh_compiled, monkeypatch, tmp_path):
    bad = tmp_path / "bad.cpp"
    bad.write_text("this is not C++\n")
    monkeypatch.setattr(compiled, "SOURCE", bad)
    assert not compiled.available()
    assert "failed to compile" in compiled.unavailable_reason()
    assert not list(fresh_compiled.glob("*.tmp"))  # no half-written file left behind


@needs_compiler
def test_concurrent_builds_leave_one_complete_library(fresh_compiled):
    import threading

    errors = []

    def go():
        try:
            compiled.build()
        except Exception as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=go) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert [p.name for p in fresh_compiled.iterdir()] == [compiled.library_path().name]
    assert compiled.available()


def test_masked_percentile_matches_numpy_and_the_reference_sees_past_shadows():
    rng = np.random.default_rng(0)
    vals, valid = rng.random((9, 40, 3)), rng.random((9, 40)) > 0.3
    valid[:, 0] = False  # a pixel nothing covers
    ours = train._masked_percentile(vals, valid, 80)
    with np.errstate(all="ignore"), pytest.warns(RuntimeWarning):
        ref = np.nanpercentile(np.where(valid[..., None], vals, np.nan), 80, axis=0)
    assert np.isnan(ours[0]).all() and np.allclose(ours[1:], ref[1:])

    data, _, truth = moving_shadow_scene(n_images=30, height=24, width=32, seed=4)
    ref = train.shadow_free_reference(data.images, data.masks, data.reflectance_labels[:, 0], 90)
    assert ref.shape == data.images.shape
    errs_img, errs_ref = [], []
    for i in range(len(data)):
        sh = truth["shadow"][i] & data.masks[i]
        if sh.sum() < 4:
            continue
        for pred, errs in ((data.images[i], errs_img), (ref[i], errs_ref)):
            errs.append(shadow_reflectance_error(pred, truth["reflectance"][i], data.masks[i], sh))
    assert errs_ref and np.mean(errs_ref) < 0.5 * np.mean(errs_img)


def _part_time_sun_scene(m=10, h=24, w=48, seed=0):
    """Textured ground, its left third (a facade) in sun for 3 of ``m`` captures and in shade otherwise, the
    rest lit the same in all; a 3x3 spot shaded in 7 of ``m`` captures (a shadow most captures share)."""
    rng = np.random.default_rng(seed)
    refl = (0.4 + 0.2 * rng.random((h, w, 1))).repeat(3, -1).astype(np.float32)
    shading = np.ones((m, h, w), np.float32)
    shading[:, :, : w // 3] = 0.5
    shading[:3, :, : w // 3] = 2.0
    shading[3:, 10:13, 36:39] *= 0.3
    images = refl[None] * shading[..., None]
    return images, np.ones((m, h, w), bool), np.linspace(0, 1, m), refl


def test_reference_lowpass_takes_large_scales_from_weiss_and_fine_ones_from_the_percentile():
    images, masks, t, _ = _part_time_sun_scene()
    w = images.shape[2]
    weiss, _ = baselines.weiss_intrinsic(images, masks)

    def left_right(ref):  # log brightness of the part-time-lit third against the rest
        lum = np.log(ref.mean(-1))
        return float(lum[:, 3: w // 3 - 3].mean() - lum[:, w // 3 + 3:].mean())

    def spot(ref):  # log brightness of the spot against its ring
        lum = np.log(ref.mean(-1))
        return float(lum[10:13, 36:39].mean() - np.r_[lum[7:10, 33:42].ravel(), lum[13:16, 33:42].ravel()].mean())

    plain = train.shadow_free_reference(images, masks, t, 90, window=1.0)
    low = train.shadow_free_reference(images, masks, t, 90, window=1.0, lowpass=0.1)
    # The percentile takes the facade's three sunny captures for its reflectance: brighter than the rest;
    # the median of log-gradients says half as bright, as most captures do, and the low-passed reference
    # follows it.
    assert left_right(plain[0]) > 0.3
    assert left_right(weiss) == pytest.approx(np.log(0.5), abs=0.1)
    assert left_right(low[0]) == pytest.approx(left_right(weiss), abs=0.15)
    # Weiss keeps the shadow that lies on the spot in 7 of 10 captures; the percentile, low-passed or not,
    # mostly sees past it.
    assert spot(weiss) < -1.0
    assert spot(plain[0]) > -0.3 and spot(low[0]) > -0.3
    assert low.shape == images.shape and np.isfinite(low).all()


def test_prior_window_in_days_where_capture_times_are_known(caplog):
    data, _, _ = moving_shadow_scene(n_images=6, height=12, width=16, seed=0)
    assert data.capture_days is None
    opts = train.TrainOptions(reflectance_prior_days=30.0)
    when, window = train.prior_window(data, opts)
    assert window == opts.reflectance_prior_window and np.allclose(when, data.reflectance_labels[:, 0])
    tiny = replace(opts, gaussians=50, iterations=2, long_side=16, densify_every=0, checkpoint_every=0)
    with caplog.at_level("WARNING", logger="ptl_core.splat.train"):
        train.fit(data, tiny)
    assert caplog.text.count("no capture times") == 1  # said once, by fit
    data.labels["days"] = np.arange(6) * 20.0
    when, window = train.prior_window(data, opts)
    assert window == 30.0 and np.allclose(when, data.capture_days)
    assert train.prior_window(data, train.TrainOptions())[1] == 0.15  # days are used only when asked for
    data.labels.loc[2, "days"] = np.nan
    assert data.capture_days is None


def test_choose_options_prefers_what_reconstructs_validation_sessions_better():
    from ptl_core.splat.evaluate import choose_options

    data, _, _ = moving_shadow_scene(n_images=12, height=16, width=24, seed=2)
    base = train.TrainOptions(gaussians=300, iterations=120, long_side=24, densify_every=0, checkpoint_every=0)
    name, scores = choose_options(data, base, {"starved": {"iterations": 3}, "trained": {}}, n_validation=3,
                                  with_lpips=False)
    assert name == "trained" and set(scores) == {"starved", "trained"}
    assert scores["trained"]["psnr"] > scores["starved"]["psnr"] and "lpips" not in scores["trained"]
    with pytest.raises(ValueError, match="too few"):
        choose_options(data.subset(np.arange(4)), base, {"a": {}}, n_validation=3)


def test_coarse_to_fine_handles_odd_canvas_sizes():
    data, _, _ = moving_shadow_scene(n_images=4, height=15, width=20, seed=5)
    opts = train.TrainOptions(gaussians=200, iterations=12, long_side=20, densify_every=0, coarse_fraction=0.5,
                              checkpoint_every=0)
    model = train.fit(data, opts)
    assert model.report.steps == 12 and np.isfinite(model.report.final_loss)


def test_street_truth_counts_cast_shadows_not_surfaces_the_sun_never_reaches(tmp_path):
    from ptl_core.splat.data import synthetic_scene_set
    from ptl_core.synthetic import generate

    scene = generate(tmp_path / "synth", "mini", width=160, height=120, n_sessions=2, mini_timelapse=2, noise=0.0)
    data, truth = synthetic_scene_set(scene, n_images=8, long_side=64, seed=0)
    shad, shadow, dark = truth["shading"], truth["shadow"], truth["dark"]
    assert shadow.shape == dark.shape == shad.shape == data.images.shape[:3]
    assert shadow.any() and not (shadow & ~dark).any()
    # Dark in every capture with hardly changing light (facades turned away from the sun): dark, never shadow.
    steady = (shad.max(0) < 1.5 * shad.min(0)) & dark.all(0)
    assert steady.mean() > 0.05
    assert not shadow[:, steady].any()
    # Every cast-shadow pixel is lit (at least twice as bright) in some other capture.
    ys, xs = np.nonzero(shadow.any(0))
    for y, x in zip(ys[:50], xs[:50], strict=True):
        i = np.nonzero(shadow[:, y, x])[0][0]
        assert shad[:, y, x].max() >= 2 * shad[i, y, x]


def test_reflectance_over_time_and_cloud_cover_is_an_option_the_model_keeps(caplog):
    from ptl_core.splat.evaluate import render_like

    data, _, _ = moving_shadow_scene(n_images=8, height=16, width=24, seed=2)
    opts = dict(gaussians=120, iterations=6, long_side=24, densify_every=0, checkpoint_every=0, coarse_fraction=0)
    model = train.fit(data, train.TrainOptions(reflectance_labels=("t", "cloud_cover"), **opts))
    assert model.reflectance.spec.names == ("t", "cloud_cover") and model.reflectance.label_mean.shape[1] == 2
    assert data.reflectance_names == ("t",)  # the caller's set is not changed
    out = render_like(model, data, 3)  # labels looked up by the model's own names
    assert out["image"].shape == (16, 24, 3) and np.isfinite(out["image"]).all()
    # A label the data lacks is left out with a warning; t must come first.
    no_cloud = TrainingSet(data.images, data.masks, data.labels, shading_names=("t", "sun_azimuth", "sun_altitude"))
    with caplog.at_level("WARNING"):
        model = train.fit(no_cloud, train.TrainOptions(reflectance_labels=("t", "cloud_cover"), **opts))
    assert model.reflectance.spec.names == ("t",) and "cloud_cover" in caplog.text
    with pytest.raises(SplatDataError, match="start with 't'"):
        train.fit(data, train.TrainOptions(reflectance_labels=("cloud_cover",), **opts))


def test_rgb_shading_carries_a_coloured_light_that_grey_shading_cannot():
    """Same moment, two sun positions; in the second, half the scene is lit by bluish light. Reflectance
    (over t) cannot tell the two apart and white balance is one gain per image, so only RGB shading fits."""
    import pandas as pd

    from ptl_core.splat.evaluate import grey_split, render_like

    h, w = 16, 20
    rng = np.random.default_rng(0)
    refl = cv2.resize(rng.uniform(0.2, 0.8, (4, 5, 3)).astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    cast = np.ones((h, w, 3), np.float32)
    cast[:, : w // 2] = (0.45, 0.65, 1.0)
    labels = pd.DataFrame({"session": [0, 1], "t": [0.5, 0.5], "sun_azimuth": [90.0, 270.0],
                           "sun_altitude": [40.0, 40.0], "cloud_cover": [50.0, 50.0]})
    data = TrainingSet(np.stack([refl, refl * cast]), np.ones((2, h, w), bool), labels)
    errors, colour = {}, {}
    for channels, chroma in ((1, 0.0), (3, 0.0), (3, 0.5)):
        opts = train.TrainOptions(gaussians=400, iterations=250, long_side=w, densify_every=0, coarse_fraction=0,
                                  label_noise=0.0, checkpoint_every=0, shading_channels=channels,
                                  shading_chroma=chroma)
        model = train.fit(data, opts)
        out = render_like(model, data, 1)
        assert out["shading"].shape == (h, w, channels)
        errors[channels, chroma] = np.abs(out["image"] - data.images[1]).mean()
        r, s = grey_split(out["reflectance"], out["shading"])  # the product is kept
        np.testing.assert_allclose(r * s[..., None], out["reflectance"] * out["shading"], rtol=1e-5)
        log_s = np.log(out["shading"])
        colour[channels, chroma] = np.abs(log_s - log_s.mean(-1, keepdims=True)).mean()
    assert errors[3, 0.0] < 0.02 and errors[3, 0.0] < 0.5 * errors[1, 0.0]
    # The chroma prior keeps shading nearer grey: less colour, a looser fit of the coloured light.
    assert colour[3, 0.5] < 0.7 * colour[3, 0.0] and errors[3, 0.5] > errors[3, 0.0]
    with pytest.raises(SplatDataError, match="shading_channels"):
        train.fit(data, train.TrainOptions(iterations=2, shading_channels=2))
