"""Time splatting: fit reflectance x shading Gaussians to the stitched panoramas, then render, relight,
sweep and export for the browser.

  ptl splat train PROJECT_DIR [--size 256 --gaussians 20000 --iterations 3000 --device cpu --holdout 3,17,42]
  ptl splat render PROJECT_DIR --like SESSION --out FILE.png [--part image|reflectance|shading]
  ptl splat relight PROJECT_DIR --reflectance-like S1 --shading-like S2 --out FILE.png
  ptl splat sweep PROJECT_DIR (--day YYYY-MM-DD | --year YYYY --hour H) --out FILE.mp4
  ptl splat export PROJECT_DIR [--out DIR]

Files in PROJECT/splat/: checkpoint.pt while training (a killed run resumes from it), model.pt,
report.json (training report, held-out sessions and their scores), export/ (splat.json + splat.bin).
Held-out sessions are never shown to training. Every action needs PyTorch: pip install 'pocket-timelapse[splat]'.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ._checks import positive_int

if TYPE_CHECKING:
    import pandas as pd

log = logging.getLogger(__name__)


def _sessions(text: str) -> list[int]:
    try:
        return [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--holdout wants session numbers like 3,17,42, not {text!r}") from None


def _names(text: str) -> tuple[str, ...]:
    from ptl_core.splat.data import SplatDataError, check_reflectance_labels

    try:
        return check_reflectance_labels([s.strip() for s in text.split(",") if s.strip()])
    except SplatDataError as exc:
        raise argparse.ArgumentTypeError(f"--reflectance-labels wants t first, then known labels, not {text!r}: "
                                         f"{exc}") from None


def configure(parser: argparse.ArgumentParser) -> None:
    # defaults from the options dataclasses (ptl_core.splat.options imports no torch)
    from ptl_core.splat.options import ModelOptions, OptimOptions, PriorOptions, TrainOptions

    sub = parser.add_subparsers(dest="splat_command", metavar="ACTION", required=True)
    t = sub.add_parser("train", help="fit a model to the project's panoramas")
    t.add_argument("project", type=Path, metavar="PROJECT_DIR")
    t.add_argument("--size", type=positive_int, default=TrainOptions.long_side,
                   help="training resolution, longer side in px (%(default)s)")
    t.add_argument("--gaussians", type=positive_int, default=TrainOptions.gaussians,
                   help="initial Gaussians, both sets together (%(default)s)")
    t.add_argument("--iterations", type=positive_int, default=TrainOptions.iterations,
                   help="training steps, at least 1 (%(default)s)")
    t.add_argument("--device", default=TrainOptions.device, help="cpu or cuda (%(default)s)")
    t.add_argument("--holdout", type=_sessions, default=[], help="sessions never shown to training, e.g. 3,17,42")
    t.add_argument("--diagonal", action="store_true", help="diagonal label covariance (the paper's code)")
    t.add_argument("--moving-mean", action="store_true", help="image-space means shift with the labels")
    t.add_argument("--lr-scale", type=float, default=OptimOptions.lr_scale,
                   help="multiply every learning rate (%(default)s)")
    t.add_argument("--reflectance-labels", type=_names, default=ModelOptions.reflectance_labels,
                   metavar="t[,cloud_cover]",
                   help="labels reflectance is a Gaussian over (t); t,cloud_cover lets the sky's clouds go to "
                        "reflectance")
    t.add_argument("--shading-channels", type=int, choices=(1, 3), default=ModelOptions.shading_channels,
                   help="1: grey shading (the paper); 3: RGB shading, the light's colour")
    # None: the option's default, which --help shows
    t.add_argument("--ssim-weight", type=float, default=None,
                   help=f"SSIM's share of the image loss ({OptimOptions.ssim_weight})")
    t.add_argument("--shading-chroma", type=float, default=None,
                   help=f"weight of the prior that keeps RGB shading grey ({PriorOptions.shading_chroma})")
    t.add_argument("--prior-days", type=float, default=None, metavar="DAYS",
                   help="half-width in days of the captures the shadow-free reflectance estimate looks at "
                        "(default: 0.15 of the time span)")
    t.add_argument("--prior-lowpass", type=float, default=None, metavar="SIGMA",
                   help="take that estimate's large scales from Weiss's median of log-gradients, below this "
                        "Gaussian sigma as a fraction of the long side (0: off)")
    t.add_argument("--prior-decay", type=float, default=None, metavar="FRACTION",
                   help="the reflectance priors fall to this fraction of their weight by the last step "
                        f"({PriorOptions.prior_decay})")
    t.add_argument("--no-latent-cloud", action="store_true",
                   help="without a cloud-cover record, condition shading on the sun and time alone instead of "
                        "learning a cloud cover per capture (averaged over at render time)")
    t.add_argument("--validation-every", type=int, default=TrainOptions.validation_every, metavar="N",
                   help="without a cloud-cover record, hold back every N-th session to choose how far to trust "
                        "the learned weather (ptl_core.splat.select; about 3x the training time); 0: no choice "
                        f"({TrainOptions.validation_every}; see the README on real light before using it)")
    t.add_argument("--relight-validation-every", type=int, default=TrainOptions.relight_validation_every,
                   metavar="N", help="hold back every N-th session to choose how far the correction by the "
                                     "training sessions' residuals trusts the model's light (one more training); "
                                     "0: in full, without the second training (default "
                                     f"{TrainOptions.relight_validation_every})")
    t.add_argument("--restart", action="store_true", help="ignore an existing checkpoint and start over")
    t.add_argument("--seed", type=int, default=TrainOptions.seed)
    t.add_argument("--threads", type=int, default=TrainOptions.threads,
                   help="CPU threads (1: robust when cores are shared; 2 is faster on an idle machine)")

    r = sub.add_parser("render", help="render the canvas at one session's labels (mean exposure)")
    r.add_argument("project", type=Path, metavar="PROJECT_DIR")
    r.add_argument("--like", type=int, required=True, metavar="SESSION", help="use this session's labels")
    r.add_argument("--out", type=Path, required=True, metavar="FILE.png")
    r.add_argument("--part", choices=("image", "reflectance", "shading"), default="image")
    r.add_argument("--size", type=int, default=None, help="longer side in px (the canvas size)")
    r.add_argument("--residuals", action="store_true",
                   help="correct the image by the training sessions' residuals nearest in the labels (regression "
                        "kriging, ptl_core.splat.residual): renders at the training size")

    rl = sub.add_parser("relight", help="reflectance of one session x shading of another")
    rl.add_argument("project", type=Path, metavar="PROJECT_DIR")
    rl.add_argument("--reflectance-like", type=int, required=True, metavar="SESSION")
    rl.add_argument("--shading-like", type=int, required=True, metavar="SESSION")
    rl.add_argument("--out", type=Path, required=True, metavar="FILE.png")
    rl.add_argument("--size", type=int, default=None)

    sw = sub.add_parser("sweep", help="a day sunrise-to-sunset or a year at a fixed hour, as video")
    sw.add_argument("project", type=Path, metavar="PROJECT_DIR")
    group = sw.add_mutually_exclusive_group(required=True)
    group.add_argument("--day", help="local date YYYY-MM-DD")
    group.add_argument("--year", type=int, help="year, with --hour")
    sw.add_argument("--hour", type=float, default=12.0, help="local hour for --year (12)")
    sw.add_argument("--cloud", type=float, default=0.0, help="cloud cover percent (0)")
    sw.add_argument("--frames", type=int, default=48)
    sw.add_argument("--out", type=Path, required=True, metavar="FILE.mp4|gif")
    sw.add_argument("--size", type=int, default=None)

    e = sub.add_parser("export", help="write the browser export (splat.json + splat.bin)")
    e.add_argument("project", type=Path, metavar="PROJECT_DIR")
    e.add_argument("--out", type=Path, default=None, help="folder (PROJECT/splat/export)")


def project_id(project) -> str:
    """A stable id of a project folder (``Project.identity``)."""
    return project.identity()


def _model(project):
    from ptl_core.splat.model import load_model

    return load_model(project.splat_dir / "model.pt", project_id=project_id(project))


def _session_row(project, session: int) -> pd.DataFrame:
    from ptl_core.splat.data import session_labels

    labels = session_labels(project.read("labels"))
    row = labels[labels["session"] == session]
    if row.empty:
        raise ValueError(f"{project.path('labels')}: no session {session} "
                         f"(sessions {int(labels['session'].min())}..{int(labels['session'].max())})")
    return row


def _normalised(model, row: pd.DataFrame, which: str) -> np.ndarray:
    from ptl_core.splat.data import normalise_labels

    spec = model.reflectance.spec if which == "reflectance" else model.shading.spec
    if which == "shading":
        from ptl_core.splat.evaluate import with_unknown_latents

        row = with_unknown_latents(model, row)  # NaN there: the render averages over the learned values
    vals = normalise_labels(row, spec.names)[0]
    latent = set(model.config.latent_labels) if which == "shading" else set()
    bad = [n for n, v in zip(spec.names, vals, strict=True) if not np.isfinite(v) and n not in latent]
    if bad:
        raise ValueError(f"session {int(row['session'].iloc[0])}: labels {bad} are missing")
    return vals


def _render_with_residuals(project, model, session: int) -> np.ndarray:
    """The model's image at ``session``'s labels (weather unknown) corrected by the residuals of the sessions
    it was trained on (``residual.ResidualCorrection``), at the training size; linear (H, W, 3)."""
    import json

    import torch

    from ptl_core.splat.data import load_project, normalise_labels
    from ptl_core.splat.residual import ResidualCorrection, load_residuals

    try:
        correction = load_residuals(project)  # written by `ptl splat train` with this model
    except ValueError as exc:
        log.warning("%s; fitting them again for this render", exc)
        correction = None
    row = _session_row(project, session)
    if correction is None:  # a model trained before residuals.npz existed: fit them now (one render a session)
        report_path = project.splat_dir / "report.json"
        if not report_path.exists():
            raise ValueError(f"{report_path}: not found; --residuals needs the training report "
                             "(`ptl splat train`)")
        report = json.loads(report_path.read_text())
        data = load_project(project, long_side=int(report["options"]["long_side"]))
        train = data.subset(np.nonzero(np.isin(data.sessions, report["training_sessions"]))[0])
        if len(train) < 2:
            raise ValueError(f"{report_path}: fewer than 2 of its training sessions are stitched now")
        correction = ResidualCorrection.fit(model, train, relight_weight=float(report.get("relight_weight", 1.0)))
    query = normalise_labels(row, correction.names)[0]
    if not np.isfinite(query).all():
        raise ValueError(f"session {session}: labels {list(correction.names)} are not all known")
    with torch.no_grad():
        out = model.render(_normalised(model, row, "reflectance"), _normalised(model, row, "shading"),
                           long_side=max(correction.residuals.shape[1:3]))
    return correction.apply(out["image"].permute(1, 2, 0).numpy(), query)


def _write_png(path: Path, linear: np.ndarray) -> None:
    import cv2

    from ptl_core.images import linear_to_srgb
    from ptl_core.project import atomic_write_with

    srgb = (linear_to_srgb(linear) * 255 + 0.5).astype(np.uint8)
    if srgb.ndim == 3 and srgb.shape[2] == 3:
        srgb = srgb[..., ::-1]
    elif srgb.ndim == 3:
        srgb = srgb[..., 0]

    def writer(tmp: Path) -> None:
        if not cv2.imwrite(str(tmp), srgb):
            raise OSError(f"{path}: cannot write PNG")

    atomic_write_with(path, writer, suffix=".png")


def train_options(args):
    """The ``TrainOptions`` of ``ptl splat train``'s flags (a flag left out keeps the option's default)."""
    from ptl_core.splat.options import ModelOptions, OptimOptions, PriorOptions, TrainOptions

    def given(**values):
        return {name: value for name, value in values.items() if value is not None}

    return TrainOptions(
        gaussians=args.gaussians, iterations=args.iterations, long_side=args.size, device=args.device,
        seed=args.seed, threads=args.threads, validation_every=args.validation_every,
        relight_validation_every=args.relight_validation_every,
        model=ModelOptions(full_covariance=not args.diagonal, moving_mean=args.moving_mean,
                           reflectance_labels=args.reflectance_labels, shading_channels=args.shading_channels,
                           latent_cloud_cover=not args.no_latent_cloud),
        optim=OptimOptions(lr_scale=args.lr_scale, **given(ssim_weight=args.ssim_weight)),
        priors=PriorOptions(**given(shading_chroma=args.shading_chroma, reflectance_prior_days=args.prior_days,
                                    reflectance_prior_lowpass=args.prior_lowpass, prior_decay=args.prior_decay)))


def _train(args) -> int:
    from ptl_core.project import Project
    from ptl_core.splat import evaluate
    from ptl_core.splat.step import train_project

    project = Project(args.project)
    result = train_project(project, train_options(args), holdout=args.holdout, restart=args.restart,
                           progress=True, project_id=project_id(project))
    for note in result.skipped:
        print(f"skipped: {note}")
    print(result.summary())
    scores = result.heldout_scores
    if scores is not None:
        for name in (*evaluate.METHODS, evaluate.RESIDUAL_METHOD):
            if name in scores:
                print(f"held-out {name:15s} PSNR {scores[name]['psnr']:.2f} dB  SSIM {scores[name]['ssim']:.3f}")
    residuals = project.splat_dir / "residuals.npz"
    print(f"wrote {result.model_path}, {result.export_dir}, {result.report_path}"
          + (f", {residuals}" if residuals.exists() else ""))
    return 0


def run(args) -> int:
    from ptl_core.extras import require
    from ptl_core.project import Project, check_output_path

    project = Project(args.project)
    project.check_folder()  # a wrong folder or output path is said first, as by every step
    if args.splat_command == "export":
        folder = check_output_path(args.out or project.splat_dir / "export", folder=True,
                                   allowed=[project.splat_dir / "export"])
    elif args.splat_command != "train":
        check_output_path(args.out)
    # every action reads or trains a SplatModel (the export's readers need none, but writing one does)
    torch = require("torch", f"ptl splat {args.splat_command}")
    if args.splat_command == "train":
        return _train(args)
    if args.splat_command == "export":
        from ptl_core.splat import export

        model = _model(project)
        with project.lock("splat export", scope="splat"):
            out = export.write_export(model, folder)
        print(f"wrote {out} and {out.with_name('splat.bin')}")
        return 0
    model = _model(project)
    if args.splat_command == "render" and args.residuals:
        if args.part != "image" or args.size is not None:
            raise ValueError("--residuals corrects the image at the training size: drop --part and --size")
        _write_png(args.out, _render_with_residuals(project, model, args.like))
        print(f"wrote {args.out} (image like session {args.like}, corrected by the training sessions' residuals)")
        return 0
    if args.splat_command == "render":
        row = _session_row(project, args.like)
        with torch.no_grad():
            out = model.render(_normalised(model, row, "reflectance"), _normalised(model, row, "shading"),
                               long_side=args.size)
        _write_png(args.out, out[args.part].permute(1, 2, 0).numpy())
        print(f"wrote {args.out} ({args.part} like session {args.like})")
        return 0
    if args.splat_command == "relight":
        from ptl_core.splat.relighting import relight

        img = relight(model, _normalised(model, _session_row(project, args.reflectance_like), "reflectance"),
                      _normalised(model, _session_row(project, args.shading_like), "shading"), args.size)
        _write_png(args.out, img)
        print(f"wrote {args.out}")
        return 0
    if args.splat_command == "sweep":
        from ptl_core.splat.relighting import day_labels, render_sweep, write_video, year_labels

        cat = project.read("catalog")
        labels = project.read("labels")
        lat, lon = float(labels["lat"].median()), float(labels["lon"].median())
        if not np.isfinite([lat, lon]).all():
            raise ValueError(f"{project.path('labels')}: no position (no GPS); a sun sweep needs lat/lon")
        t_range = (cat["time"].min(), cat["time"].max())
        offset = float(cat["utc_offset"].median()) if cat["utc_offset"].notna().any() else 0.0
        if args.day:
            raw = day_labels(args.day, lat, lon, t_range, offset, args.cloud, args.frames)
        else:
            raw = year_labels(args.year, args.hour, lat, lon, t_range, offset, args.cloud, args.frames)
        frames = render_sweep(model, raw, args.size)
        write_video(frames, args.out)
        print(f"wrote {args.out} ({len(frames)} frames)")
        return 0
    raise ValueError(f"unknown splat action {args.splat_command}")
