"""Generate the synthetic pocket time-lapse: phone photos of one street over months, with exact truth.

Writes OUT_DIR/images/*.jpg (EXIF time with UTC offset, GPS, camera), OUT_DIR/truth.parquet (each photo's
homography to the canvas, session, exposure, white balance, sun, clouds, night, snow), OUT_DIR/scene.json
(canvas, H_ref, K, lens, location) and OUT_DIR/weather_hourly.csv.gz (meteostat hourly format, for
`ptl labels --weather-file`). Presets: demo (60 sessions over a year), hard (night, snow, construction, big
exposure swings), mini (a 70-photo single-day burst), scale (demo at 1024x768 over five years, for
`--sessions` in the thousands). A finished folder with the same options is reused.
"""

from __future__ import annotations

import argparse
import re
import time

from ..synthetic import PRESETS, generate, load_truth
from ._checks import at_least


def _size(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m:
        raise argparse.ArgumentTypeError(f"size must look like 640x480, not {text!r}")
    return int(m.group(1)), int(m.group(2))


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("out_dir", metavar="OUT_DIR", help="folder to write (created; must be empty or a synth folder)")
    p.add_argument("--preset", choices=sorted(PRESETS), default="demo", help="set of options (default demo)")
    p.add_argument("--sessions", type=int, default=None, metavar="N", help="number of sessions")
    p.add_argument("--size", type=_size, default=None, metavar="WxH", help="photo size, e.g. 640x480")
    p.add_argument("--seed", type=int, default=None, metavar="S", help="random seed (default 0)")
    p.add_argument("--k1", type=float, default=None, help="radial lens distortion (default 0)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace a data set made with other options (only its own files are removed)")
    p.add_argument("--workers", type=at_least(1, "a number of processes"), default=1, metavar="N",
                   help="processes that render and write the sessions (default 1; the files are the same)")
    p.add_argument("--quiet", action="store_true", help="print only the summary")


def run(args: argparse.Namespace) -> int:
    overrides = {}
    if args.sessions is not None:
        overrides["n_sessions"] = args.sessions
    if args.size is not None:
        overrides["width"], overrides["height"] = args.size
    if args.seed is not None:
        overrides["seed"] = args.seed
    if args.k1 is not None:
        overrides["k1"] = args.k1
    t0 = time.perf_counter()
    out = generate(args.out_dir, args.preset, overwrite=args.overwrite,
                   progress=None if args.quiet else print, workers=args.workers, **overrides)
    truth = load_truth(out)
    took = time.perf_counter() - t0
    print(f"{out}: {len(truth)} photos in {truth['session'].nunique()} sessions "
          f"({int(truth['night'].sum())} at night, {int(truth['snow'].sum())} with snow), "
          f"truth.parquet, scene.json, weather_hourly.csv.gz; {took:.1f} s")
    return 0
