"""Run the whole pipeline: ingest, labels, register, stitch, time-lapse video and a small time-splatting model.

`ptl run IMAGES_DIR PROJECT_DIR` works on your own photos; `ptl run --demo DIR` first generates the synthetic
pocket time-lapse into DIR/photos and runs on it into DIR/project. Every step is resumable: re-running after
adding photos only does the new work. At the end it prints where every result is, then (with --lab) opens
JupyterLab on the notebooks, or (with --app) serves the exploration app on the project (`ptl app`).
The time-splatting step needs PyTorch (pip install 'pocket-timelapse[splat]'; without it the step is skipped
with a note), --lab and --app need JupyterLab and Voila (pip install 'pocket-timelapse[lab]').
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

from ..distributed import add_arguments as add_cluster_arguments
from ..distributed import from_args as cluster_from_args
from ..extras import available, ensure, install_hint
from ._checks import latitude, longitude, positive_int


def configure(p: argparse.ArgumentParser) -> None:
    # the defaults' one source is the options dataclasses (importing them loads pandas/SciPy: `ptl run` only)
    from ..catalog import IngestOptions
    from ..pipeline import SplatStep
    from ..registration import EXTRACTORS, FeatureOptions
    from .register import add_pair_arguments, add_rerun_arguments

    p.add_argument("paths", nargs="*", metavar="PATH", help="IMAGES_DIR PROJECT_DIR, or DIR with --demo")
    p.add_argument("--demo", action="store_true", help="generate and use the synthetic demo data")
    p.add_argument("--sessions", type=int, default=None, help="demo: number of sessions (default: the preset's)")
    p.add_argument("--tz", default=None, help="time zone for photos without a UTC offset (ingest)")
    p.add_argument("--session-gap", type=float, default=IngestOptions.session_gap,
                   help="seconds that start a new session (default %(default)g)")
    p.add_argument("--lat", type=latitude, default=None, help="latitude for photos without GPS (-90..90)")
    p.add_argument("--lon", type=longitude, default=None, help="longitude for photos without GPS (-180..180)")
    p.add_argument("--weather-file", default=None, help="local meteostat-format hourly CSV")
    p.add_argument("--max-image-size", type=int, default=FeatureOptions.max_image_size,
                   help="registration: longest side for SIFT (default %(default)s)")
    p.add_argument("--extractor", choices=EXTRACTORS, default=FeatureOptions.extractor,
                   help="registration: whose SIFT, COLMAP's (default) or OpenCV's (about 3x faster "
                        "extraction; mixed accuracy on real photos)")
    add_pair_arguments(p)
    add_rerun_arguments(p)
    p.add_argument("--no-splat", action="store_true", help="skip time splatting")
    p.add_argument("--splat-iterations", type=positive_int, default=SplatStep.iterations,
                   help="time splatting: training steps (default %(default)s)")
    p.add_argument("--lab", dest="lab", action="store_true", default=False,
                   help="open JupyterLab on the notebooks at the end (from an installed wheel: on copies in a "
                        "notebooks/ folder beside the project)")
    p.add_argument("--no-lab", dest="lab", action="store_false", help="stop after printing the results (default)")
    p.add_argument("--app", action="store_true",
                   help="serve the exploration app on the project at the end (`ptl app`, on 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="--app: port to serve on (default: ptl app's)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    add_cluster_arguments(p)


def run(args: argparse.Namespace) -> int:
    from ..catalog import IngestOptions
    from ..labels import LabelOptions, WeatherOptions
    from ..pipeline import Pipeline, SplatStep, run_demo
    from ..registration import FeatureOptions, RegistrationOptions
    from ..stitch import Stitcher
    from .notebooks import QUICKSTART, notebooks_dir
    from .register import pair_options, rerun_options

    # what the end of the run needs is checked before minutes of work, not after
    if args.lab:
        ensure("jupyterlab", "--lab")
    if args.app:
        ensure("voila", "--app")
    notebooks = notebooks_dir() if args.lab else None
    if not args.no_splat and not available("torch"):
        print(f"note: time splatting is skipped: PyTorch is not installed ({install_hint('torch')}); "
              "--no-splat skips it without this note", file=sys.stderr)
        args.no_splat = True
    cluster = cluster_from_args(args)
    features = FeatureOptions(max_image_size=args.max_image_size, extractor=args.extractor)
    reg = RegistrationOptions(features=features, pairs=pair_options(args), distributed=cluster,
                              **rerun_options(args))
    pipe = Pipeline(
        stitcher=Stitcher(distributed=cluster),
        ingest=IngestOptions(session_gap=args.session_gap, tz=args.tz),
        labels=LabelOptions(lat=args.lat, lon=args.lon, weather=WeatherOptions(weather_file=args.weather_file)),
        registration=reg,
        splat=None if args.no_splat else SplatStep(iterations=args.splat_iterations),
    )
    if args.demo:
        if len(args.paths) > 1:
            raise ValueError("--demo takes one folder (default: demo)")
        demo_dir = Path(args.paths[0] if args.paths else "demo")
        report = run_demo(demo_dir, sessions=args.sessions, pipeline=pipe, progress=not args.quiet)
    else:
        if len(args.paths) != 2:
            raise ValueError("give IMAGES_DIR PROJECT_DIR (or --demo DIR)")
        report = pipe.run(args.paths[0], args.paths[1], progress=not args.quiet)
    print()
    print(report.summary())
    if report.failed:
        return 1
    if getattr(args, "app", False):
        from .app import DEFAULT_PORT, serve

        return serve(report.project.root, port=args.port or DEFAULT_PORT)
    if args.lab:
        if notebooks.parent.name == "ptl_core":
            # an installed package: open copies next to the demo (the notebooks save outputs, and
            # site-packages may be read-only), never the shipped originals
            from .notebooks import copy_notebooks

            copy_notebooks(report.project.root.parent / "notebooks")
            notebooks = report.project.root.parent / "notebooks"
        env = dict(os.environ, PTL_PROJECT=str(report.project.root))
        print(f"opening JupyterLab on {notebooks} (PTL_PROJECT={report.project.root})")
        # this Python's JupyterLab (checked above), not the first `jupyter` on PATH: its kernel then sees
        # this installation of pocket-timelapse
        cmd = [sys.executable, "-m", "jupyterlab", str(notebooks / QUICKSTART)]
        if hasattr(os, "geteuid") and os.geteuid() == 0:
            cmd.append("--allow-root")  # containers and CI machines run as root
        return subprocess.call(cmd, env=env, cwd=str(notebooks), stdin=sys.stdin)
    return 0
