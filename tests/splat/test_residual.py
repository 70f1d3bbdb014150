"""The model's render corrected by its training captures' residuals (regression kriging)."""

from __future__ import annotations

import numpy as np
import pytest

from ptl_core.splat.data import moving_shadow_scene
from ptl_core.splat.evaluate import fit_gain
from ptl_core.splat.residual import capture_residuals, correct, tune_residual_k


def _scene():
    data, _, _ = moving_shadow_scene(n_images=10, height=16, width=24, seed=3)
    data.images = np.clip(data.images, 0.05, None)  # away from the log's floor, so the check can be tight
    data.masks[:] = True  # a fixed camera: every capture covers the canvas
    return data.split([4])


def test_a_miss_shared_by_every_capture_is_put_back():
    tr, te = _scene()
    patch = np.zeros(tr.images.shape[1:3], bool)
    patch[4:10, 6:15] = True
    dim = np.where(patch[..., None], 0.5, 1.0).astype(np.float32)  # the "model" misses a bright patch
    renders = tr.images * dim
    residuals = capture_residuals(renders, tr)
    # outside the patch only each capture's exposure is left, one value per capture and channel
    assert np.allclose(residuals[:, ~patch], residuals[:, ~patch].mean(1, keepdims=True), atol=2e-3)
    k, scores = tune_residual_k(renders, residuals, tr)
    assert k in scores and all(np.isfinite(list(scores.values())))
    fixed = correct(te.images[0] * dim, residuals, tr, te.shading_labels[0], k)
    m = te.masks[0]
    err_before = np.abs(fit_gain(te.images[0] * dim, te.images[0], m) - te.images[0])[m].max()
    err_after = np.abs(fit_gain(fixed, te.images[0], m) - te.images[0])[m].max()
    assert err_after < 2e-3 < err_before


def test_exact_renders_leave_nothing_to_correct():
    tr, te = _scene()
    # exposure alone is not a residual (up to the log's floor, eps / 0.05 at most)
    assert np.abs(capture_residuals(tr.images * np.float32(1.7), tr)).max() < 0.01
    residuals = capture_residuals(tr.images.copy(), tr)
    assert np.abs(residuals).max() < 1e-5
    out = correct(te.images[0], residuals, tr, te.shading_labels[0], 3)
    assert np.allclose(out, te.images[0], atol=1e-5)


def test_heldout_scores_report_the_corrected_model():
    from ptl_core.splat import train
    from ptl_core.splat.evaluate import RESIDUAL_METHOD, heldout_scores
    from ptl_core.splat.options import DensifyOptions
    from ptl_core.splat.residual import RESIDUAL_KS

    data, _, _ = moving_shadow_scene(n_images=10, height=16, width=24, seed=3)
    tr, te = data.split([2, 6])
    model = train.fit(tr, train.TrainOptions(gaussians=300, iterations=60, long_side=24,
                                             densify=DensifyOptions(every=0), checkpoint_every=0))
    scores = heldout_scores(model, tr, te, residual=True)
    assert scores["residual_k"] in RESIDUAL_KS
    assert np.isfinite(scores[RESIDUAL_METHOD]["psnr"]) and np.isfinite(scores["splat"]["psnr"])
    assert RESIDUAL_METHOD not in heldout_scores(model, tr, te)


def test_a_saved_correction_corrects_as_the_fitted_one(tmp_path):
    from ptl_core.splat.data import label_spec
    from ptl_core.splat.residual import ResidualCorrection

    tr, te = _scene()
    dim = np.linspace(0.5, 1.0, tr.images.shape[2], dtype=np.float32)[None, :, None]
    renders = tr.images * dim
    residuals = capture_residuals(renders, tr)
    k, scores = tune_residual_k(renders, residuals, tr)
    c = ResidualCorrection(residuals, tr.masks, tr.shading_labels, tuple(tr.shading_names),
                           tuple(bool(v) for v in label_spec(tr.shading_names).periodic), k, scores, tr.sessions)
    query = te.shading_labels[0]
    direct = correct(te.images[0] * dim, residuals, tr, query, k)
    assert np.array_equal(c.apply(te.images[0] * dim, query), direct)
    back, meta = ResidualCorrection.load(c.save(tmp_path / "r.npz", model={"size": 1}))
    assert meta == {"model": {"size": 1}} and back.k == k and back.loo_mse == scores
    assert back.names == c.names and back.periodic == c.periodic and np.array_equal(back.sessions, tr.sessions)
    # float16 on disk: the log residuals to about 1e-3 relative
    assert np.abs(back.residuals - residuals).max() <= 1e-3 * max(1.0, np.abs(residuals).max())
    assert np.abs(back.apply(te.images[0] * dim, query) - direct).max() < 2e-3
    with pytest.raises(ValueError, match="does not match"):
        c.apply(te.images[0][:, :-1], query)


