"""Time splatting on real light: held-out frames of two real webcam time-lapses, model vs baselines vs oracle.

    PYTHONPATH=. python3 benchmarks/splat_real.py [--sets chamonix,mexico] [--variants defaults,...]
    PYTHONPATH=. python3 benchmarks/splat_real.py --sets mexico --folds 8   # every frame held out once

Data: ``../shared/data/webcam_timelapse/{chamonix,mexico}`` (40 frames each over months, UTC time in the file
name, no cloud-cover record; see that folder's README). Each set goes through the normal pipeline into
``benchmarks/.cache/real-<set>/`` (made once, reused): ``ptl ingest``, ``ptl labels --lat --lon --offline``
(places from the README; cloud cover stays unknown), ``ptl register``, ``ptl stitch --margin 0 --format png``
(the reference frame's canvas: the frames are already aligned, so the margin would only be empty border).
The training set is ``load_project`` at its default 256 px, less every pair of frames that are the same
picture under two time stamps (mexico holds six such pairs: a webcam serving a stale frame; see
``duplicate_frames``); of the rest, every 8th session (4, 12, 20, 28, 36: the middle
of each block of 8, so none is an extrapolation past the ends) is held out, the rest train the model with
the given options ("defaults": ``TrainOptions()`` untouched). Held-out frames are rendered from their
labels and scored beside nearest-in-time, nearest-in-sun (nearest in the shading labels t, sun azimuth,
sun altitude), label-kNN, temporal low-pass, Weiss and the oracle (``evaluate.heldout_scores`` with
``extended=True``): PSNR, SSIM and LPIPS (stlpips, offline) on the pixels both cover, sRGB, after a
per-channel gain fitted to each prediction (``gain=True``). ``--variants a,b`` runs only those and merges
them into the results file's earlier runs. ``--folds 8`` repeats the defaults for each of the 8 offsets
(every frame held out once, the first and last included) and records the means over all frames ("folds"),
with the frame-by-frame differences to each baseline (mean, standard error, frames better: "paired_vs_baselines").
Beside the model's own renders, each run scores them corrected by the training captures' residuals
(``splat_residual``, ``ptl_core.splat.residual``: regression kriging, beyond the paper), made as
``ptl splat train`` makes it (``select.fit_correction``: its relight weight chosen on every 3rd training
session, with one more model trained without them).
``--oracle-gap`` (no model) records on the folds' splits where the oracle's frame ranks among the training
frames by distance in the labels and in time, and the best PSNR among the ``k`` label-nearest frames: how
far the labels can lead toward the oracle ("oracle_gap"). ``--detail-check`` (the defaults' fold models from
``--model-cache``) scores how much SSIM rests on detail under 2 px and whose fine detail scores best
("detail_check"; analysis, no method of the product). ``--relight-check`` (the same models) scores the
residual correction at each ``relight_weight`` (how far it trusts the model's light; 1: in full) and at
the weight the defaults choose on validation sessions of each training set (``ptl splat train
--relight-validation-every 3``), its model without them cached as any other ("relight_check").
``--model-cache DIR`` keeps each fitted model there under its set, options and held-out sessions and reuses
it when all three match (training is deterministic: the same commit's training code gives the same model;
the results file records which runs reused one).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from _common import REPO, RESULTS_DIR, machine_info, read_results, write_results

from ptl_core.project import atomic_write_text
from ptl_core.splat import train
from ptl_core.splat.data import load_project
from ptl_core.splat.evaluate import EXTENDED_METHODS, RESIDUAL_METHOD, heldout_scores
from ptl_core.splat.model import load_model, save_model
from ptl_core.splat.select import WEATHERLESS_CANDIDATES

RESULTS = RESULTS_DIR / "splat_real.json"
DATA = REPO.parent / "shared" / "data" / "webcam_timelapse"
CACHE = Path(__file__).resolve().parent / ".cache"
PLACES = {"chamonix": (45.92, 6.87), "mexico": (19.43, -99.13)}  # the data README's approximate places
HOLDOUT_EVERY, HOLDOUT_OFFSET = 8, 4
SCORED = (*EXTENDED_METHODS, RESIDUAL_METHOD)  # what a run reports
MODEL_CACHE: Path | None = None  # --model-cache
DETAIL_SIGMA = 2.0  # px at the training size: detail finer than this is what ``detail_check`` swaps
CUDA_NOTE = "no GPU lent to this task (device status: not drawn)"

# Option changes measured against the defaults (flat names, as ``TrainOptions.replace`` takes them).
VARIANTS: dict[str, dict] = {
    "defaults": {},
    # choose between ptl_core.splat.select's candidates on every 6th training session (about 3x the time)
    "validation_choice": {"validation_every": 6},
    # the "steady" candidate of ptl_core.splat.select, always
    "steady": dict(WEATHERLESS_CANDIDATES["steady"]),
    # shading without the latent cloud cover (the default until it was measured here)
    "no_latent": {"latent_cloud_cover": False},
    # the latent cloud cover left at its overcast-index estimate (not learned)
    "latent_fixed": {"latent_lr": 0.0},
    # the latent learned faster
    "latent_lr_0.01": {"latent_lr": 0.01},
    # a trimmed loss: the worst-fitted 10 % of each render's pixels (people, cars) leave the data term
    "trim_0.1": {"trim_fraction": 0.1},
    # wider label-width floors: no shading Gaussian can fit one capture's weather alone
    "shading_sigma_0.1": {"shading_min_sigma": 0.1},
    # more label noise: each capture also teaches its neighbourhood in label space
    "label_noise_0.6": {"label_noise": 0.6},
    # the priors keep their weight to the end
    "prior_decay_1": {"prior_decay": 1.0},
    # a longer schedule (the issue measured 9000 steps ahead of 3000 on another real set)
    "steps_6000": {"iterations": 6000},
    # the three changes that each helped SSIM and LPIPS a little on both sets' scored frames, together: twice
    # the Gaussians, the worst-fitted 5 % of pixels trimmed, wider shading label floors
    "gaussians_40k_trim_sigma": {"gaussians": 40000, "trim_fraction": 0.05, "shading_min_sigma": 0.08},
}


def build_project(name: str) -> tuple[Path, dict]:
    """The pipeline's project of set ``name`` under benchmarks/.cache (each step run once); step seconds."""
    src = DATA / name
    if not src.is_dir():
        sys.exit(f"{src}: not found (the shared real data lives in ../shared/data; see its README)")
    root = CACHE / f"real-{name}"
    lat, lon = PLACES[name]
    steps = [("ingest", ["ingest", "--quiet", str(src), str(root)], "catalog.parquet"),
             ("labels", ["labels", "--lat", str(lat), "--lon", str(lon), "--offline", str(root)], "labels.parquet"),
             ("register", ["register", str(root)], "registration.parquet"),
             ("stitch", ["stitch", "--quiet", "--margin", "0", "--format", "png", str(root)], "panoramas.parquet")]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    seconds = {}
    for step, args, made in steps:
        if (root / made).exists():
            continue
        t0 = time.perf_counter()
        run = subprocess.run([sys.executable, "-m", "ptl_core.cli", *args], env=env, capture_output=True, text=True)
        seconds[step] = round(time.perf_counter() - t0, 1)
        if run.returncode not in (0, 3):
            sys.exit(f"`ptl {step}` failed on {src} (exit {run.returncode}):\n{run.stdout}\n{run.stderr}")
        print(f"[{name}] ptl {step}: {seconds[step]} s", flush=True)
    return root, seconds


