"""Stitch one panorama per session, all on the same canvas in the reference image's plane.

Reads registration.parquet (and catalog.parquet for times and sizes), blends each session's images in linear
light with radial weights and per-image exposure/white-balance gains, and writes PROJECT_DIR/panoramas/
(session_NNNNNN.jpg or .png plus session_NNNNNN_alpha.png) listed in PROJECT_DIR/panoramas.parquet.
Sessions already stitched with the same settings are skipped; sessions that did not register are listed.
Undistortion uses --calibration FILE (from `ptl calibrate`), else PROJECT_DIR/calibration.json when present,
else none. Exit status 0 when every session was stitched, 3 when some failed or did not register.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ..distributed import add_arguments as add_cluster_arguments
from ..distributed import from_args as cluster_from_args
from ..project import Project
from ..stitch import BlendOptions, CanvasOptions, OutputOptions, Stitcher, Undistorter


def _sessions(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        if "-" in part.strip()[1:]:
            a, b = part.split("-", 1)
            out += list(range(int(a), int(b) + 1))
        elif part.strip():
            out.append(int(part))
    return out


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("project_dir", metavar="PROJECT_DIR", help="project folder (after `ptl register`)")
    g = p.add_argument_group("canvas")
    g.add_argument("--extent", choices=["reference", "sessions"], default=CanvasOptions.extent,
                   help="reference: the reference view plus a margin (default); sessions: what most sessions "
                        "cover")
    g.add_argument("--margin", type=float, default=CanvasOptions.margin,
                   help="padding on every side as a fraction of the reference size (default %(default)g)")
    g.add_argument("--min-session-fraction", type=float, default=CanvasOptions.min_session_fraction,
                   help="with --extent sessions: fraction of sessions that must cover a pixel (default %(default)g)")
    g.add_argument("--scale", type=float, default=CanvasOptions.scale,
                   help="canvas pixels per reference pixel (default %(default)g)")
    g.add_argument("--max-size", type=int, default=CanvasOptions.max_size,
                   help="longest canvas side in pixels (default %(default)s)")
    g = p.add_argument_group("blending")
    g.add_argument("--no-gains", action="store_true", help="no exposure/white-balance gains (plain averaging)")
    g.add_argument("--no-primary-over", action="store_true",
                   help="do not splat the primary over the blend")
    g.add_argument("--alpha-power", type=float, default=BlendOptions.alpha_power,
                   help="radial weight falloff (default %(default)g)")
    g = p.add_argument_group("input and output")
    g.add_argument("--calibration", type=Path, default=None, metavar="FILE",
                   help="intrinsics JSON from `ptl calibrate` (default PROJECT_DIR/calibration.json if present)")
    g.add_argument("--max-image-size", type=int, default=Stitcher.max_image_size, metavar="PIXELS",
                   help="downscale photos so the longer side is at most this before warping")
    g.add_argument("--format", choices=["jpg", "png"], default=OutputOptions.format,
                   help="panorama format (default %(default)s)")
    g.add_argument("--jpeg-quality", type=int, default=OutputOptions.jpeg_quality)
    g.add_argument("--sessions", type=_sessions, default=None, metavar="LIST",
                   help="only these sessions, e.g. 0,3,10-20")
    g.add_argument("--force", action="store_true", help="re-stitch sessions that are up to date")
    g.add_argument("--threads", type=int, default=None, metavar="N",
                   help="sessions stitched at once in this process (default: one per CPU core, at most 4)")
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    add_cluster_arguments(p)


def run(args: argparse.Namespace) -> int:
    project = Project(args.project_dir)
    project.meta()  # clear error when this is not a project folder
    cal_path = args.calibration
    if cal_path is None and (project.root / "calibration.json").exists():
        cal_path = project.root / "calibration.json"
    stitcher = Stitcher(
        canvas=CanvasOptions(extent=args.extent, margin=args.margin, min_session_fraction=args.min_session_fraction,
                             scale=args.scale, max_size=args.max_size),
        blend=BlendOptions(alpha_power=args.alpha_power, gains=not args.no_gains,
                           primary_over=not args.no_primary_over),
        undistorter=Undistorter.from_file(cal_path),
        output=OutputOptions(format=args.format, jpeg_quality=args.jpeg_quality),
        max_image_size=args.max_image_size,
        threads=args.threads,
        distributed=cluster_from_args(args),
    )
    report = stitcher.run(project, sessions=args.sessions, force=args.force, progress=not args.quiet)
    print(report.summary())
    return 3 if (report.failed or report.unregistered) else 0
