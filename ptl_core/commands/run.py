"""Run the whole pipeline: ingest, labels, register, stitch, time-lapse video and a small time-splatting model.

`ptl run IMAGES_DIR PROJECT_DIR` works on your own photos; `ptl run --demo DIR` first generates the synthetic
pocket time-lapse into DIR/photos and runs on it into DIR/project. Every step is resumable: re-running after
adding photos only does the new work. At the end it prints where every result is, then (with --lab) opens
JupyterLab on the notebooks, or (with --app) serves the exploration app on the project (`ptl app`).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
from pathlib import Path

from ..catalog import IngestOptions
from ..distributed import add_arguments as add_cluster_arguments
from ..distributed import from_args as cluster_from_args
from ..labels import LabelOptions, WeatherOptions
from ..pipeline import Pipeline, SplatStep, run_demo
from ..registration import FeatureOptions, RegistrationOptions
from ..stitch import Stitcher
from ._checks import latitude, longitude, positive_int

NOTEBOOKS = Path(__file__).resolve().parents[2] / "notebooks"


def configure(p: argparse.ArgumentParser) -> None:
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
    p.add_argument("--no-splat", action="store_true", help="skip time splatting")
    p.add_argument("--splat-iterations", type=positive_int, default=SplatStep.iterations,
                   help="time splatting: training steps (default %(default)s)")
    p.add_argument("--lab", dest="lab", action="store_true", default=False,
                   help="open JupyterLab on the notebooks at the end")
    p.add_argument("--no-lab", dest="lab", action="store_false", help="stop after printing the results (default)")
    p.add_argument("--app", action="store_true",
                   help="serve the exploration app on the project at the end (`ptl app`, on 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="--app: port to serve on (default: ptl app's)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    add_cluster_arguments(p)


def run(args: argparse.Namespace) -> int:
    cluster = cluster_from_args(args)
    reg = RegistrationOptions(features=FeatureOptions(max_image_size=args.max_image_size), distributed=cluster)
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
        jupyter = shutil.which("jupyter")
        if not jupyter:
            raise RuntimeError("jupyter not found: pip install jupyterlab")
        env = dict(os.environ, PTL_PROJECT=str(report.project.root))
        print(f"opening JupyterLab on {NOTEBOOKS} (PTL_PROJECT={report.project.root})")
        cmd = [jupyter, "lab", str(NOTEBOOKS / "01_quickstart.ipynb")]
        if hasattr(os, "geteuid") and os.geteuid() == 0:
            cmd.append("--allow-root")  # containers and CI machines run as root
        return subprocess.call(cmd, env=env, cwd=str(NOTEBOOKS), stdin=sys.stdin)
    return 0