def duplicate_frames(data, min_psnr: float = 45.0) -> list[tuple[int, int, float]]:
    """(session, session, PSNR in dB) of every pair of frames that are the same picture (linear PSNR over
    ``min_psnr``: far above what two real moments reach, about 25 dB at best)."""
    flat = data.images.reshape(len(data), -1).astype(np.float64)
    out = []
    for i in range(len(data)):
        mse = ((flat[i + 1:] - flat[i]) ** 2).mean(1)
        for j in np.nonzero(10 * np.log10(1.0 / np.maximum(mse, 1e-12)) > min_psnr)[0]:
            out.append((int(data.sessions[i]), int(data.sessions[i + 1 + j]),
                        float(10 * np.log10(1.0 / max(mse[j], 1e-12)))))
    return out


def _line(name: str, label: str, s: dict) -> str:
    cols = " | ".join(f"{m} {s[m]['psnr']:.2f}/{s[m]['ssim']:.3f}/{s[m]['lpips']:.3f}"
                      for m in SCORED if m in s)
    return f"[{name}] {label}: PSNR/SSIM/LPIPS {cols}"


def _save(result: dict) -> None:
    """Merge ``result`` into the results file (earlier variants and sets stay) and write it."""
    latest = read_results(RESULTS)
    merged = {**latest, **{k: v for k, v in result.items() if k not in PLACES}}
    for name in PLACES:
        if name in result:
            old = latest.get(name, {})
            merged[name] = {**old, **{k: v for k, v in result[name].items() if k != "runs"},
                            "runs": {**old.get("runs", {}), **result[name]["runs"]}}
    write_results(RESULTS, merged)


