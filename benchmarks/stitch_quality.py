"""Stitching benchmark: quality against synthetic truth, speed, and memory as sessions grow.

Writes ``benchmarks/results/stitch_quality.json`` and prints a summary. Three parts:

quality
    ``ptl_core.synthetic`` sessions (photos with auto exposure, white balance, vignetting, noise, JPEG) stitched
    on the truth canvas with the truth homographies by (a) ``ptl_core.stitch`` (gains, radial weights, primary
    over), (b) plain averaging (uniform weights, no gains), (c) OpenStitching's ``stitching`` components (its
    exposure compensator, DP seam finder and multiband blender) fed the same warped images, and (d) the whole
    OpenStitching pipeline with its own features and cameras (its panorama is aligned to the truth canvas by
    SIFT + RANSAC before scoring, which only flatters it). Scores: PSNR (sRGB) against the truth render in the
    primary photo's exposure/white balance inside the covered area, and a seam score: RMS of the low-passed
    error (Gaussian, 4 px) within 6 px of an image border over the same far from every border (1.0 = borders no
    worse than interiors), plus that near-border RMS in 8-bit levels.
speed
    seconds per session for 5 photos of 1024x768 (JPEG on disk) on this machine: ``stitch_session`` alone, and
    the whole project step (read, stitch, encode, write).
memory
    peak RSS of ``ptl stitch`` + ``ptl timelapse`` child processes on 100 and 400 small sessions.

Run: ``python3 benchmarks/stitch_quality.py [--quick]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from _common import REPO, RESULTS_DIR, machine_info, read_results, write_results

from ptl_core import stitch as st
from ptl_core.homography import H_COLS, from_table, normalize
from ptl_core.images import linear_to_srgb, srgb_to_linear
from ptl_core.project import Project
from tests.test_stitch_helpers import write_project

RESULTS = RESULTS_DIR / "stitch_quality.json"


# ------------------------------------------------------------------------------------------------
# quality on ptl_core.synthetic

def _srgb(lin):
    return linear_to_srgb(np.clip(lin, 0, 1))


def _footprints(images, homs, canvas):
    out = []
    for img, H in zip(images, homs, strict=True):
        m = cv2.warpPerspective(np.full(img.shape[:2], 255, np.uint8), H, (canvas.width, canvas.height),
                                flags=cv2.INTER_NEAREST)
        out.append(m > 0)
    return out


def seam_masks(footprints, coverage_inner, band=6, far=20):
    """Pixels within ``band`` px of some image border (inside the covered area) and pixels far from all borders."""
    near = np.zeros_like(coverage_inner)
    dist_min = np.full(coverage_inner.shape, np.inf, np.float32)
    for fp in footprints:
        d_in = cv2.distanceTransform(fp.astype(np.uint8), cv2.DIST_L2, 3)
        d_out = cv2.distanceTransform((~fp).astype(np.uint8), cv2.DIST_L2, 3)
        d = np.where(fp, d_in, d_out)  # distance to this image's border from either side
        near |= d <= band
        dist_min = np.minimum(dist_min, d)
    return near & coverage_inner, (dist_min > far) & coverage_inner


def openstitching_compose(images8, homs, canvas):
    """OpenStitching's exposure compensation, seam finding and multiband blending on our warps."""
    from stitching.blender import Blender
    from stitching.exposure_error_compensator import ExposureErrorCompensator
    from stitching.seam_finder import SeamFinder

    warped, masks, corners, sizes = [], [], [], []
    for img, H in zip(images8, homs, strict=True):
        roi = st.canvas_roi(H, img.shape[1], img.shape[0], canvas)
        x0, y0, x1, y1 = roi
        T = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]])
        bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
        w = cv2.warpPerspective(bgr, T @ H, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR)
        m = cv2.warpPerspective(np.full(img.shape[:2], 255, np.uint8), T @ H, (x1 - x0, y1 - y0),
                                flags=cv2.INTER_NEAREST)
        warped.append(w)
        masks.append(m)
        corners.append((x0, y0))
        sizes.append((x1 - x0, y1 - y0))
    comp = ExposureErrorCompensator()
    comp.feed(corners, warped, masks)
    warped = [comp.apply(i, c, w, m) for i, (c, w, m) in enumerate(zip(corners, warped, masks, strict=True))]
    warped = [w.get() if isinstance(w, cv2.UMat) else w for w in warped]
    seams = SeamFinder().find(warped, corners, masks)
    seams = [s.get() if isinstance(s, cv2.UMat) else s for s in seams]
    blender = Blender()
    blender.prepare(corners, sizes)
    for w, s, c in zip(warped, seams, corners, strict=True):
        blender.feed(w, s, c)
    pano, mask = blender.blend()
    pano = pano.get() if isinstance(pano, cv2.UMat) else pano
    mask = mask.get() if isinstance(mask, cv2.UMat) else mask
    dst = cv2.detail.resultRoi(corners=corners, sizes=sizes)
    out = np.zeros((canvas.height, canvas.width, 3), np.uint8)
    cov = np.zeros((canvas.height, canvas.width), bool)
    x, y = dst[0], dst[1]
    h, w = pano.shape[:2]
    ys, xs = slice(max(0, y), min(canvas.height, y + h)), slice(max(0, x), min(canvas.width, x + w))
    sub = (slice(ys.start - y, ys.stop - y), slice(xs.start - x, xs.stop - x))
    out[ys, xs] = cv2.cvtColor(pano[sub], cv2.COLOR_BGR2RGB)
    cov[ys, xs] = mask[sub] > 0
    return out, cov


