"""SplatScrubber's Python side: the Gaussian export, the label mapping (date + time of day -> sun, vs pvlib),
the browser's solar formula and white balance run under node, Python frames where WebGL is missing."""

from __future__ import annotations

import io
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from PIL import Image

REPO = Path(__file__).resolve().parents[1]


def random_model(n_refl: int = 300, n_shade: int = 150, height: int = 48, width: int = 64, seed: int = 0,
                 moving_mean: bool = True, shading_channels: int = 1):
    """A SplatModel with random (not trained) parameters that exercise every term of the formula."""
    from ptl_core.splat.data import REFLECTANCE_LABELS, SHADING_LABELS, label_spec
    from ptl_core.splat.model import ModelConfig, SplatModel

    cfg = ModelConfig(canvas_height=height, canvas_width=width,
                      reflectance_labels=label_spec(REFLECTANCE_LABELS).to_dict(),
                      shading_labels=label_spec(SHADING_LABELS).to_dict(), n_reflectance=n_refl,
                      n_shading=n_shade, n_images=4, shading_options={"moving_mean": moving_mean},
                      shading_channels=shading_channels)
    model = SplatModel(cfg)
    g = torch.Generator().manual_seed(seed)

    def u(*shape, lo=0.0, hi=1.0):
        return lo + (hi - lo) * torch.rand(*shape, generator=g)

    with torch.no_grad():
        for gset, amp_lo, amp_hi in ((model.reflectance, 0.02, 0.25), (model.shading, -0.6, 0.4)):
            n, k = gset.count, gset.spec.dim
            gset.means.copy_(torch.stack([u(n, hi=width), u(n, hi=height)], 1))
            gset.log_scales.copy_(torch.log(u(n, 2, lo=1.0, hi=5.0)))
            gset.angles.copy_(u(n, hi=np.pi))
            gset.amps.copy_(u(n, gset.channels, lo=amp_lo, hi=amp_hi))
            gset.label_mean.copy_(u(n, k))
            gset.label_log_d.copy_(torch.log(u(n, k, lo=0.02, hi=0.3)))
            gset.label_lower.copy_(u(n, k * (k - 1) // 2, lo=-0.3, hi=0.3))
            if gset.options.moving_mean:
                gset.shift.copy_(u(n, 2, k, lo=-4.0, hi=4.0))
        model.wb_hidden.weight.copy_(u(*model.wb_hidden.weight.shape, lo=-0.5, hi=0.5))
        model.wb_out.weight.copy_(u(*model.wb_out.weight.shape, lo=-0.2, hi=0.2))
        model.wb_out.bias.copy_(u(3, lo=-0.1, hi=0.1))
        model.exposure_out.bias.fill_(0.1)
    return model


def shader_render(records: np.ndarray, k: int, periodic: list[bool], labels: np.ndarray, height: int,
                  width: int, scale: float, channels: int) -> np.ndarray:
    """The WebGL shaders' arithmetic in NumPy, reading only the packed records: (H, W, channels)."""
    mean, conic, half, amp = records[:, 0:2], records[:, 2:5], records[:, 5], records[:, 6:9]
    lab = records[:, 12:]
    mu = lab[:, :k]
    n_up = k * (k + 1) // 2
    upper = lab[:, k:k + n_up]
    shift_x, shift_y = lab[:, k + n_up:k + n_up + k], lab[:, k + n_up + k:k + n_up + 2 * k]
    dl = labels[None, :] - mu
    per = np.array(periodic)
    dl[:, per] -= np.floor(dl[:, per] + 0.5)
    q = np.zeros(len(records))
    p = 0
    for r in range(k):
        for c in range(r, k):
            q += (1.0 if r == c else 2.0) * upper[:, p] * dl[:, r] * dl[:, c]
            p += 1
    w = np.exp(-0.5 * q)
    m = mean + np.stack([(shift_x * dl).sum(1), (shift_y * dl).sum(1)], 1)
    m = (m + 0.5) * scale - 0.5
    cs = conic / scale**2
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
    out = np.zeros((height, width, 3))
    for i in range(len(records)):
        if half[i] * scale + 1 < 0:
            continue
        dx, dy = xx - m[i, 0], yy - m[i, 1]
        qq = cs[i, 0] * dx * dx + 2 * cs[i, 1] * dx * dy + cs[i, 2] * dy * dy
        out += np.where(qq <= 9, np.exp(-0.5 * qq), 0)[..., None] * (amp[i] * w[i])
    return out[..., :channels]


@pytest.mark.parametrize(("moving_mean", "shading_channels"), [(True, 1), (False, 1), (False, 3)])
def test_packed_records_reproduce_the_export_and_model_render(moving_mean, shading_channels):
    from ptl_core.splat.data import normalise_labels
    from ptl_widgets.scrubber import export_of, pack_set, render_views

    model = random_model(n_refl=120, n_shade=80, moving_mean=moving_mean, shading_channels=shading_channels)
    export = export_of(model)
    raw = {"t": 0.4, "sun_azimuth": 355.0, "sun_altitude": 35.0, "cloud_cover": 40.0}
    lr = normalise_labels(raw, model.reflectance.spec.names)[0]
    ls = normalise_labels(raw, model.shading.spec.names)[0]
    h, w, scale = model.output_size(40)
    views = render_views(export, lr, ls, 40)
    assert views["image"].shape == (h, w, 3) == (30, 40, 3)
    rec, texels = pack_set(export["arrays"]["reflectance"])
    assert rec.shape == (120, texels * 4) and rec.dtype == np.float32 and texels == 4
    refl = shader_render(rec, 1, [False], lr, h, w, scale, 3)
    np.testing.assert_allclose(refl, views["reflectance"], atol=2e-5)
    rec, texels = pack_set(export["arrays"]["shading"])
    assert texels == 9  # 12 head + 4 means + 10 precision + 8 shift (zeros when fixed) floats
    # The compose pass reads S.rgb: grey shading is in all three channels, RGB shading one per channel.
    log_s = shader_render(rec, 4, [False, True, False, False], ls, h, w, scale, 3)
    np.testing.assert_allclose(np.exp(np.clip(log_s, -8, 4)), views["shading"], rtol=1e-4, atol=1e-5)
    spread = np.ptp(views["shading"], axis=2).max()
    assert (spread > 1e-3) if shading_channels == 3 else (spread == 0)
    from ptl_core.splat.export import render_export

    np.testing.assert_allclose(views["image"], np.moveaxis(render_export(export, lr, ls, 40), 0, 2), rtol=1e-5)
    # The export (float16 amplitudes and shifts) renders what the model renders, within float16 rounding.
    with torch.no_grad():
        ref = model.render(lr, ls, long_side=40, method="dense")
    np.testing.assert_allclose(views["image"], ref["image"].permute(1, 2, 0).numpy(), rtol=5e-3, atol=2e-3)


def test_wrapped_label_difference_matters():
    """Azimuth 359 deg and 1 deg are 2 deg apart: a Gaussian at 0.999 must weigh both alike."""
    from ptl_widgets.scrubber import export_of, pack_set

    model = random_model(n_refl=4, n_shade=4, moving_mean=False)
    with torch.no_grad():
        model.shading.label_mean[:, 1] = 0.999
    rec, _ = pack_set(export_of(model)["arrays"]["shading"])
    a = shader_render(rec[:1], 4, [False, True, False, False], np.array([0.5, 359 / 360, 0.3, 0.2]), 48, 64, 1, 1)
    b = shader_render(rec[:1], 4, [False, True, False, False], np.array([0.5, 1 / 360, 0.3, 0.2]), 48, 64, 1, 1)
    assert np.abs(a).max() > 0
    np.testing.assert_allclose(a, b, rtol=0.2)


def _bundle(tmp_path: Path, entry: str) -> Path:
    esbuild = REPO / "node_modules" / ".bin" / "esbuild"
    if shutil.which("node") is None or not esbuild.exists():
        pytest.skip("node or node_modules/.bin/esbuild missing (npm ci)")
    out = tmp_path / (Path(entry).stem + ".mjs")
    subprocess.run([str(esbuild), str(REPO / entry), "--bundle", "--format=esm", f"--outfile={out}",
                    "--log-level=warning"], check=True)
    return out


def _node(tmp_path: Path, module: Path, body: str, payload) -> object:
    script = tmp_path / "run.mjs"
    script.write_text(f"import * as m from {json.dumps(str(module))};\n"
                      f"const inp = JSON.parse(process.argv[2]);\n{body}\n")
    out = subprocess.run(["node", str(script), json.dumps(payload)], check=True, capture_output=True, text=True)
    return json.loads(out.stdout)


@pytest.mark.parametrize("lat,lon", [(46.52, 6.63), (-33.9, 18.4), (64.1, -21.9), (37.8, -122.4)])
def test_browser_sun_formula_matches_pvlib(tmp_path, lat, lon):
    import pvlib

    module = _bundle(tmp_path, "js/lib/splat_solar.ts")
    times = pd.date_range("2024-01-01", "2026-12-31", freq="7h13min", tz="UTC")
    got = np.array(_node(tmp_path, module, "console.log(JSON.stringify(inp.t.map((t) => {"
                         " const s = m.sunPosition(t, inp.lat, inp.lon); return [s.azimuth, s.altitude]; })));",
                         {"t": times.as_unit("ms").asi8.tolist(), "lat": lat, "lon": lon}))
    sp = pvlib.solarposition.get_solarposition(times, lat, lon)
    # Refraction switches off at -0.83 deg in both, so a hair's difference there flips it: compare above.
    up = sp["elevation"].to_numpy() > -0.5
    assert up.sum() > 1000
    daz = (got[:, 0] - sp["azimuth"].to_numpy() + 180) % 360 - 180
    dalt = got[:, 1] - sp["apparent_elevation"].to_numpy()
    assert np.abs(daz[up]).max() < 0.05
    assert np.abs(dalt[up]).max() < 0.05
    assert np.abs(dalt[sp["elevation"].to_numpy() < -1]).max() < 0.05  # no refraction below the horizon


def test_browser_labels_and_white_balance_match_python(tmp_path):
    from ptl_core.splat.data import normalise_labels
    from ptl_widgets.scrubber import export_of, export_spec

    module = _bundle(tmp_path, "js/scrubber.ts")
    model = random_model(n_refl=5, n_shade=5)
    spec = export_spec(export_of(model), 64)
    raw = {"t": 0.7, "sun_azimuth": 725.0, "sun_altitude": 20.0, "cloud_cover": 55.0}
    got = _node(tmp_path, module, "const v = m.labelVector(inp.spec.shading.names, inp.raw, inp.spec.normalisation);"
                "console.log(JSON.stringify([v, m.whiteBalance(inp.spec, v)]));", {"spec": spec, "raw": raw})
    ls = normalise_labels(raw, model.shading.spec.names)[0]
    np.testing.assert_allclose(got[0], ls, atol=1e-6)
    with torch.no_grad():
        wb = model.white_balance(torch.as_tensor(ls)).numpy()
    assert np.abs(wb - 1).max() > 0.01  # the random weights make it non-trivial
    np.testing.assert_allclose(got[1], wb, rtol=1e-5)


def _tiny_project(tmp_path):
    """A project with a catalog (time, GPS, UTC offset) and labels for three sessions, plus photos."""
    from ptl_core.labels import sun_position
    from ptl_core.project import Project

    img_dir = tmp_path / "photos"
    img_dir.mkdir()
    times = pd.to_datetime(["2024-03-01 09:00", "2024-06-01 11:00", "2024-09-01 15:00"], utc=True)
    names = [f"s{i}.png" for i in range(3)]
    for i, n in enumerate(names):
        Image.fromarray(np.full((30, 40, 3), 60 * (i + 1), np.uint8)).save(img_dir / n)
    proj = Project.create(tmp_path / "proj", img_dir)
    cat = pd.DataFrame({"image_id": [1, 2, 3], "image": names, "session": [0, 1, 2], "is_primary": True,
                        "time": times, "utc_offset": 120.0, "lat": 46.5, "lon": 6.6})
    proj.write("catalog", cat)
    sun = sun_position(times, cat["lat"].to_numpy(), cat["lon"].to_numpy())
    labels = pd.DataFrame({"image_id": [1, 2, 3], "session": [0, 1, 2], "t": [0.0, 0.5, 1.0],
                           "sun_azimuth": sun["sun_azimuth"], "sun_altitude": sun["sun_altitude"],
                           "cloud_cover": [10.0, 80.0, 40.0], "lat": 46.5, "lon": 6.6})
    proj.write("labels", labels)
    return proj


def test_date_and_time_of_day_map_to_pvlib_sun(tmp_path, monkeypatch):
    import ptl_widgets.scrubber as scrub
    from ptl_core.labels import sun_position

    proj = _tiny_project(tmp_path)
    model = random_model(n_refl=20, n_shade=20)
    monkeypatch.setattr(scrub, "load_project_export", lambda project: scrub.export_of(model))
    s = scrub.SplatScrubber(proj, long_side=32)
    assert s.location == {"lat": 46.5, "lon": 6.6, "utc_offset_min": 120.0}
    t0, t1 = s.time_range
    assert pd.Timestamp(t0, unit="ms", tz="UTC") == pd.Timestamp("2024-03-01 09:00", tz="UTC")
    # Local 16:30 on 2024-07-20 at UTC+2 is 14:30 UTC.
    s.time_ms = pd.Timestamp("2024-07-20 14:30", tz="UTC").value / 1e6
    raw = s.raw_labels()
    assert raw["time_of_day"] == pytest.approx(16.5)
    assert raw["day_of_year"] == pytest.approx(201 + 16.5 / 24)  # July 20 is day 202 of a leap year, 0-based 201
    sp = sun_position(pd.DatetimeIndex([pd.Timestamp("2024-07-20 14:30", tz="UTC")]), [46.5], [6.6])
    assert raw["sun_azimuth"] == pytest.approx(sp["sun_azimuth"].iloc[0], abs=1e-6)
    assert raw["sun_altitude"] == pytest.approx(sp["sun_altitude"].iloc[0], abs=1e-6)
    span = t1 - t0
    assert raw["t"] == pytest.approx((s.time_ms - t0) / span)
    lr, ls = s.label_vectors()
    assert ls[1] == pytest.approx(raw["sun_azimuth"] / 360) and ls[2] == pytest.approx(raw["sun_altitude"] / 90)
    s.sun_mode, s.sun_azimuth, s.sun_altitude = "direct", 90.0, 10.0
    assert s.label_vectors()[1][1:3].tolist() == pytest.approx([0.25, 10 / 90])
    s.relight, s.relight_time_ms = True, t0
    lr, ls = s.label_vectors()
    assert lr[0] == pytest.approx(0.0) and ls[0] == pytest.approx(raw["t"])  # reflectance from the other date


def test_nearest_capture_and_python_frames(tmp_path, monkeypatch):
    import ptl_widgets.scrubber as scrub

    proj = _tiny_project(tmp_path)
    model = random_model(n_refl=30, n_shade=20)
    monkeypatch.setattr(scrub, "load_project_export", lambda project: scrub.export_of(model))
    s = scrub.SplatScrubber(proj, long_side=32)
    s.time_ms = pd.Timestamp("2024-06-01 11:05", tz="UTC").value / 1e6
    s.cloud_cover = 75.0
    assert s.nearest_info["session"] == 1
    near = np.asarray(Image.open(io.BytesIO(s.nearest_jpeg)))
    assert near.shape == (24, 32, 3) and abs(near.mean() - 120) < 3  # scaled to long_side
    assert s.frame_jpeg == b""  # WebGL renders; Python stays idle
    s.webgl = "unavailable: test"
    frame = np.asarray(Image.open(io.BytesIO(s.frame_jpeg))).astype(float)
    expected = s.render_srgb().astype(float)
    assert frame.shape == expected.shape == (24, 96, 3)  # three views of 32 x 24
    assert np.abs(frame - expected).mean() < 4
    s.view = "shading"
    assert np.asarray(Image.open(io.BytesIO(s.frame_jpeg))).shape == (24, 32, 3)


def test_model_object_needs_location_and_time_range():
    from ptl_widgets.scrubber import SplatScrubber

    model = random_model(n_refl=5, n_shade=5)
    with pytest.raises(ValueError, match="pass lat= and lon="):
        SplatScrubber(model)
    with pytest.raises(ValueError, match="time_range"):
        SplatScrubber(model, lat=46.5, lon=6.6)
    s = SplatScrubber(model, lat=46.5, lon=6.6, time_range=("2024-01-01", "2024-12-31"), long_side=16)
    assert s.spec["out_size"] == [12, 16] and s.spec["reflectance"]["count"] == 5
    assert len(s.reflectance) == 5 * s.spec["reflectance"]["texels"] * 16
    assert "without a project" in s.nearest_info["caption"]


def test_project_export_is_found_and_missing_model_is_named(tmp_path):
    from ptl_core.splat.export import write_export
    from ptl_widgets.scrubber import SplatScrubber, load_project_export

    proj = _tiny_project(tmp_path)
    with pytest.raises(FileNotFoundError, match="no splat model.*splat/export/splat.json"):
        load_project_export(proj)
    model = random_model(n_refl=25, n_shade=15)
    write_export(model, proj.root / "splat" / "export")
    s = SplatScrubber(proj.root, long_side=32)
    assert s.spec["reflectance"]["count"] == 25 and s.spec["shading"]["count"] == 15
    assert s.spec["normalisation"]["sun_azimuth"] == [360.0, True]
    assert s.render_srgb().shape == (24, 96, 3)


def test_a_learned_cloud_cover_starts_mid_way_through_its_range(tmp_path):
    """A model trained without a weather record learned cloud cover per capture: the slider starts in the
    middle of what was learned, not at 0 (the clearest capture)."""
    import pandas as pd

    from ptl_core.splat.data import TrainingSet
    from ptl_core.splat.export import read_export, write_export
    from ptl_core.splat.model import ModelConfig, SplatModel
    from ptl_widgets.scrubber import SplatScrubber

    base = random_model(n_refl=5, n_shade=5)
    model = SplatModel(ModelConfig(**{**base.config_dict(), "latent_labels": ("cloud_cover",)}))
    model.load_state_dict(base.state_dict(), strict=False)
    with torch.no_grad():
        model.latent_raw.copy_(torch.logit(torch.tensor([[0.2], [0.3], [0.6], [0.7]])))
    labels = pd.DataFrame({"session": range(4), "t": [0.0, 0.3, 0.6, 1.0], "sun_azimuth": [120.0, 150, 180, 210],
                           "sun_altitude": [20.0, 40, 50, 30]})
    data = TrainingSet(np.zeros((4, 48, 64, 3), np.float32), np.ones((4, 48, 64), bool), labels,
                       shading_names=("t", "sun_azimuth", "sun_altitude"))
    write_export(model, tmp_path / "export", data)
    s = SplatScrubber(read_export(tmp_path / "export"), lat=46.5, lon=6.6, time_range=("2024-01-01", "2024-12-31"),
                      long_side=16)
    assert s.cloud_cover == pytest.approx(45.0, abs=1e-3)  # (20 + 70) / 2
    plain = SplatScrubber(base, lat=46.5, lon=6.6, time_range=("2024-01-01", "2024-12-31"), long_side=16)
    assert plain.cloud_cover == 0.0


def random_correction(m: int = 5, height: int = 24, width: int = 32, seed: int = 0, k: int = 3,
                      relight_weight: float = 1.0):
    """A ResidualCorrection with random residuals (up to +-0.5 in log light), each capture covering part of
    the canvas, over three shading labels (azimuth periodic)."""
    from ptl_core.splat.residual import ResidualCorrection

    rng = np.random.default_rng(seed)
    residuals = rng.uniform(-0.5, 0.5, (m, height, width, 3)).astype(np.float32)
    masks = np.ones((m, height, width), bool)
    for j in range(m):  # each capture misses a band of columns, as a rotated secondary would
        masks[j, :, rng.integers(0, width // 2):][:, : width // 3] = False
    residuals[~masks] = 0
    labels = rng.uniform(0, 1, (m, 3)).astype(np.float32)
    return ResidualCorrection(residuals, masks, labels, ("t", "sun_azimuth", "sun_altitude"), (False, True, False),
                              k, {k: 0.1}, np.arange(m), relight_weight)


def test_browser_correction_factor_matches_python(tmp_path):
    from ptl_core.splat.data import normalise_labels
    from ptl_widgets.scrubber import SplatScrubber

    module = _bundle(tmp_path, "js/lib/splat_correction.ts")
    model = random_model(n_refl=5, n_shade=5)
    s = SplatScrubber(model, lat=46.5, lon=6.6, time_range=("2024-01-01", "2024-12-31"), long_side=16,
                      residuals=random_correction())
    spec = s.residual_spec
    q = np.frombuffer(s.residuals, np.int16)
    assert q.size == 5 * 24 * 32 * 3 and (q == spec["uncovered"]).any()
    for raw in ({"t": 0.4, "sun_azimuth": 700.0, "sun_altitude": 35.0},
                {"t": 0.9, "sun_azimuth": 10.0, "sun_altitude": 5.0}):
        got = np.array(_node(tmp_path, module,
                             "const f = m.correctionFactor(inp.spec, Int16Array.from(inp.q), "
                             "m.residualQuery(inp.spec, inp.raw)); console.log(JSON.stringify(Array.from(f)));",
                             {"spec": spec, "q": q.tolist(), "raw": raw}), np.float64).reshape(24, 32, 4)
        want = np.exp(s._correction.log_factor(normalise_labels(raw, spec["names"])[0]))
        assert np.abs(want - 1).max() > 0.1  # a real correction, not a flat one
        np.testing.assert_allclose(got[..., :3], want, rtol=1e-5)
        assert (got[..., 3] == 1).all()


def test_scrubber_corrects_the_image_and_not_the_layers(tmp_path):
    import cv2

    from ptl_core.splat.data import normalise_labels
    from ptl_widgets.scrubber import SplatScrubber

    model = random_model(n_refl=60, n_shade=30)
    c = random_correction()
    kw = {"lat": 46.5, "lon": 6.6, "time_range": ("2024-01-01", "2024-12-31"), "long_side": 64}
    s = SplatScrubber(model, residuals=c, **kw)
    assert s.corrected and s.residual_spec["count"] == 5 and s.residual_spec["k"] == 3
    corrected = s.render()
    s.corrected = False
    plain = s.render()
    assert plain["image"].shape == corrected["image"].shape == (48, 64, 3)
    for layer in ("reflectance", "shading"):
        assert np.array_equal(plain[layer], corrected[layer])
    # the factor at the captures' size (24 x 32), resized to the view's, times the model's image in EPS light
    query = normalise_labels(s.raw_labels(), c.names)[0]
    factor = cv2.resize(np.exp(c.log_factor(query)).astype(np.float32), (64, 48), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_allclose(corrected["image"], (np.maximum(plain["image"], 0) + 1e-3) * factor - 1e-3,
                               rtol=2e-3, atol=2e-4)  # quantised residuals: 2.4e-4 in log light
    assert np.abs(corrected["image"] - plain["image"]).mean() > 1e-3
    # thousands of captures: fewer pixels, not hundreds of MB to the browser; still its Python render
    small = SplatScrubber(model, residuals=c, max_residual_bytes=5 * 12 * 16 * 3 * 2, **kw)
    assert (small.residual_spec["height"], small.residual_spec["width"]) == (12, 16)
    assert len(small.residuals) <= small.max_residual_bytes
    coarse = small.render()["image"]
    assert np.abs(coarse - corrected["image"]).mean() < np.abs(corrected["image"] - plain["image"]).mean()
    none = SplatScrubber(model, residuals=False, **kw)
    assert not none.corrected and none.residual_spec == {} and none.residuals == b""
    off = SplatScrubber(model, residuals=c, corrected=False, **kw)
    assert not off.corrected and off.residual_spec["count"] == 5
    with pytest.raises(TypeError, match="ResidualCorrection"):
        SplatScrubber(model, residuals="yes", **kw)
    # a correction that trusts the model's light by half: the render is raised to 0.5 before the factor
    half = SplatScrubber(model, residuals=random_correction(relight_weight=0.5), **kw)
    assert half.residual_spec["relight_weight"] == 0.5 and s.residual_spec["relight_weight"] == 1.0
    np.testing.assert_allclose(half.render()["image"], np.sqrt(np.maximum(plain["image"], 0) + 1e-3) * factor - 1e-3,
                               rtol=2e-3, atol=2e-4)


def test_a_project_scrubber_uses_the_residuals_of_its_model(tmp_path, caplog):
    from ptl_core.splat.export import write_export
    from ptl_core.splat.model import save_model
    from ptl_core.splat.residual import RESIDUALS_FILE, model_stamp
    from ptl_widgets.scrubber import SplatScrubber

    proj = _tiny_project(tmp_path)
    model = random_model(n_refl=25, n_shade=15)
    write_export(model, proj.root / "splat" / "export")
    save_model(model, proj.root / "splat" / "model.pt")
    c = random_correction()
    c.save(proj.root / "splat" / RESIDUALS_FILE, model=model_stamp(proj.root / "splat" / "model.pt"))
    s = SplatScrubber(proj.root, long_side=32)
    assert s.corrected and s.residual_spec["count"] == 5
    # a damaged residuals file: the model alone, and the file named
    good = (proj.root / "splat" / RESIDUALS_FILE).read_bytes()
    (proj.root / "splat" / RESIDUALS_FILE).write_bytes(good[:100])
    with caplog.at_level("WARNING"):
        broken = SplatScrubber(proj.root, long_side=32)
    assert not broken.corrected and RESIDUALS_FILE in caplog.text and "unreadable residuals" in caplog.text
    (proj.root / "splat" / RESIDUALS_FILE).write_bytes(good)
    # another model.pt than the one they were fitted to: the model alone
    save_model(random_model(n_refl=26, n_shade=15), proj.root / "splat" / "model.pt")
    stale = SplatScrubber(proj.root, long_side=32)
    assert not stale.corrected and stale.residual_spec == {}