def frames_of(name: str):
    """(project root, pipeline step seconds, training set, dropped twins) of set ``name``."""
    root, pipeline_seconds = build_project(name)
    data = load_project(root)
    twins = duplicate_frames(data)
    if twins:
        # Same picture under two time stamps (a webcam serving a stale frame): at least one of each pair
        # has labels that do not match its content, and a held-out twin would let any copy score ~57 dB.
        drop = sorted({s for a, b, _ in twins for s in (a, b)})
        print(f"[{name}] dropping sessions {drop}: near-identical pictures under different times {twins}")
        data = data.subset(np.nonzero(~np.isin(data.sessions, drop))[0])
    return root, pipeline_seconds, data, twins


def fitted(name: str, tr, held: list[int], change: dict) -> tuple[object, dict]:
    """(model, {fit_seconds, steps_per_second, selection, model_reused}) for set ``name`` trained on ``tr``
    with option ``change``; from ``MODEL_CACHE`` where a model of the same set, options and held-out sessions
    is there (its ``.json`` holds that key and what the training reported)."""
    key = {"set": name, "options": change, "held": held}
    digest = hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    path = MODEL_CACHE / f"{name}-{digest}.pt" if MODEL_CACHE else None
    side = path.with_suffix(".json") if path else None
    if path is not None and path.exists() and side.exists():
        meta = json.loads(side.read_text())
        if meta.get("key") == json.loads(json.dumps(key)):
            return load_model(path), {**meta["report"], "model_reused": True}
    t0 = time.perf_counter()
    model = train.fit(tr, train.TrainOptions().replace(**change))
    report = {"fit_seconds": round(time.perf_counter() - t0, 1),
              "steps_per_second": model.report.steps_per_second, "selection": model.report.selection}
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        save_model(model, path)
        atomic_write_text(side, json.dumps({"key": key, "report": report}, indent=1))
    return model, {**report, "model_reused": False}


def corrected(name: str, sessions: np.ndarray, tr, model, change: dict, report: dict
              ) -> tuple[object, dict | None]:
    """(the residual correction ``ptl splat train`` saves for ``model``, trained on ``tr`` with ``change`` as
    ``fitted`` reported; its relight-weight choice or None): ``select.fit_correction`` with these options, the
    model trained without the validation sessions from ``fitted`` (cached as any other). As in ``ptl splat
    train``, that model is trained with what a variant's ``validation_every`` chose, not choosing again."""
    from ptl_core.splat.select import fit_correction

    inner = {k: v for k, v in change.items() if k != "validation_every"}
    if report.get("selection"):
        inner.update(report["selection"]["candidates"][report["selection"]["chosen"]])

    def without(subset, opts, progress=False):  # the model trained without held-out and validation sessions
        left_out = sorted(set(sessions.tolist()) - set(subset.sessions.tolist()))
        return fitted(name, subset, left_out, inner)[0]

    return fit_correction(model, tr, train.TrainOptions().replace(**change), fit_model=without)