def test_leave_one_out_on_a_spread_subset_of_many_captures(monkeypatch):
    """Past ``max_captures`` the k is chosen on that many left-out captures spread over all of them; at or
    below it every capture is left out once (the result as before)."""
    import ptl_core.splat.residual as residual

    tr, _ = _scene()
    dim = np.linspace(0.5, 1.0, tr.images.shape[2], dtype=np.float32)[None, :, None]
    renders = tr.images * dim
    residuals = capture_residuals(renders, tr)
    seen = []
    real = residual.correct

    def spy(render, res, train, query, k, exclude=None, **kw):
        seen.append(exclude)
        return real(render, res, train, query, k, exclude=exclude, **kw)

    monkeypatch.setattr(residual, "correct", spy)
    full = tune_residual_k(renders, residuals, tr, ks=(2,))
    assert sorted(seen) == [j for j in range(len(tr)) if tr.masks[j].sum() >= 16]
    seen.clear()
    assert tune_residual_k(renders, residuals, tr, ks=(2,), max_captures=len(tr)) == full
    seen.clear()
    _, part = tune_residual_k(renders, residuals, tr, ks=(2,), max_captures=4)
    assert len(seen) == 4 and seen[0] == 0 and seen[-1] == len(tr) - 1 and np.isfinite(part[2])


def _correction(tr, renders, weight):
    from ptl_core.splat.residual import ResidualCorrection

    return ResidualCorrection.from_renders(renders, tr, relight_weight=weight)


def test_relight_weight_trusts_the_model_light_by_that_much():
    from ptl_core.splat import baselines
    from ptl_core.splat.residual import EPS

    tr, te = _scene()
    ramp = np.linspace(0.5, 1.0, tr.images.shape[2], dtype=np.float32)[None, :, None]
    renders = tr.images * ramp
    full, half, none = (_correction(tr, renders, w) for w in (1.0, 0.5, 0.0))
    assert full.relight_weight == 1.0 and none.relight_weight == 0.0
    # weight 1 is the regression kriging of correct(), to the last bit
    query, render = te.shading_labels[0], te.images[0] * ramp
    assert np.array_equal(full.apply(render, query), correct(render, full.residuals, tr, query, full.k))
    # weight 0 keeps nothing of the render: any two give the same image, the captures' exposure-free mean
    other = np.full_like(render, 0.3)
    assert np.allclose(none.apply(render, query), none.apply(other, query), atol=1e-6)
    # in between, the documented blend: log pred = sum w (log I_k - c_k) + a (log M(l) - sum w log M(l_k)),
    # up to one constant per channel (the exposure, which the gain takes)
    order, w = baselines._knn_weights(tr, query, half.k)
    log_i = np.log(tr.images[order] + EPS)
    log_m = np.log(renders[order] + EPS)
    c = (log_i - log_m).mean((1, 2), keepdims=True)
    want = np.einsum("k,khwc->hwc", w, log_i - c) + 0.5 * (np.log(render + EPS) - np.einsum("k,khwc->hwc", w, log_m))
    got = np.log(half.apply(render, query) + EPS)
    offset = (got - want).mean((0, 1))
    assert np.allclose(got - want, offset, atol=1e-4)


def test_a_saved_relight_weight_is_kept_and_old_files_read_as_one(tmp_path):
    import json

    from ptl_core.splat.residual import ResidualCorrection

    tr, _ = _scene()
    c = _correction(tr, tr.images * np.float32(0.8), 0.25)
    back, _ = ResidualCorrection.load(c.save(tmp_path / "r.npz"))
    assert back.relight_weight == 0.25
    with np.load(tmp_path / "r.npz") as z:  # a file written before the weight existed
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta"]))
    meta.pop("relight_weight")
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez_compressed(tmp_path / "old.npz", **arrays)
    assert ResidualCorrection.load(tmp_path / "old.npz")[0].relight_weight == 1.0


def test_validation_sessions_choose_the_relight_weight():
    from ptl_core.splat import train
    from ptl_core.splat.options import DensifyOptions
    from ptl_core.splat.residual import RELIGHT_WEIGHTS
    from ptl_core.splat.select import choose_relight_weight, validation_sessions

    data, _, _ = moving_shadow_scene(n_images=14, height=16, width=24, seed=3)
    options = train.TrainOptions(gaussians=300, iterations=60, long_side=24, densify=DensifyOptions(every=0),
                                 checkpoint_every=0, relight_validation_every=4)
    seen = []

    def fit_model(subset, opts, progress=False):
        seen.append((subset.sessions.tolist(), opts))
        return train.fit(subset, opts)

    weight, record = choose_relight_weight(data, options, fit_model=fit_model)
    held = validation_sessions(data.sessions, 4)
    assert record["validation_sessions"] == held and len(held) >= 3
    (trained_on, opts), = seen  # one model, trained without the validation sessions, as the options say
    assert not set(held) & set(trained_on) and opts.relight_validation_every == 0 and opts.gaussians == 300
    assert weight in RELIGHT_WEIGHTS and record["chosen"] == weight
    assert set(record["psnr"]) == {f"{w:g}" for w in RELIGHT_WEIGHTS}
    assert record["psnr"][f"{weight:g}"] == max(record["psnr"].values())
    # too few sessions to validate on: no choice
    assert choose_relight_weight(data.subset(np.arange(5)), options, fit_model=fit_model) is None
