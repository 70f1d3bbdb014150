"""Write the time-lapse of the panoramas: MP4 (H.264) or WebM video, or animated GIF/WebP, by --out's suffix.

Frames are one per session or evenly spaced in time (--even N), each a Gaussian-weighted blend of nearby
panoramas (--smooth: a number of sessions, or a duration like 3D or 12h; 0 = none). Select what goes in with
--where EXPR (a pandas expression over the sample table, as in the widgets: e.g. "cloud_cover < 30 and
12 <= time_of_day <= 17 and not tag_snow") and/or the convenience flags, which are combined with "and".
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ..project import Project
from ..timelapse import MIN_WIDTH, TimelapseOptions, build_where, make_timelapse
from ._checks import at_least, positive_float, positive_int


def _range(text: str) -> tuple[float, float]:
    try:
        a, b = text.split(":")
        return float(a), float(b)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected MIN:MAX like 10:16, got {text!r}") from None


def _smooth(text: str) -> float | str:
    try:
        return float(text)
    except ValueError:
        return text


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("project_dir", metavar="PROJECT_DIR", help="project folder (after `ptl stitch`)")
    p.add_argument("--out", type=Path, required=True, metavar="FILE",
                   help=".mp4, .webm, .gif or .webp (its folder is created when the folder above it exists)")
    p.add_argument("--fps", type=positive_float, default=TimelapseOptions.fps,
                   help="frames per second (default %(default)g)")
    p.add_argument("--width", type=at_least(MIN_WIDTH, "a frame width in pixels"), default=None,
                   help=f"frame width in pixels, at least {MIN_WIDTH} (default: the canvas width)")
    p.add_argument("--even", type=positive_int, default=None, metavar="N",
                   help="N frames evenly spaced in time instead of one per session")
    p.add_argument("--smooth", type=_smooth, default=TimelapseOptions.smooth, metavar="WIDTH",
                   help="Gaussian width: sessions (a number) or a duration (3D, 12h); default %(default)g")
    p.add_argument("--caption", nargs="?", const="%Y-%m-%d %H:%M", default=None, metavar="FORMAT",
                   help="draw the date/time (strftime FORMAT, default %%Y-%%m-%%d %%H:%%M)")
    p.add_argument("--utc", action="store_true", help="caption in UTC instead of local time")
    p.add_argument("--quality", type=int, default=TimelapseOptions.quality, help="0..10 (default %(default)s)")
    p.add_argument("--segment-frames", type=at_least(0, "a number of frames"),
                   default=TimelapseOptions.segment_frames, metavar="N",
                   help="videos: encode in parts of N frames kept in PROJECT/timelapse_parts/, so a re-run encodes "
                        "only the parts that changed (default %(default)s; 0: in one go, no parts kept)")
    g = p.add_argument_group("selection")
    g.add_argument("--where", default=None, metavar="EXPR", help="filter expression (ptl_core.filters)")
    g.add_argument("--sunny", action="store_true", help="sun up and cloud cover <= 25%%")
    g.add_argument("--max-cloud", type=float, default=None, metavar="PERCENT", help="cloud cover below this")
    g.add_argument("--sun-altitude", type=_range, default=None, metavar="MIN:MAX",
                   help="degrees (negative: --sun-altitude=-6:10)")
    g.add_argument("--hours", type=_range, default=None, metavar="START:END",
                   help="local time-of-day window, e.g. 11:14 or 22:2 (wraps)")
    g.add_argument("--days", type=_range, default=None, metavar="START:END",
                   help="day-of-year window, e.g. 150:250 or 330:60 (wraps)")
    g.add_argument("--tag", action="append", default=[], metavar="NAME", help="user tag required (repeatable)")
    g.add_argument("--not-tag", action="append", default=[], metavar="NAME", help="user tag excluded")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    where = build_where(args.where, sunny=args.sunny, max_cloud=args.max_cloud, sun_altitude=args.sun_altitude,
                        hours=args.hours, days=args.days, tags=args.tag, exclude_tags=args.not_tag)
    opts = TimelapseOptions(fps=args.fps, width=args.width, spacing="even" if args.even else "session",
                            n_frames=args.even, smooth=args.smooth, caption=args.caption,
                            local_time=not args.utc, quality=args.quality, segment_frames=args.segment_frames)
    report = make_timelapse(Project(args.project_dir), args.out, opts, where=where, progress=not args.quiet)
    if where:
        print(f"selection: {where}")
    print(report.summary())
    return 0