def openstitching_full(images8, truth8):
    """The whole OpenStitching pipeline; its panorama aligned to the truth canvas (SIFT + RANSAC) for scoring."""
    from stitching import Stitcher

    t = time.perf_counter()
    # warper "plane": the truth canvas is a plane, so its panorama is one homography away from the truth
    pano = Stitcher(detector="sift", confidence_threshold=0.3, crop=False, warper_type="plane").stitch(
        [cv2.cvtColor(i, cv2.COLOR_RGB2BGR) for i in images8])
    seconds = time.perf_counter() - t
    sift = cv2.SIFT_create(4000)
    ka, da = sift.detectAndCompute(cv2.cvtColor(pano, cv2.COLOR_BGR2GRAY), None)
    kb, db = sift.detectAndCompute(cv2.cvtColor(truth8, cv2.COLOR_RGB2GRAY), None)
    good = [m for m, n in cv2.BFMatcher().knnMatch(da, db, k=2) if m.distance < 0.75 * n.distance]
    H, _ = cv2.findHomography(np.float32([ka[m.queryIdx].pt for m in good]),
                              np.float32([kb[m.trainIdx].pt for m in good]), cv2.RANSAC, 2.0)
    h, w = truth8.shape[:2]
    aligned = cv2.cvtColor(cv2.warpPerspective(pano, H, (w, h)), cv2.COLOR_BGR2RGB)
    valid = cv2.warpPerspective((pano.sum(axis=2) > 0).astype(np.uint8), H, (w, h), flags=cv2.INTER_NEAREST) > 0
    return aligned, valid, seconds


