"""Estimate lens intrinsics from checkerboard photos, or write user-given intrinsics, as a calibration JSON.

With photos: finds the inner corners of a checkerboard (--pattern COLSxROWS inner corners, e.g. 9x6) in each
photo with OpenCV, runs cv2.calibrateCamera (radial-tangential k1, k2, p1, p2, k3) and writes K, dist, image size
and the reprojection RMS. With --fx/--fy/--cx/--cy/--size (and optional --dist): writes those values instead.
`ptl stitch --calibration FILE` uses the file (PROJECT_DIR/calibration.json is picked up by default).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ..calibrate import CalibrationError, calibrate_checkerboard, calibration_from_values, save_calibration
from ..images import is_image_name
from ..project import check_output_path


def _pair(text: str) -> tuple[int, int]:
    try:
        a, b = text.lower().split("x")
        return int(a), int(b)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH like 9x6, got {text!r}") from None


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v.strip()]


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("photos", nargs="*", type=Path, metavar="PHOTO_OR_DIR",
                   help="checkerboard photos or folders of them")
    p.add_argument("--out", type=Path, required=True, metavar="FILE",
                   help="calibration JSON to write (e.g. PROJECT_DIR/calibration.json)")
    p.add_argument("--pattern", type=_pair, default=(9, 6), metavar="COLSxROWS",
                   help="inner corners of the board (default 9x6)")
    p.add_argument("--square", type=float, default=1.0, help="square size (any unit; default 1)")
    g = p.add_argument_group("user-given intrinsics (instead of photos)")
    g.add_argument("--fx", type=float)
    g.add_argument("--fy", type=float)
    g.add_argument("--cx", type=float)
    g.add_argument("--cy", type=float)
    g.add_argument("--size", type=_pair, metavar="WxH", help="image size these values are for")
    g.add_argument("--dist", type=_floats, default=[0.0] * 5, metavar="K1,K2,P1,P2,K3",
                   help="distortion coefficients (default none)")


def run(args: argparse.Namespace) -> int:
    # calibration.json is this command's own file in a project folder; every other project file is refused
    check_output_path(args.out, allowed=[args.out] if Path(args.out).name == "calibration.json" else [])
    given = [args.fx, args.fy, args.cx, args.cy, args.size]
    if any(v is not None for v in given):
        if any(v is None for v in given) or args.photos:
            raise CalibrationError("user-given intrinsics need all of --fx --fy --cx --cy --size, and no photos")
        cal = calibration_from_values(args.fx, args.fy, args.cx, args.cy, *args.size, dist=args.dist)
    else:
        files: list[Path] = []
        for p in args.photos:
            files += sorted(f for f in p.rglob("*") if is_image_name(f)) if p.is_dir() else [p]
        if not files:
            raise CalibrationError("no checkerboard photos given (or give --fx --fy --cx --cy --size)")
        cal = calibrate_checkerboard(files, args.pattern, args.square)
        for r in cal.rejected:
            print(f"skipped: {r}")
    save_calibration(cal, args.out)
    rms = "n/a" if cal.rms is None else f"{cal.rms:.3f} px"
    print(f"wrote {args.out}: fx={cal.K[0, 0]:.1f} fy={cal.K[1, 1]:.1f} cx={cal.K[0, 2]:.1f} cy={cal.K[1, 2]:.1f} "
          f"k1={cal.dist[0]:.4f} k2={cal.dist[1]:.4f} for {cal.image_size[0]}x{cal.image_size[1]}, "
          f"RMS {rms} from {cal.n_images} photo(s)")
    return 3 if cal.rejected else 0