class Fold(NamedTuple):
    """One hold-out offset of ``fold_fits``: its split, the model fitted to it and that model's correction."""

    offset: int
    held: list[int]
    train: object
    test: object
    model: object
    report: dict
    correction: object
    choice: dict | None


def fold_fits(name: str, folds: int, change: dict):
    """For each hold-out offset of every ``folds``-th frame of set ``name``: the ``Fold`` with the model trained
    with ``change`` (``fitted``) and its residual correction as ``ptl splat train`` makes it (``corrected``)."""
    _, _, data, _ = frames_of(name)
    sessions = np.sort(data.sessions)
    for offset in range(folds):
        held = sessions[offset::folds].tolist()
        tr, te = data.split(held)
        model, report = fitted(name, tr, held, change)
        yield Fold(offset, held, tr, te, model, report, *corrected(name, sessions, tr, model, change, report))


def run_set(name: str, variants: dict[str, dict], result: dict) -> None:
    """Train every variant on set ``name`` and score it; the results file is rewritten after each."""
    root, pipeline_seconds, data, twins = frames_of(name)
    sessions = np.sort(data.sessions)
    held = sessions[HOLDOUT_OFFSET::HOLDOUT_EVERY].tolist()
    tr, te = data.split(held)
    # Daylight frames whose time stamp puts the sun well below the horizon: the stamps' sun labels are wrong
    # there (mexico's file names are not all UTC, and no one offset fixes them).
    dark = data.labels["sun_altitude"].to_numpy() < -6
    out = result[name] = {"project": str(root.relative_to(REPO)), "frames": len(data),
                          "frames_stamped_at_night": int(dark.sum()),
                          "size": list(data.images.shape[2:0:-1]), "shading_labels": list(data.shading_names),
                          "reflectance_labels": list(data.reflectance_names), "heldout_sessions": held,
                          "notes": data.skipped, "dropped_twins": [
                              {"sessions": [a, b], "psnr_db": round(p, 1)} for a, b, p in twins], "runs": {}}
    if pipeline_seconds:
        out["pipeline_seconds"] = pipeline_seconds
    for label, change in variants.items():
        model, report = fitted(name, tr, held, change)
        correction, choice = corrected(name, sessions, tr, model, change, report)
        scores = heldout_scores(model, tr, te, with_lpips=True, extended=True, gain=True, per_image=True,
                                residual=correction)
        out["runs"][label] = {"options_changed": change, **report, "load_average": os.getloadavg()[0],
                              "gaussians": model.reflectance.count + model.shading.count,
                              "relight_weight": correction.relight_weight, "relight_weight_choice": choice,
                              "heldout": scores}
        print(_line(name, label, scores) + f"  (fit {report['fit_seconds']:.0f} s"
              + (", model reused)" if report["model_reused"] else ")"), flush=True)
        _save(result)


def paired_difference(rows: list[dict], against: list[dict]) -> dict:
    """Per metric, the mean frame-by-frame difference of ``rows`` to ``against`` (the same frames' scores;
    better > 0, LPIPS's sign flipped), its standard error, and on how many frames ``rows`` is better."""
    out = {}
    for k in ("psnr", "ssim", "lpips"):
        d = np.array([r[k] - q[k] for r, q in zip(rows, against, strict=True)]) * (-1 if k == "lpips" else 1)
        out[k] = {"mean": float(d.mean()), "se": float(d.std(ddof=1) / np.sqrt(len(d))),
                  "frames_better": int((d > 0).sum())}
    return out


