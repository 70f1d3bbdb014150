"""The shadow-free reflectance estimate (``train.shadow_free_reference``) and its window."""

from __future__ import annotations

import numpy as np
import pytest

from ptl_core.splat import baselines, train
from ptl_core.splat.data import moving_shadow_scene
from ptl_core.splat.evaluate import shadow_reflectance_error
from ptl_core.splat.options import PriorOptions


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
    opts = train.TrainOptions(priors=PriorOptions(reflectance_prior_days=30.0))
    when, window = train.prior_window(data, opts)
    assert window == opts.priors.reflectance_prior_window and np.allclose(when, data.reflectance_labels[:, 0])
    tiny = opts.replace(gaussians=50, iterations=2, long_side=16, densify_every=0, checkpoint_every=0)
    with caplog.at_level("WARNING", logger="ptl_core.splat.train"):
        train.fit(data, tiny)
    assert caplog.text.count("no capture times") == 1  # said once, by fit
    data.labels["days"] = np.arange(6) * 20.0
    when, window = train.prior_window(data, opts)
    assert window == 30.0 and np.allclose(when, data.capture_days)
    assert train.prior_window(data, train.TrainOptions())[1] == 0.15  # days are used only when asked for
    data.labels.loc[2, "days"] = np.nan
    assert data.capture_days is None


def test_a_long_project_takes_a_bounded_spread_of_each_window(monkeypatch):
    """Past ``max_images`` captures in a window the percentile runs on that many spread over it in time,
    so the cost stops growing with the square of the sessions; it still sees past the shadows, and with
    the bound above every window's size the result is the unbounded one."""
    data, _, truth = moving_shadow_scene(n_images=90, height=12, width=16, seed=2)
    t = data.reflectance_labels[:, 0]
    sizes = []
    real = train._masked_percentile

    def spy(vals, valid, percentile):
        sizes.append(len(vals))
        return real(vals, valid, percentile)

    monkeypatch.setattr(train, "_masked_percentile", spy)
    capped = train.shadow_free_reference(data.images, data.masks, t, 90, window=0.5, max_images=12)
    assert max(sizes) == 12
    sizes.clear()
    full = train.shadow_free_reference(data.images, data.masks, t, 90, window=0.5, max_images=len(data))
    assert max(sizes) > 12
    monkeypatch.setattr(train, "_masked_percentile", real)
    assert np.array_equal(full, train.shadow_free_reference(data.images, data.masks, t, 90, window=0.5,
                                                            max_images=10**6))
    shadow = truth["shadow"] & data.masks

    def brightened(ref):  # a shadowed pixel's reference over its value: above 1 where it sees past the shadow
        return float(np.median(ref[shadow] / np.maximum(data.images[shadow], 1e-3)))

    assert np.isfinite(capped).all()
    assert brightened(capped) > 1.2 and abs(brightened(capped) - brightened(full)) < 0.15 * brightened(full)


def test_the_estimate_at_some_pixels_is_the_whole_estimate_there():
    """``at`` (what the model's initial colours use) gives exactly the values of the whole estimate, also
    where no nearby capture covers a pixel (the stand-ins are chosen over every pixel) and with the low-pass;
    so does ``channels_first`` (what the training's targets use), in its own layout."""
    data, _, _ = moving_shadow_scene(n_images=60, height=12, width=16, seed=4)
    masks = data.masks.copy()
    masks[:30, :, :5] = False  # the first half of the year never saw the left side
    masks[:, :2] = False  # nothing ever saw the top rows
    t = data.reflectance_labels[:, 0]
    rng = np.random.default_rng(1)
    src, ys, xs = rng.integers(0, 60, 300), rng.integers(0, 12, 300), rng.integers(0, 16, 300)
    for kw in ({"window": 0.1, "max_images": 8}, {"window": 0.3, "lowpass": 0.2}):
        whole = train.shadow_free_reference(data.images, masks, t, 80, **kw)
        some = train.shadow_free_reference(data.images, masks, t, 80, at=(src, ys, xs), **kw)
        assert some.shape == (300, 3)
        assert np.array_equal(some, whole[src, ys, xs])
        first = train.shadow_free_reference(data.images, masks, t, 80, channels_first=True, **kw)
        assert np.array_equal(first, whole.transpose(0, 3, 1, 2))
