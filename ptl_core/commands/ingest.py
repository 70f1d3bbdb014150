"""Scan a folder of photos (JPEG, PNG, HEIC) into a project's catalog.

Reads EXIF capture time with its UTC offset (else a time stamp in the file name, else the file's modification
time, flagged), GPS, orientation, camera and focal length; splits sessions at time gaps; marks each session's
first image as its primary (or takes primary/secondary from `primary/` and `secondary/` folders). Re-running on
the same folder adds only new photos and keeps every image id. Nothing is written inside IMAGES_DIR.
Exit status 0 when every file was ingested, 3 when some were skipped (each named with its reason).
"""

from __future__ import annotations

import argparse

from ..catalog import IngestOptions, ingest


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("images_dir", metavar="IMAGES_DIR", help="folder of photos (searched recursively)")
    p.add_argument("project_dir", metavar="PROJECT_DIR", help="project folder to create or update")
    p.add_argument("--session-gap", type=float, default=IngestOptions.session_gap, metavar="SECONDS",
                   help="a gap longer than this starts a new session (default %(default)g)")
    p.add_argument("--tz", default=None, metavar="ZONE",
                   help="IANA time zone (e.g. Europe/Paris) for photos whose EXIF has no UTC offset")
    p.add_argument("--no-mtime", action="store_true",
                   help="skip photos without EXIF or file-name time instead of using the modification time")
    p.add_argument("--workers", type=int, default=IngestOptions.workers, help="reader threads (default %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    opts = IngestOptions(session_gap=args.session_gap, tz=args.tz, allow_mtime=not args.no_mtime,
                         workers=args.workers)
    report = ingest(args.images_dir, args.project_dir, opts, progress=not args.quiet)
    print(report.summary(max_warnings=None))
    return 3 if report.skipped else 0