def run_folds(name: str, folds: int, result: dict, variant: str = "defaults") -> None:
    """Every one of the ``folds`` hold-out offsets (every ``folds``-th frame from offset 0, 1, ...) with the
    defaults (or ``variant``'s options, stored under ``folds_<variant>``): each frame is scored once, the model
    and the baselines over all of them. Three to five held-out frames per set move a method's mean by tenths
    of a dB; this says what holds over every frame."""
    per_method: dict[str, list[dict]] = {}
    per_fold = []
    for offset, held, tr, te, model, report, correction, choice in fold_fits(name, folds, VARIANTS[variant]):
        scores = heldout_scores(model, tr, te, with_lpips=True, extended=True, gain=True, per_image=True,
                                residual=correction)
        for method in SCORED:
            if method in scores:
                per_method.setdefault(method, []).extend(scores[method]["per_image"])
        per_fold.append({"offset": offset, "heldout_sessions": held, "fit_seconds": report["fit_seconds"],
                         "model_reused": report["model_reused"], "residual_k": scores.get("residual_k"),
                         "relight_weight": correction.relight_weight, "relight_weight_choice": choice,
                         **{m: {k: scores[m][k] for k in ("psnr", "ssim", "lpips")} for m in SCORED
                            if m in scores}})
        print(f"[{name}] fold {offset}: " + _line(name, variant, scores), flush=True)
    mean = {m: {k: float(np.mean([r[k] for r in rows])) for k in ("psnr", "ssim", "lpips")}
            for m, rows in per_method.items()}
    baselines = [m for m in mean if m not in ("splat", RESIDUAL_METHOD, "oracle")]
    best = {k: (min if k == "lpips" else max)(mean[m][k] for m in baselines) for k in ("psnr", "ssim", "lpips")}
    key = "folds" if variant == "defaults" else f"folds_{variant}"

    def ahead(method: str) -> dict:
        return {k: (mean[method][k] < best[k]) if k == "lpips" else (mean[method][k] > best[k]) for k in best}

    def paired(method: str) -> dict:
        """Per baseline, ``paired_difference`` of ``method`` against it: what a mean's lead is worth."""
        return {b: paired_difference(per_method[method], per_method[b]) for b in baselines}

    result[name] = {"runs": {}, key: {
        "folds": folds, "frames_scored": len(per_method["splat"]), "options": variant,
        "paired_vs_baselines": {m: paired(m) for m in ("splat", RESIDUAL_METHOD) if m in per_method},
        "changes": VARIANTS[variant], "mean": mean,
        "best_baseline": best, "per_fold": per_fold,
        "splat_ahead_of_every_baseline": ahead("splat"),
        "splat_ahead_of_oracle_psnr": mean["splat"]["psnr"] > mean["oracle"]["psnr"],
        "splat_residual_ahead_of_every_baseline": ahead(RESIDUAL_METHOD),
        "splat_residual_ahead_of_oracle_psnr": mean[RESIDUAL_METHOD]["psnr"] > mean["oracle"]["psnr"]}}
    print(f"[{name}] all {folds} folds, {len(per_method['splat'])} frames: " + " | ".join(
        f"{m} {v['psnr']:.2f}/{v['ssim']:.3f}/{v['lpips']:.3f}" for m, v in mean.items()), flush=True)
    _save(result)