def reexpose(img8: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """Apply a per-channel linear gain to an 8-bit sRGB photo (as a phone re-metering each shot would)."""
    lin = srgb_to_linear(img8.astype(np.float32) / 255) * gain.astype(np.float32)
    return np.round(_srgb(lin) * 255).astype(np.uint8)


def quality(n_sessions: int, width: int, height: int, workdir: Path, with_full: bool = True,
            exposure_jitter_ev: float = 0.6, wb_jitter: float = 0.08, vignetting: float = 0.0) -> dict:
    from ptl_core import synthetic

    # The generator locks exposure and white balance per session; phones re-meter every shot, so each
    # secondary photo gets its own gain here (the primary keeps the truth exposure the panorama is scored in).
    out = synthetic.generate(workdir / "synth", "demo", n_sessions=n_sessions, width=width, height=height,
                             overwrite=True, mini_timelapse=0, vignetting=vignetting)
    rng = np.random.default_rng(0)
    truth = synthetic.load_truth(out)
    scene = synthetic.load_scene(out)
    meta = json.loads((out / "scene.json").read_text())
    cw, ch = meta["canvas_size"]
    canvas = st.Canvas(cw, ch, np.asarray(meta["H_ref"]))  # reference -> canvas of the truth
    per_session = []
    for s, rows in truth.groupby("session", sort=True):
        rows = rows.sort_values("time")
        if len(rows) < 2:
            continue
        images8 = [cv2.cvtColor(cv2.imread(str(out / "images" / r.image)), cv2.COLOR_BGR2RGB)
                   for r in rows.itertuples()]
        shot_gains = [np.ones(3)] + [2.0 ** rng.uniform(-exposure_jitter_ev, exposure_jitter_ev)
                                     * rng.uniform(1 - wb_jitter, 1 + wb_jitter, 3) for _ in images8[1:]]
        images8 = [images8[0]] + [reexpose(i, g) for i, g in zip(images8[1:], shot_gains[1:], strict=True)]
        homs = list(normalize(from_table(rows)))
        prim = rows.iloc[0]
        render = scene.render(prim.time, prim.sun_azimuth, prim.sun_altitude, prim.cloud_cover)["image"]
        wb = np.array([prim.wb_r, prim.wb_g, prim.wb_b], np.float32)
        expected = _srgb(render * np.float32(prim.exposure) * wb)  # the truth as the primary photo exposes it
        results = {}
        t = time.perf_counter()
        ours = st.stitch_session(images8, homs, canvas, st.BlendOptions(), primary=0)
        results["ours"] = (_srgb(ours.color), time.perf_counter() - t)
        t = time.perf_counter()
        plain = st.stitch_session(images8, homs, canvas, st.BlendOptions(alpha_power=0.0, border_feather=0.0,
                                                                         gains=False, primary_over=False))
        results["plain_average"] = (_srgb(plain.color), time.perf_counter() - t)
        t = time.perf_counter()
        try:
            os8, os_cov = openstitching_compose(images8, homs, canvas)
            results["openstitching_components"] = (os8.astype(np.float32) / 255, time.perf_counter() - t)
        except Exception as exc:  # report, do not hide, a failure of the comparison
            results["openstitching_components"] = (None, f"{type(exc).__name__}: {exc}")
            os_cov = np.ones((ch, cw), bool)
        full_valid = np.ones((ch, cw), bool)
        if with_full:
            try:
                a8, full_valid, secs = openstitching_full(images8, np.round(expected * 255).astype(np.uint8))
                results["openstitching_full"] = (a8.astype(np.float32) / 255, secs)
            except Exception as exc:
                results["openstitching_full"] = (None, f"{type(exc).__name__}: {exc}")
        inner = cv2.erode((ours.coverage >= 1).astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool) & os_cov
        near, far = seam_masks(_footprints(images8, homs, canvas), inner)
        row = {"session": int(s), "n_images": len(rows), "night": bool(prim.night),
               "shot_gain_spread": float(np.max(shot_gains) / np.min(shot_gains)),
               "covered_fraction": float(inner.mean())}
        for name, (img, secs) in results.items():
            if img is None:
                row[name] = {"error": secs}
                continue
            m = inner & (full_valid if name == "openstitching_full" else True)
            diff = img - expected
            mse = float((diff ** 2)[m].mean())
            # Low-pass the error so resampling noise on fine texture drops out and exposure steps/seams stay.
            low = cv2.GaussianBlur(diff, (0, 0), 4.0)
            rms_near = float(np.sqrt((low ** 2)[near & m].mean())) if (near & m).any() else float("nan")
            rms_far = float(np.sqrt((low ** 2)[far & m].mean())) if (far & m).any() else float("nan")
            row[name] = {"psnr_db": 10 * np.log10(1 / mse), "seam_score": rms_near / rms_far,
                         "seam_rms_levels": 255 * rms_near, "seconds": float(secs)}
        per_session.append(row)
    summary = {}
    for name in ("ours", "plain_average", "openstitching_components", "openstitching_full"):
        vals = [r[name] for r in per_session if name in r and "psnr_db" in r[name]]
        day = [v for v, r in zip(vals, [r for r in per_session if name in r and "psnr_db" in r[name]],
                                 strict=True) if not r["night"]]
        if vals:
            summary[name] = {
                "mean_psnr_db": float(np.mean([v["psnr_db"] for v in vals])),
                "mean_psnr_db_day": float(np.mean([v["psnr_db"] for v in day])) if day else None,
                "median_seam_score": float(np.nanmedian([v["seam_score"] for v in vals])),
                "mean_seam_rms_levels": float(np.nanmean([v["seam_rms_levels"] for v in vals])),
                "mean_seconds": float(np.mean([v["seconds"] for v in vals])),
                "sessions_scored": len(vals),
                "failures": sum(1 for r in per_session if name in r and "error" in r[name]),
            }
    return {"config": {"generator": "ptl_core.synthetic demo preset", "n_sessions": n_sessions,
                       "image_size": [width, height], "canvas": [cw, ch], "vignetting": vignetting,
                       "exposure_jitter_ev": exposure_jitter_ev, "wb_jitter": wb_jitter},
            "summary": summary, "sessions": per_session}


# ------------------------------------------------------------------------------------------------
# small texture projects (speed, memory)

def texture(height, width, seed=0):
    rng = np.random.default_rng(seed)
    out = np.zeros((height, width, 3), np.float32)
    for cell, amp in ((64, 0.5), (12, 0.3), (3, 0.2)):
        small = rng.random((max(2, height // cell), max(2, width // cell), 3)).astype(np.float32)
        out += amp * cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
    return np.clip(0.03 + 0.75 * (out - out.min()) / (out.max() - out.min()), 0, 1).astype(np.float32)


def texture_project(root: Path, n_sessions: int, per_session: int, size: tuple[int, int], seed: int = 0,
                    jpeg: bool = True) -> Project:
    """Photos of a textured plane with known translations/gains; catalog + registration written directly."""
    rng = np.random.default_rng(seed)
    w, h = size
    scene = texture(int(h * 1.8), int(w * 1.8), seed)
    sh, sw = scene.shape[:2]
    photos = root / "photos"
    photos.mkdir(parents=True, exist_ok=True)
    ref_off = np.array([(sw - w) / 2, (sh - h) / 2])
    rows = []
    t0 = pd.Timestamp("2024-01-01 12:00", tz="UTC")
    views = []
    for j in range(per_session):  # the same few views each session keep writing cheap
        off = ref_off if j == 0 else ref_off + rng.uniform(-0.35, 0.35, 2) * [w, h]
        H = np.array([[1, 0, off[0]], [0, 1, off[1]], [0, 0, 1.0]])
        lin = cv2.warpPerspective(scene, H, (w, h), flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR)
        views.append((H, lin))
    for s in range(n_sessions):
        for j, (H, lin) in enumerate(views):
            g = 1.0 if j == 0 else rng.uniform(0.7, 1.3)
            rgb8 = np.round(linear_to_srgb(np.clip(lin * g, 0, 1)) * 255).astype(np.uint8)
            name = f"s{s:05d}_{j}.{'jpg' if jpeg else 'png'}"
            ok, buf = cv2.imencode("." + name.split(".")[-1], cv2.cvtColor(rgb8, cv2.COLOR_RGB2BGR))
            (photos / name).write_bytes(buf.tobytes())
            Hr = np.linalg.inv(views[0][0]) @ H
            rows.append({"image_id": len(rows), "image": name, "session": s, "is_primary": j == 0,
                         "time": t0 + pd.Timedelta(hours=6 * s, seconds=j), "utc_offset": 0.0, "width": w,
                         "height": h, "registered": True, "reference": "s00000_0." + ("jpg" if jpeg else "png"),
                         "hops": 1, "component": 0, **dict(zip(H_COLS, (Hr / Hr[2, 2]).ravel(), strict=True))})
    return write_project(root, photos, pd.DataFrame(rows))


def speed(workdir: Path, n_sessions: int = 3, per_session: int = 5, size=(1024, 768)) -> dict:
    project = texture_project(workdir / "speed", n_sessions, per_session, size, seed=1)
    from ptl_core.images import read_image

    reg = project.read("registration")
    stitcher = st.Stitcher()
    canvas = st.CanvasOptions().make(size)
    times, cpu = [], []
    for _, rows in reg.groupby("session"):
        images = [read_image(project.image_path(r.image)) for r in rows.itertuples()]
        homs = [canvas.image_to_canvas(np.array([getattr(r, c) for c in H_COLS]).reshape(3, 3))
                for r in rows.itertuples()]
        t, c = time.perf_counter(), time.process_time()
        stitcher.stitch(images, homs, canvas)
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)  # CPU seconds (all threads): less sensitive to a shared machine
    t, c = time.perf_counter(), time.process_time()
    report = stitcher.run(project, progress=False)
    total, total_cpu = time.perf_counter() - t, time.process_time() - c
    assert len(report.stitched) == n_sessions, report.summary()
    return {"images_per_session": per_session, "image_size": list(size),
            "canvas": [report.canvas.width, report.canvas.height],
            "stitch_session_seconds_per_session": float(np.median(times)),
            "stitch_session_cpu_seconds_per_session": float(np.median(cpu)),
            "project_step_seconds_per_session": total / n_sessions,
            "project_step_seconds_per_image": total / (n_sessions * per_session),
            "project_step_cpu_seconds_per_image": total_cpu / (n_sessions * per_session),
            "paper_seconds_per_image": 2.0, "cpu_threads_opencv": cv2.getNumThreads()}


# ------------------------------------------------------------------------------------------------
# memory (child processes)

def _vm(key: str) -> float:
    """A /proc/self/status field in MiB (VmHWM: peak RSS of this process image; ru_maxrss would include the
    parent's peak, which Linux carries across fork + exec)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return float(line.split()[1]) / 1024
    return float("nan")


def _reset_peak() -> None:
    Path("/proc/self/clear_refs").write_text("5")  # Linux: reset VmHWM to the current RSS


def memory_child(root: Path) -> None:
    """Stitch and make a time-lapse of an existing project; print peak RSS (MiB) of each step."""
    from ptl_core.timelapse import TimelapseOptions, make_timelapse

    after_imports = _vm("VmRSS")
    _reset_peak()
    t = time.perf_counter()
    report = st.stitch_project(root / "project", progress=False)
    t_stitch = time.perf_counter() - t
    peak_stitch = _vm("VmHWM")
    _reset_peak()
    t = time.perf_counter()
    make_timelapse(root / "project", root / "lapse.mp4", TimelapseOptions(smooth=2.0), progress=False)
    t_lapse = time.perf_counter() - t
    peak_lapse = _vm("VmHWM")
    print(json.dumps({"sessions": len(report.stitched), "rss_after_imports_mib": after_imports,
                      "peak_rss_stitch_mib": peak_stitch, "peak_rss_timelapse_mib": peak_lapse,
                      "peak_rss_total_mib": max(peak_stitch, peak_lapse),
                      "stitch_seconds": t_stitch, "timelapse_seconds": t_lapse}))


def memory(workdir: Path, counts=(100, 400), size=(96, 72)) -> dict:
    out = {}
    for n in counts:
        root = workdir / f"mem{n}"
        texture_project(root, n, 2, size, seed=2)
        env = dict(os.environ, PYTHONPATH=str(REPO))
        res = subprocess.run([sys.executable, __file__, "--memory-child", str(root)], capture_output=True,
                             text=True, env=env, timeout=1800)
        if res.returncode != 0:
            raise RuntimeError(f"memory child for {n} sessions failed: {res.stderr[-2000:]}")
        out[str(n)] = json.loads(res.stdout.strip().splitlines()[-1])
    a, b = out[str(counts[0])], out[str(counts[-1])]
    out["peak_growth_mib"] = b["peak_rss_total_mib"] - a["peak_rss_total_mib"]
    out["image_size"] = list(size)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer sessions and no full OpenStitching run")
    p.add_argument("--parts", default="quality,speed,memory")
    p.add_argument("--memory-child", type=Path, default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.memory_child is not None:
        memory_child(args.memory_child)
        return 0
    parts = set(args.parts.split(","))
    result = read_results(RESULTS)
    result["machine"] = machine_info(opencv=cv2.__version__)
    with tempfile.TemporaryDirectory(prefix="ptl_bench_stitch_") as tmp:
        tmp = Path(tmp)
        if "quality" in parts:
            t = time.perf_counter()
            result["quality"] = quality(6 if args.quick else 12, 320, 240, tmp, with_full=not args.quick)
            result["quality"]["seconds"] = time.perf_counter() - t
            for name, v in result["quality"]["summary"].items():
                print(f"quality {name:26s} PSNR {v['mean_psnr_db']:6.2f} dB  seam {v['median_seam_score']:.3f} "
                      f"({v['mean_seam_rms_levels']:.1f} levels)  "
                      f"{v['mean_seconds']:.3f} s/session  ({v['sessions_scored']} sessions, "
                      f"{v['failures']} failed)")
        if "speed" in parts:
            load_before = os.getloadavg()[0]
            result["speed"] = speed(tmp)
            # The machine is shared: the load average says how contended these timings were.
            result["speed"]["load_average_1min"] = [load_before, os.getloadavg()[0]]
            sp = result["speed"]
            print(f"speed: stitch_session {sp['stitch_session_seconds_per_session']:.2f} s/session "
                  f"({sp['stitch_session_cpu_seconds_per_session']:.2f} CPU s), project step "
                  f"{sp['project_step_seconds_per_session']:.2f} s/session "
                  f"({sp['project_step_seconds_per_image']:.3f} s/image; paper 2 s/image)")
        if "memory" in parts:
            result["memory"] = memory(tmp)
            for n in ("100", "400"):
                m = result["memory"][n]
                print(f"memory {n} sessions: peak RSS stitch {m['peak_rss_stitch_mib']:.0f} MiB, time-lapse "
                      f"{m['peak_rss_timelapse_mib']:.0f} MiB (after imports {m['rss_after_imports_mib']:.0f}); "
                      f"stitch {m['stitch_seconds']:.1f} s, time-lapse {m['timelapse_seconds']:.1f} s")
    write_results(RESULTS, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
