"""Register every image of a project into one reference image's pixel frame.

SIFT features (pycolmap, into PROJECT/colmap.db), session-aware pair selection, matching with geometric
verification, the alignment graph (homography edges scored by inliers), a shortest-path tree from the most
central image and a joint least-squares refinement of all homographies. Writes PROJECT/registration.parquet
(or --out) and PROJECT/graph/. Re-running after adding photos extracts and matches only what is new.
"""

from __future__ import annotations

import argparse
import logging

from ..distributed import add_arguments as add_cluster_arguments
from ..distributed import from_args as cluster_from_args
from ..project import Project, check_output_path
from ..registration import (
    EXTRACTORS,
    REFINE_MODELS,
    STRATEGIES,
    FeatureOptions,
    GraphOptions,
    MatchOptions,
    PairOptions,
    RefineOptions,
    RegistrationOptions,
    register,
)
from ._checks import non_negative_float

log = logging.getLogger(__name__)


def configure(parser: argparse.ArgumentParser) -> None:
    # defaults (and the numbers in the help) come from the options dataclasses, so they are written once
    parser.add_argument("project", metavar="PROJECT_DIR", help="project folder (made by `ptl ingest`)")
    parser.add_argument("--strategy", choices=STRATEGIES, default=RegistrationOptions.strategy,
                        help="graph (default) or the paper's baselines all-to-one / sequential")
    parser.add_argument("--max-image-size", type=int, default=FeatureOptions.max_image_size,
                        help="longer side for SIFT (default %(default)s)")
    parser.add_argument("--max-features", type=int, default=FeatureOptions.max_features,
                        help="SIFT features per image (default %(default)s)")
    parser.add_argument("--extractor", choices=EXTRACTORS, default=FeatureOptions.extractor,
                        help="whose SIFT: COLMAP's (default) or OpenCV's (extraction about 3x faster, "
                             "matching about 0.7x the time; mixed accuracy on real photos); a database keeps the "
                             "one it was started with")
    parser.add_argument("--exhaustive", action="store_true", help="match all pairs (small sets only)")
    parser.add_argument("--epipolar-check", action="store_true",
                        help="verify pairs with COLMAP's full classification (E, F and H; slower): pairs with "
                             "parallax are then left out of the graph instead of joined by their homography")
    parser.add_argument("--reference", metavar="IMAGE", default=GraphOptions.reference,
                        help="reference image (catalog `image` or image_id); default: most central")
    parser.add_argument("--no-refine", action="store_true", help="skip the joint refinement")
    add_rerun_arguments(parser)
    parser.add_argument("--refine-model", choices=REFINE_MODELS, default=RefineOptions.model,
                        help="joint refinement as rotations of one camera, free homographies, or auto (default): "
                             "rotations unless they do not fit, then the better of the two")
    parser.add_argument("--out", metavar="FILE", default=None,
                        help="output table (.parquet or .csv; default PROJECT/registration.parquet)")
    add_pair_arguments(parser)
    parser.add_argument("--primary-by-centrality", action="store_true",
                        help="pick each session's primary as its most central image (unlabelled folders)")
    add_cluster_arguments(parser)


def add_pair_arguments(parser: argparse.ArgumentParser) -> None:
    """The pair selection's windows (`ptl register` and `ptl run` share them)."""
    parser.add_argument("--session-window", type=int, default=PairOptions.session_window,
                        help="primaries matched with the primaries of this many sessions before/after "
                             "(default %(default)s)")
    parser.add_argument("--secondary-window", type=int, default=PairOptions.secondary_window,
                        help="secondaries matched with every image of this many sessions before/after "
                             "(default %(default)s)")
    parser.add_argument("--global-primaries", type=int, default=PairOptions.global_primaries,
                        help="primaries spread over time that are matched with every primary (default %(default)s)")


def pair_options(args: argparse.Namespace, exhaustive: bool = False) -> PairOptions:
    """The PairOptions the pair flags ask for."""
    return PairOptions(session_window=args.session_window, secondary_window=args.secondary_window,
                       global_primaries=args.global_primaries, exhaustive=exhaustive)


def add_rerun_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of a registration re-run (`ptl register` and `ptl run` share them)."""
    parser.add_argument("--refine-all", action="store_true",
                        help="re-run: refine every image jointly, even when only a few were added (by default up "
                             "to a tenth more images are refined locally: the earlier ones keep their homographies)")
    parser.add_argument("--keep-within", type=non_negative_float, metavar="PX",
                        default=RegistrationOptions.keep_within_px,
                        help="re-run: an image registered before keeps its earlier homography (and its session its "
                             "panorama) when the new one moves its corners less than PX pixels (default %(default)s)")


def rerun_options(args: argparse.Namespace) -> dict:
    """The RegistrationOptions fields the re-run flags ask for."""
    return {"keep_within_px": args.keep_within,
            "local_refine_fraction": 0.0 if args.refine_all else RegistrationOptions.local_refine_fraction}


def options_from_args(args: argparse.Namespace) -> RegistrationOptions:
    """The RegistrationOptions the command-line flags ask for."""
    return RegistrationOptions(
        features=FeatureOptions(max_image_size=args.max_image_size, max_features=args.max_features,
                                extractor=args.extractor),
        matching=MatchOptions(homography_only=not args.epipolar_check),
        pairs=pair_options(args, exhaustive=args.exhaustive),
        graph=GraphOptions(reference=args.reference),
        refine=RefineOptions(enabled=not args.no_refine, model=args.refine_model),
        strategy=args.strategy,
        primary_by_centrality=args.primary_by_centrality,
        **rerun_options(args),
        out=args.out,
        distributed=cluster_from_args(args),
    )


def run(args: argparse.Namespace) -> int:
    if args.out:
        check_output_path(args.out, allowed=[Project(args.project).path("registration")])
    result = register(args.project, options_from_args(args))
    print(result.summary())
    print(f"wrote {result.out_path}")
    return 0