def oracle_gap(name: str, folds: int, result: dict) -> None:
    """Why the oracle is out of reach of what the labels can say (no model: the frames alone).

    On the folds' splits, per held-out frame: every training frame's PSNR against it (after the gain, on the
    pixels both cover), the oracle's (the best one), the rank of the oracle's frame among the training frames
    by distance in the shading labels (1: the nearest, as nearest-in-sun picks) and in time, the best PSNR of
    the ``k`` frames nearest in the labels (what a method choosing among them could reach at best), and the
    rank correlation of label distance with PSNR (near 0: the labels do not tell which frame looks alike)."""
    from scipy.stats import spearmanr

    from ptl_core.splat.baselines import label_distance
    from ptl_core.splat.data import label_spec
    from ptl_core.splat.evaluate import score_image

    _, _, data, _ = frames_of(name)
    sessions = np.sort(data.sessions)
    ks = (1, 3, 5, 10)
    rows = []
    for offset in range(folds):
        tr, te = data.split(sessions[offset::folds].tolist())
        periodic = label_spec(tr.shading_names).periodic
        t_col = list(tr.shading_names).index("t")
        for i in range(len(te)):
            psnr = np.full(len(tr), -np.inf)
            for j in range(len(tr)):
                both = te.masks[i] & tr.masks[j]
                if both.sum() >= 16:
                    psnr[j] = score_image(tr.images[j], te.images[i], both, True, False)["psnr"]
            dist = label_distance(tr.shading_labels, te.shading_labels[i], periodic)
            by_label = np.argsort(dist, kind="stable")
            by_time = np.argsort(np.abs(tr.shading_labels[:, t_col] - te.shading_labels[i, t_col]), kind="stable")
            best = int(np.argmax(psnr))
            ok = np.isfinite(psnr)
            rows.append({"session": int(te.sessions[i]), "oracle_psnr": float(psnr[best]),
                         "oracle_rank_in_labels": int(np.nonzero(by_label == best)[0][0]) + 1,
                         "oracle_rank_in_time": int(np.nonzero(by_time == best)[0][0]) + 1,
                         "training_frames": len(tr),
                         **{f"best_of_{k}_nearest_psnr": float(psnr[by_label[:k]].max()) for k in ks},
                         "median_frame_psnr": float(np.median(psnr[ok])),
                         "spearman_label_distance_psnr": float(spearmanr(dist[ok], psnr[ok]).statistic)})
    summary = {"frames": len(rows),
               "oracle_rank_in_labels_median": float(np.median([r["oracle_rank_in_labels"] for r in rows])),
               "oracle_rank_in_time_median": float(np.median([r["oracle_rank_in_time"] for r in rows])),
               "training_frames_median": float(np.median([r["training_frames"] for r in rows])),
               "oracle_psnr": float(np.mean([r["oracle_psnr"] for r in rows])),
               **{f"best_of_{k}_nearest_psnr": float(np.mean([r[f"best_of_{k}_nearest_psnr"] for r in rows]))
                  for k in ks},
               "median_frame_psnr": float(np.mean([r["median_frame_psnr"] for r in rows])),
               "spearman_label_distance_psnr_mean": float(np.mean([r["spearman_label_distance_psnr"]
                                                                   for r in rows]))}
    result[name] = {"runs": {}, "oracle_gap": {"folds": folds, "summary": summary, "per_frame": rows}}
    print(f"[{name}] oracle gap over {len(rows)} frames: " + ", ".join(
        f"{k} {v:.2f}" for k, v in summary.items() if k != "frames"), flush=True)
    _save(result)


