"""The ``ptl`` command line: one thin subcommand per pipeline step.

Each step lives in ``ptl_core.commands.<name>`` and exposes ``configure(parser)`` and ``run(args) -> int``;
this module only dispatches, so adding a step never touches another step's code.
Errors print as one line (``ptl STEP: error: ...``) unless ``--debug`` is given. ``faulthandler`` is on, so a
crash inside a native library (an abort or a segfault, which Python cannot catch) still prints the Python stack
of every thread, with the step and the file it was on (``ptl_core.crashinfo`` breadcrumbs).

``main`` configures only the step it runs (``ptl STEP ...``): building the others would import their modules
(pandas, OpenCV, SciPy) for nothing, and ``ptl --help`` / ``ptl --version`` import none of them.
"""

from __future__ import annotations

import argparse
import faulthandler
import importlib
import logging
import sys
from collections.abc import Iterable

from . import __version__
from .crashinfo import at

# name -> (module, one-line help); the order is the pipeline's order.
COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("ptl_core.commands.synth", "generate the synthetic pocket time-lapse (demo data with truth)"),
    "ingest": ("ptl_core.commands.ingest", "scan a photo folder into a project's catalog (EXIF, sessions)"),
    "labels": ("ptl_core.commands.labels", "compute sun angles, calendar labels and cloud cover"),
    "register": ("ptl_core.commands.register", "register every image into one plane (alignment graph)"),
    "calibrate": ("ptl_core.commands.calibrate", "estimate lens intrinsics from checkerboard photos"),
    "stitch": ("ptl_core.commands.stitch", "stitch one panorama per session in the common frame"),
    "timelapse": ("ptl_core.commands.timelapse", "write the time-lapse video/GIF of the panoramas"),
    "splat": ("ptl_core.commands.splat", "time splatting: train, render, relight, export"),
    "run": ("ptl_core.commands.run", "the whole pipeline on a photo folder (or the demo data)"),
    "app": ("ptl_core.commands.app", "serve the exploration app (the four widgets, linked) as a web page"),
    "notebooks": ("ptl_core.commands.notebooks", "copy the tutorial notebooks into a folder"),
}


def build_parser(available_only: bool = True, steps: Iterable[str] | None = None) -> argparse.ArgumentParser:
    """The ``ptl`` parser; ``steps`` limits which subcommands get their flags (default: every one).

    A step left out is still listed in ``ptl --help`` (from ``COMMANDS``) but its module is not imported.
    """
    parser = argparse.ArgumentParser(
        prog="ptl",
        description="pocket-timelapse: registered panoramic time-lapses from casual phone photos.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("--debug", action="store_true", help="show full tracebacks and debug logging")
    sub = parser.add_subparsers(dest="command", metavar="STEP")
    wanted = set(COMMANDS) if steps is None else set(steps)
    for name, (module_name, help_text) in COMMANDS.items():
        if name not in wanted:
            sub.add_parser(name, help=help_text)
            continue
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if available_only and exc.name == module_name:
                continue  # step not installed in this build
            raise
        p = sub.add_parser(name, help=help_text, description=(module.__doc__ or help_text).strip())
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
        module.configure(p)
        p.set_defaults(_run=module.run)
    return parser


def _enable_faulthandler() -> None:
    """Dump every thread's Python stack on SIGSEGV, SIGFPE, SIGABRT, SIGBUS and SIGILL (to stderr)."""
    if faulthandler.is_enabled():
        return
    try:
        faulthandler.enable(file=sys.stderr, all_threads=True)
    except (AttributeError, ValueError, OSError):  # stderr without a file descriptor (some notebook front ends)
        pass


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    _enable_faulthandler()
    debug = "--debug" in argv
    logging.basicConfig(level=logging.DEBUG if debug else logging.INFO, format="%(message)s")
    for noisy in ("matplotlib", "PIL", "urllib3", "numba"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    # the step is the first word naming one (flags before it are ptl's own: --debug, --help, --version)
    step = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(steps=[step] if step in COMMANDS else [])
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(at(args.command, args._run, args) or 0)
    except KeyboardInterrupt:
        print("ptl: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if debug:
            raise
        print(f"ptl {args.command}: error: {exc}", file=sys.stderr)
        return 1
    finally:
        # what the step printed reaches a pipe or a file now, not at exit: a native library crashing while the
        # interpreter shuts down (its thread pools torn down) must not take the summary with it
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
