"""Time-splatting benchmark: held-out quality vs baselines, intrinsic images vs Weiss, covariance and
moving-mean ablations, and speed on this machine. Prints and writes benchmarks/results/splat.json.

    PYTHONPATH=. python3 benchmarks/splat.py [--quick] [--parts speed,demo,mini,synthetic,synthetic_mini]

Scenes: ``ptl_core.splat.data.moving_shadow_scene`` (a block casting a sun-dependent shadow over textured
ground, an object appearing half-way; exact reflectance and shading). "demo": 24 captures at 64x48 with 3
held out; "mini": a 70-capture time-lapse of it over a year at 128x96 with 7 held out. The project's own
synthetic street (``ptl_core.synthetic``; moments rendered exactly by ``synthetic_scene_set`` at 128 px):
"synthetic": 40 moments over a year of the demo preset's scene, 5 held out; "synthetic_mini": the "mini"
preset, a 70-capture mini time-lapse of one day, 7 held out. Ablations (demo, mini): diagonal label
covariance, moving mean, and the reflectance priors off. Every set also runs "reflectance_t_cloud" (beyond
the paper: reflectance over t and cloud cover, SSIM weight 0.5) and "rgb_shading" (that, with RGB shading;
on the street also with its chroma weight swept). "street_prior" adds the shadow-free estimate's window in
days and its large scales from Weiss (``reflectance_prior_days`` 60, ``reflectance_prior_lowpass`` 0.031,
``prior_decay`` 0.1),
"street_prior_chroma_0.2" that with chroma weight 0.2. Every set picks between the defaults and "street_prior"
on 5 validation sessions taken from its training set (``evaluate.choose_options``; "validation_choice" in the
JSON). ``--variants a,b`` runs only those and merges them into the results file's earlier runs of each part
("validation_choice" alone makes only the choice).
Reflectance error "in shadow" counts cast shadows (on the street: dark now, lit at other moments); "dark"
also counts surfaces the sun never reaches.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import torch
from _common import RESULTS_DIR, machine_info, read_results, write_results

from ptl_core.splat import compiled, train
from ptl_core.splat.data import moving_shadow_scene, synthetic_scene_set
from ptl_core.splat.evaluate import choose_options, heldout_scores, intrinsic_scores
from ptl_core.splat.model import GaussianOptions, GaussianSet, LabelSpec
from ptl_core.splat.options import DensifyOptions, OptimOptions

RESULTS = RESULTS_DIR / "splat.json"


def _scene_split(n, h, w, held, seed):
    data, _, truth = moving_shadow_scene(n_images=n, height=h, width=w, seed=seed)
    tr, te = data.split(held)
    keep = np.nonzero(~np.isin(data.sessions, held))[0]
    return tr, te, {k: v[keep] for k, v in truth.items()}


def quality(name, n, h, w, held, options, seed=0, lpips=True, ablations=(), scene_dir=None, lpips_runs=(),
            only=None, choose=None):
    if scene_dir is None:
        tr, te, truth = _scene_split(n, h, w, held, seed)
    else:
        data, truth = synthetic_scene_set(scene_dir, n_images=n, long_side=max(h, w), seed=seed)
        tr, te = data.split(held)
        keep = np.nonzero(~np.isin(data.sessions, held))[0]
        truth = {k: v[keep] for k, v in truth.items()}
    out = {"images": n, "size": [w, h], "heldout_sessions": held, "runs": {}}
    variants = [("full_covariance", {})] + list(ablations)
    if only is not None:
        variants = [v for v in variants if v[0] in only]
    for label, change in variants:
        opts = options.replace(**change)
        t0 = time.perf_counter()
        model = train.fit(tr, opts)
        fit_s = time.perf_counter() - t0
        with_lpips = lpips and (label == "full_covariance" or label in lpips_runs)
        scores = heldout_scores(model, tr, te, with_lpips=with_lpips)
        run = {"options_changed": change, "fit_seconds": round(fit_s, 1),
               "steps_per_second": model.report.steps_per_second,
               "gaussians": model.reflectance.count + model.shading.count, "heldout": scores}
        run["intrinsic"] = intrinsic_scores(model, tr, truth)
        out["runs"][label] = run
        s = scores
        print(f"[{name}] {label:16s} fit {fit_s:6.1f}s  splat PSNR {s['splat']['psnr']:.2f} SSIM "
              f"{s['splat']['ssim']:.3f} | nearest-t {s['nearest_time']['psnr']:.2f} | low-pass "
              f"{s['lowpass_time']['psnr']:.2f} (w={s['lowpass_width']}) | nearest-labels "
              f"{s['nearest_labels']['psnr']:.2f}", flush=True)
        if "intrinsic" in run:
            i = run["intrinsic"]
            print(f"[{name}] intrinsic SI-MSE refl/shad/refl-in-shadow: splat {i['splat']['si_mse_refl']:.5f} "
                  f"{i['splat']['si_mse_shad']:.5f} {i['splat']['si_mse_refl_shadow']:.5f} | Weiss "
                  f"{i['weiss']['si_mse_refl']:.5f} {i['weiss']['si_mse_shad']:.5f} "
                  f"{i['weiss']['si_mse_refl_shadow']:.5f}", flush=True)
            if "si_mse_refl_dark" in i["splat"]:
                print(f"[{name}] reflectance in every dark region (never-lit facades too): splat "
                      f"{i['splat']['si_mse_refl_dark']:.5f} | Weiss {i['weiss']['si_mse_refl_dark']:.5f}",
                      flush=True)
            if with_lpips:
                print(f"[{name}] LPIPS " + " ".join(f"{k} {v['lpips']:.3f}" for k, v in scores.items()
                                                    if isinstance(v, dict) and "lpips" in v), flush=True)
    if choose and (only is None or "validation_choice" in only or any(c in only for c in choose)):
        # One of the variants picked on validation sessions from the training set (never the held-out
        # ones), as the low-pass baseline's width is: its held-out scores are that variant's run.
        t0 = time.perf_counter()
        known = {"full_covariance": {}, **dict(ablations)}
        chosen, val = choose_options(tr, options, {c: known[c] for c in choose})
        out["validation_choice"] = {"candidates": list(choose), "chosen": chosen, "validation_scores": val,
                                    "n_validation": 5, "seconds": round(time.perf_counter() - t0, 1)}
        print(f"[{name}] chosen on validation: {chosen} " + " | ".join(
            f"{c} PSNR {v['psnr']:.2f} SSIM {v['ssim']:.4f} LPIPS {v['lpips']:.4f}" for c, v in val.items()),
            flush=True)
    return out


def _synth_scene(preset: str, overrides: dict) -> Path:
    """A `ptl synth` folder of ``preset`` (only its scene is used: moments are rendered exactly), made once."""
    from ptl_core.synthetic import generate

    out = Path(__file__).resolve().parent / ".cache" / f"synth-{preset}"
    return generate(out, preset, width=320, height=240, **overrides)


def _speed_model(n, h0, w0, seed=0):
    """A trained-looking random model: n Gaussians over a canvas, sizes like a 20k-Gaussian fit."""
    g = torch.Generator().manual_seed(seed)
    spec = LabelSpec(("t",), (False,))
    gs = GaussianSet(n, 3, spec, GaussianOptions(max_scale=40.0))
    with torch.no_grad():
        gs.means.copy_(torch.rand(n, 2, generator=g) * torch.tensor([w0, h0]))
        sigma = 0.7 / np.sqrt(n / (h0 * w0))
        gs.log_scales.copy_(np.log(sigma) + 0.3 * torch.randn(n, 2, generator=g))
        gs.angles.copy_(torch.rand(n, generator=g) * 3)
        gs.amps.copy_(torch.rand(n, 3, generator=g) * 0.1)
        gs.label_log_d.fill_(np.log(100.0))  # every Gaussian active: the worst case
    return gs


def _time_steps(gs, h, w, method, steps):
    opt = torch.optim.Adam(gs.parameters(), lr=1e-3)
    target = torch.rand(3, h, w)
    lab = torch.tensor([0.5])
    times = []
    for _ in range(steps + 1):
        t0 = time.perf_counter()
        img = gs.render(lab, h, w, 1.0, method=method)
        loss = (img - target).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    return float(np.median(times[1:]))


def speed(quick=False):
    h, w = 192, 256
    out = {"size": [w, h], "load_average_at_start": os.getloadavg()[0]}
    n = 20000
    gs = _speed_model(n, h, w)
    methods = ["windows", "tiles"]
    if compiled.available():
        methods.append("compiled")
    else:
        out["compiled_unavailable"] = compiled.unavailable_reason()
        print(f"[speed] compiled rasteriser unavailable: {out['compiled_unavailable']}", flush=True)
    for threads in (1, 2):
        torch.set_num_threads(threads)
        for method in methods:
            sec = _time_steps(gs, h, w, method, 3 if quick else (20 if method == "compiled" else 6))
            out[f"{method}_threads{threads}_step_seconds"] = sec
            print(f"[speed] {method}, {threads} thread(s): {1 / sec:.2f} steps/s ({sec * 1000:.0f} ms/step) at "
                  f"{w}x{h}, {n} Gaussians", flush=True)
    out["windows_step_seconds"] = min(out["windows_threads1_step_seconds"], out["windows_threads2_step_seconds"])
    out["windows_steps_per_second"] = 1 / out["windows_step_seconds"]
    if "compiled" in methods:
        best = min((1, 2), key=lambda t: out[f"compiled_threads{t}_step_seconds"])
        out["compiled_best_threads"] = best
        out["compiled_step_seconds"] = out[f"compiled_threads{best}_step_seconds"]
        out["compiled_steps_per_second"] = 1 / out["compiled_step_seconds"]
        out["speedup_compiled_vs_windows"] = out["windows_step_seconds"] / out["compiled_step_seconds"]
        for t in (1, 2):
            out[f"speedup_compiled_vs_windows_threads{t}"] = (out[f"windows_threads{t}_step_seconds"]
                                                              / out[f"compiled_threads{t}_step_seconds"])
        print(f"[speed] compiled: {out['compiled_steps_per_second']:.2f} steps/s ({best} thread(s)), "
              f"{out['speedup_compiled_vs_windows']:.1f}x the PyTorch windows path (best of 1 and 2 threads each)",
              flush=True)
    torch.set_num_threads(1)
    # Dense cost is exactly linear in the count: measure 1000 Gaussians, scale to 20000.
    n_dense = 1000
    dense = _speed_model(n_dense, h, w)
    sec = _time_steps(dense, h, w, "dense", 1 if quick else 2)
    out["dense_measured"] = {"gaussians": n_dense, "step_seconds": sec}
    out["dense_step_seconds_20k_extrapolated"] = sec * n / n_dense
    out["speedup_windows_vs_dense"] = out["dense_step_seconds_20k_extrapolated"] / out["windows_step_seconds"]
    print(f"[speed] dense: {sec:.2f} s/step for {n_dense} Gaussians -> {sec * n / n_dense:.0f} s/step for {n} "
          f"(linear); windows is {out['speedup_windows_vs_dense']:.0f}x faster", flush=True)
    if "compiled" in methods:
        out["speedup_compiled_vs_dense"] = out["dense_step_seconds_20k_extrapolated"] / out["compiled_step_seconds"]
        print(f"[speed] compiled is {out['speedup_compiled_vs_dense']:.0f}x faster than dense", flush=True)
    # Render at 512x384 (forward only, no grad), 1 thread.
    big = _speed_model(n, h, w)
    lab = torch.tensor([0.5])
    for method, key in (("windows", "render_512x384_seconds"), ("compiled", "compiled_render_512x384_seconds")):
        if method not in methods:
            continue
        with torch.no_grad():
            times = []
            for _ in range(4):
                t0 = time.perf_counter()
                big.render(lab, 384, 512, 2.0, method=method)
                times.append(time.perf_counter() - t0)
        out[key] = float(np.median(times[1:]))
        print(f"[speed] render 512x384 ({method}): {out[key] * 1000:.0f} ms/frame", flush=True)
    out["full_training_step"] = full_training_steps(methods, quick)
    out["load_average_at_end"] = os.getloadavg()[0]
    return out


def full_training_steps(methods, quick=False):
    """Whole ``train.fit`` steps (both Gaussian sets, label terms, white balance, exposure, sRGB L1 + SSIM,
    the reflectance priors, Adam) at 256x192 with 20k Gaussians: what a user's `ptl splat train` runs."""
    data, _, _ = moving_shadow_scene(n_images=8, height=192, width=256, seed=0)
    iters = 20 if quick else 60
    out = {"images": 8, "size": [256, 192], "gaussians": 20000, "iterations": iters}
    for method in [m for m in methods if m in ("windows", "compiled")]:
        opts = train.TrainOptions(gaussians=20000, iterations=iters, long_side=256, checkpoint_every=0,
                                  method=method, threads=1, optim=OptimOptions(coarse_fraction=0.0),
                                  densify=DensifyOptions(every=0))
        model = train.fit(data, opts)
        out[f"{method}_steps_per_second"] = model.report.steps_per_second
        print(f"[speed] full training step ({method}, 1 thread): {model.report.steps_per_second:.2f} steps/s "
              f"at 256x192, 20k Gaussians", flush=True)
    if "compiled_steps_per_second" in out:
        out["speedup_compiled_vs_windows"] = out["compiled_steps_per_second"] / out["windows_steps_per_second"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="fewer iterations (smoke run)")
    ap.add_argument("--parts", default="speed,demo,mini,synthetic,synthetic_mini")
    ap.add_argument("--variants", default=None, help="only these runs (comma-separated labels, e.g. "
                    "street_prior); they are merged into the parts' runs already in the results file")
    ap.add_argument("--synth", default=None, help="a `ptl synth` folder for the part 'synthetic' (default: the "
                    "demo preset's scene with 12 sessions, generated under benchmarks/.cache/)")
    args = ap.parse_args()
    parts = args.parts.split(",")
    result = {"machine": machine_info(torch=torch.__version__), "quick": args.quick}
    iters = 400 if args.quick else 1600
    # Beyond the paper: reflectance also over cloud cover (the sky's clouds are colour the one-channel
    # shading cannot carry), with more SSIM in the loss.
    t_cloud = ("reflectance_t_cloud", {"reflectance_labels": ("t", "cloud_cover"), "ssim_weight": 0.5})
    # ... and RGB shading (the light's colour, kept near grey by ``shading_chroma``) on top of it.
    rgb = ("rgb_shading", {"reflectance_labels": ("t", "cloud_cover"), "shading_channels": 3, "ssim_weight": 0.5})
    ablations = [("diagonal_covariance", {"full_covariance": False}),
                 ("moving_mean", {"moving_mean": True}),
                 ("no_reflectance_priors", {"reflectance_tv": 0.0, "reflectance_prior": 0.0}), t_cloud, rgb]
    # The chroma weight of RGB shading, swept on the street (it trades SSIM for LPIPS on the clouds).
    chroma_sweep = [(f"rgb_shading_chroma_{c}", {**rgb[1], "shading_chroma": c}) for c in (0.2, 0.65, 0.8)]
    # The street options: the shadow-free estimate's window in days (60: the whole of a one-day
    # time-lapse, about 0.15 of a year) and its large scales from Weiss, the priors falling to 0.1 of their
    # weight (they set the split, then let go); also at chroma 0.2. Every set runs them (the toy scenes have
    # no capture times: their window stays 0.15 in t), and every set picks between the defaults and the
    # street options on validation sessions.
    prior = {**rgb[1], "reflectance_prior_lowpass": 0.031, "reflectance_prior_days": 60.0, "prior_decay": 0.1}
    street = [("street_prior", prior), ("street_prior_chroma_0.2", {**prior, "shading_chroma": 0.2})]
    ablations += street
    extra_lpips = (("reflectance_t_cloud", "rgb_shading") + tuple(name for name, _ in chroma_sweep)
                   + tuple(name for name, _ in street))
    only = set(args.variants.split(",")) if args.variants else None
    choose = ["full_covariance", "street_prior"]
    if "speed" in parts:
        result["speed"] = speed(args.quick)
    if "demo" in parts:
        result["demo"] = quality("demo", 24, 48, 64, [5, 12, 19],
                                 train.TrainOptions(gaussians=4000, iterations=iters, long_side=64,
                                                    densify=DensifyOptions(every=150), checkpoint_every=0),
                                 ablations=ablations, lpips_runs=extra_lpips, only=only, choose=choose)
    if "mini" in parts:
        result["mini"] = quality("mini", 70, 96, 128, [3, 17, 29, 42, 51, 60, 66],
                                 train.TrainOptions(gaussians=10000, iterations=int(iters * 1.125), long_side=128,
                                                    densify=DensifyOptions(every=250), checkpoint_every=0),
                                 seed=1, ablations=ablations, lpips_runs=extra_lpips, only=only, choose=choose)
    for part, preset, overrides, n, held in (
            ("synthetic", "demo", {"n_sessions": 12}, 40, [3, 11, 19, 27, 35]),
            ("synthetic_mini", "mini", {}, 70, [3, 17, 29, 42, 51, 60, 66])):
        if part not in parts:
            continue
        scene_dir = Path(args.synth) if (args.synth and part == "synthetic") else _synth_scene(preset, overrides)
        result[part] = quality(part, n, 81, 128, held,
                               train.TrainOptions(gaussians=15000, iterations=int(iters * 1.5), long_side=128,
                                                  densify=DensifyOptions(every=250), checkpoint_every=0),
                               scene_dir=scene_dir, ablations=[t_cloud, rgb, *chroma_sweep, *street],
                               lpips_runs=extra_lpips, only=only, choose=choose)
        result[part]["scene"] = {"preset": preset, "overrides": overrides} if not args.synth else str(scene_dir)
    # Keep the parts this run does not redo, read at the end: two runs (one per core) may share the file.
    latest = read_results(RESULTS)
    if args.variants:  # merge the runs made now into each part's earlier runs
        for part in parts:
            if part in latest and part in result:
                merged = {**latest[part], **{k: v for k, v in result[part].items() if k != "runs"}}
                merged["runs"] = {**latest[part].get("runs", {}), **result[part]["runs"]}
                result[part] = merged
    write_results(RESULTS, {**{k: v for k, v in latest.items() if k not in parts}, **result})


if __name__ == "__main__":
    main()