def _masked_blur(x: np.ndarray, mask: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur (sigma px) of ``x`` (H, W, 3) over the pixels of ``mask`` only (normalised by coverage)."""
    import cv2

    cover = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), sigma)[..., None]
    return cv2.GaussianBlur(np.where(mask[..., None], x, 0).astype(np.float32), (0, 0), sigma) / np.maximum(cover,
                                                                                                          1e-6)


def detail_check(name: str, folds: int, result: dict) -> None:
    """Where SSIM's gap to temporal low-pass comes from (the defaults' models of ``--folds``, so use
    ``--model-cache``): the frames' fine detail. Scored over every frame, beside the corrected render:
    low-pass blurred by 0.7 px (how much SSIM at this size rests on detail under 2 px), the corrected render
    with its detail finer than ``DETAIL_SIGMA`` px replaced by low-pass's (in log light: the averaged frames'
    detail, whose shadows are averaged too) and with its residual's fine detail taken from every training
    capture alike (the detail the model lacks whatever the light: a static detail layer). Analysis only:
    nothing here is a method of the product."""
    from ptl_core.splat import baselines
    from ptl_core.splat.evaluate import render_like, score_image
    from ptl_core.splat.residual import EPS, ResidualCorrection, apply_log_factor

    _, _, data, _ = frames_of(name)
    sessions = np.sort(data.sessions)
    rows: dict[str, list[dict]] = {}
    for offset in range(folds):
        held = sessions[offset::folds].tolist()
        tr, te = data.split(held)
        model, _ = fitted(name, tr, held, VARIANTS["defaults"])
        corr = ResidualCorrection.fit(model, tr)
        width, _ = baselines.tune_lowpass_width(tr)
        cover = corr.masks.any(0)
        every = np.full(len(tr), 1.0 / len(tr), np.float32)
        static = baselines._weighted_mean(corr.residuals, corr.masks, every)
        static_fine = static - _masked_blur(static, cover, DETAIL_SIGMA)
        for i in range(len(te)):
            render = render_like(model, te, i)["image"]
            factor = corr.log_factor(te.shading_labels[i])
            corrected = apply_log_factor(render, factor)
            low = baselines.temporal_lowpass(tr, float(te.reflectance_labels[i, 0]), width)
            log_c, log_l = np.log(np.maximum(corrected, 0) + EPS), np.log(np.maximum(low, 0) + EPS)
            with_low_detail = np.exp(_masked_blur(log_c, cover, DETAIL_SIGMA) + log_l
                                     - _masked_blur(log_l, cover, DETAIL_SIGMA)) - EPS
            preds = {"splat_residual": corrected, "lowpass_time": low,
                     "lowpass_time_blurred_0.7px": _masked_blur(low, cover, 0.7),
                     "splat_residual_lowpass_detail": with_low_detail,
                     "splat_residual_static_detail": apply_log_factor(
                         render, _masked_blur(factor, cover, DETAIL_SIGMA) + static_fine)}
            for method, pred in preds.items():
                rows.setdefault(method, []).append(score_image(pred.astype(np.float32), te.images[i], te.masks[i],
                                                               True, True))
        print(f"[{name}] detail check, fold {offset}", flush=True)
    mean = {m: {k: float(np.mean([r[k] for r in v])) for k in ("psnr", "ssim", "lpips")} for m, v in rows.items()}
    result[name] = {"runs": {}, "detail_check": {"folds": folds, "detail_sigma_px": DETAIL_SIGMA,
                                                 "frames": len(rows["splat_residual"]), "mean": mean}}
    print(f"[{name}] detail check: " + " | ".join(f"{m} {v['psnr']:.2f}/{v['ssim']:.3f}/{v['lpips']:.3f}"
                                                  for m, v in mean.items()), flush=True)
    _save(result)


def relight_check(name: str, folds: int, result: dict) -> None:
    """How much of the corrected render's lead is the model's light (the defaults' fold models, so use
    ``--model-cache``): over every frame, the residual correction at each of ``residual.RELIGHT_WEIGHTS``
    (``ResidualCorrection.relight_weight``: 1 trusts the model's light in full, 0 keeps of it only its exposure
    estimates), and at the weight that the defaults choose (``select.choose_relight_weight`` on every
    ``TrainOptions.relight_validation_every``-th training session; its model without them is cached as any
    other)."""
    from ptl_core.splat.evaluate import render_like, score_image
    from ptl_core.splat.residual import RELIGHT_WEIGHTS, ResidualCorrection, capture_renders

    rows: dict[str, list[dict]] = {}
    choices = []
    for offset, _, tr, te, model, _, chosen, record in fold_fits(name, folds, VARIANTS["defaults"]):
        renders = capture_renders(model, tr)
        corrections = {f"weight_{a:g}": ResidualCorrection.from_renders(renders, tr, relight_weight=a)
                       for a in RELIGHT_WEIGHTS}
        corrections["validation_choice"] = chosen
        for i in range(len(te)):
            render = render_like(model, te, i)["image"]
            for label, c in corrections.items():
                rows.setdefault(label, []).append(score_image(c.apply(render, te.shading_labels[i]), te.images[i],
                                                              te.masks[i], True, True))
        choices.append({"offset": offset, **(record or {"chosen": chosen.relight_weight})})
        print(f"[{name}] relight check, fold {offset}: chose {chosen.relight_weight:g}"
              + (f" on validation sessions {record['validation_sessions']} "
                 f"({' '.join(f'{a}:{v:.2f}' for a, v in record['psnr'].items())})" if record else ""), flush=True)
    metrics = ("psnr", "ssim", "lpips")
    mean = {m: {k: float(np.mean([r[k] for r in v])) for k in metrics} for m, v in rows.items()}

    result[name] = {"runs": {}, "relight_check": {
        "folds": folds, "frames": len(rows["weight_1"]),
        "validation_every": train.TrainOptions().relight_validation_every,
        "mean": mean, "weight_1_vs_weight_0": paired_difference(rows["weight_1"], rows["weight_0"]),
        "validation_choice_vs_weight_1": paired_difference(rows["validation_choice"], rows["weight_1"]),
        "choices": choices}}
    print(f"[{name}] relight check: " + " | ".join(f"{m} {v['psnr']:.2f}/{v['ssim']:.3f}/{v['lpips']:.3f}"
                                                   for m, v in mean.items()), flush=True)
    _save(result)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sets", default="chamonix,mexico")
    ap.add_argument("--variants", default="defaults", help=f"comma-separated, of {list(VARIANTS)}")
    ap.add_argument("--folds", type=int, default=0,
                    help="instead: every hold-out offset of every N-th frame with each variant (N = 8: each "
                         "frame held out once), the means over all frames")
    ap.add_argument("--oracle-gap", action="store_true",
                    help="instead: on the --folds splits (8 if not given), where the oracle's frame ranks in the "
                         "labels and what choosing among the label-nearest frames could reach (no model)")
    ap.add_argument("--detail-check", action="store_true",
                    help="instead: with the defaults' models of the --folds splits (8 if not given), how much "
                         "SSIM rests on fine detail and whose detail scores best (analysis; use --model-cache)")
    ap.add_argument("--relight-check", action="store_true",
                    help="instead: with the defaults' models of the --folds splits (8 if not given), the correction "
                         "by the captures' residuals trusting the model's light by each relight weight, and by "
                         "the weight validation sessions choose (use --model-cache)")
    ap.add_argument("--model-cache", type=Path, default=None, metavar="DIR",
                    help="keep fitted models in DIR and reuse one of the same set, options and held-out sessions")
    args = ap.parse_args()
    global MODEL_CACHE
    MODEL_CACHE = args.model_cache
    unknown = [v for v in args.variants.split(",") if v not in VARIANTS]
    if unknown:
        sys.exit(f"unknown variant(s) {unknown}; known: {list(VARIANTS)}")
    variants = {v: VARIANTS[v] for v in args.variants.split(",")}
    result = {"machine": machine_info(torch=torch.__version__), "cuda": CUDA_NOTE,
              "scoring": "PSNR/SSIM/LPIPS (stlpips alex, shift-tolerant) on sRGB, pixels both cover, after a "
                         "per-channel linear gain fitted to each prediction; oracle = best single training frame "
                         "by that PSNR, picked knowing the answer"}
    for name in args.sets.split(","):
        if name not in PLACES:
            sys.exit(f"unknown set {name!r}; known: {list(PLACES)}")
        if args.oracle_gap:
            oracle_gap(name, args.folds or HOLDOUT_EVERY, result)
        elif args.detail_check:
            detail_check(name, args.folds or HOLDOUT_EVERY, result)
        elif args.relight_check:
            relight_check(name, args.folds or HOLDOUT_EVERY, result)
        elif args.folds:
            for variant in variants:
                run_folds(name, args.folds, result, variant)
        else:
            run_set(name, variants, result)


if __name__ == "__main__":
    main()
