"""Registration options: checked when made and again before any work; settings both refinements share pass on."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from ptl_core.project import Project
from ptl_core.registration import (
    FeatureOptions,
    GraphOptions,
    PairOptions,
    RefineOptions,
    RegistrationOptions,
    RotationRefineOptions,
    register,
    step,
)


@pytest.mark.parametrize(("make", "option"), [
    (lambda: RefineOptions(model="bogus"), "RefineOptions.model='bogus'"),
    (lambda: RefineOptions(loss="l3"), "RefineOptions.loss='l3'"),
    (lambda: RotationRefineOptions(max_rounds=0), "RotationRefineOptions.max_rounds=0"),
    (lambda: RotationRefineOptions(principal_point="free"), "RotationRefineOptions.principal_point"),
    (lambda: PairOptions(session_window=-1), "PairOptions.session_window=-1"),
    (lambda: GraphOptions(max_scale=1.0), "GraphOptions.max_scale"),
    (lambda: FeatureOptions(max_image_size=0), "FeatureOptions.max_image_size=0"),
    (lambda: RegistrationOptions(strategy="star"), "RegistrationOptions.strategy='star'"),
    (lambda: RegistrationOptions(keep_within_px=-1), "RegistrationOptions.keep_within_px=-1"),
    (lambda: RegistrationOptions(local_refine_fraction=-0.1), "RegistrationOptions.local_refine_fraction=-0.1"),
    (lambda: FeatureOptions(peak_threshold=0), "FeatureOptions.peak_threshold=0"),
])
def test_a_bad_value_fails_when_the_options_are_made(make, option):
    with pytest.raises(ValueError, match=option.replace("(", r"\(")):
        make()


def test_register_checks_options_set_later_before_any_work(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    project = Project.create(tmp_path / "project", images)
    project.write("catalog", pd.DataFrame({"image_id": [0, 1], "image": ["a.jpg", "b.jpg"], "session": [0, 0],
                                           "width": [64, 64], "height": [48, 48]}))
    options = RegistrationOptions()
    options.refine.model = "bogus"  # after construction: __post_init__ did not see it
    with pytest.raises(ValueError, match="RefineOptions.model='bogus'"):
        register(project, options)
    assert not project.colmap_db.exists()  # nothing was extracted


def test_rotation_model_gets_the_shared_refinement_settings(monkeypatch):
    seen = {}

    def spy(h, reference, sizes, points, options, focal_guess=None):
        seen["options"] = options
        return h, None

    monkeypatch.setattr(step, "refine_rotations", spy)
    opts = RefineOptions(first_loss="huber", loss="arctan", max_rounds=2, tol=1e-8, f_scale=0.5, max_nfev=7)
    cat = pd.DataFrame({"image_id": [0, 1], "width": [64, 64], "height": [48, 48]})
    step._refine_rotations({0: np.eye(3), 1: np.eye(3)}, 0, {0: (64.0, 48.0), 1: (64.0, 48.0)}, {}, cat, opts)
    got = seen["options"]
    assert (got.first_loss, got.loss, got.max_rounds, got.tol, got.f_scale) == ("huber", "arctan", 2, 1e-8, 0.5)
    assert got.shared_focal  # one image size: one focal length
    assert got.max_nfev == RotationRefineOptions.max_nfev  # each model keeps its own evaluation budget


def test_keep_within_reaches_the_options_and_rejects_negatives(capsys):
    from ptl_core.cli import build_parser
    from ptl_core.commands.register import options_from_args

    args = build_parser().parse_args(["register", "proj", "--keep-within", "0.5"])
    assert options_from_args(args).keep_within_px == 0.5
    assert options_from_args(build_parser().parse_args(["register", "proj"])).keep_within_px == 0.05
    with pytest.raises(SystemExit):
        build_parser().parse_args(["run", "a", "b", "--keep-within", "-1"])
    assert "--keep-within" in capsys.readouterr().err


def test_refine_all_turns_the_local_refinement_off():
    from ptl_core.cli import build_parser
    from ptl_core.commands.register import options_from_args

    assert options_from_args(build_parser().parse_args(["register", "proj"])).local_refine_fraction == 0.1
    args = build_parser().parse_args(["register", "proj", "--refine-all"])
    assert options_from_args(args).local_refine_fraction == 0.0
    assert build_parser().parse_args(["run", "a", "b", "--refine-all"]).refine_all


def test_epipolar_check_restores_colmaps_full_verification(monkeypatch):
    import pycolmap

    from ptl_core.cli import build_parser
    from ptl_core.commands.register import options_from_args
    from ptl_core.registration.features import colmap_match

    default = options_from_args(build_parser().parse_args(["register", "proj"])).matching
    full = options_from_args(build_parser().parse_args(["register", "proj", "--epipolar-check"])).matching
    assert default.homography_only and not full.homography_only
    seen = []
    monkeypatch.setattr(pycolmap, "match_image_pairs",
                        lambda *a, verification_options, **k: seen.append(verification_options.force_H_use))
    colmap_match("db", "pairs.txt", default)
    colmap_match("db", "pairs.txt", full)
    assert seen == [True, False]


def test_the_extractor_flag_reaches_the_options():
    from ptl_core.cli import build_parser
    from ptl_core.commands.register import options_from_args

    parse = build_parser().parse_args
    assert options_from_args(parse(["register", "proj"])).features.extractor == "colmap"
    assert options_from_args(parse(["register", "proj", "--extractor", "opencv"])).features.extractor == "opencv"
    assert parse(["run", "a", "b", "--extractor", "opencv"]).extractor == "opencv"


def test_ptl_run_takes_the_pair_windows_of_the_measured_large_project_trade():
    from ptl_core.cli import build_parser
    from ptl_core.commands.register import options_from_args, pair_options
    from ptl_core.registration import PairOptions

    parse = build_parser().parse_args
    flags = ["--session-window", "10", "--secondary-window", "2", "--global-primaries", "10"]
    for args in (parse(["run", "a", "b", *flags]), parse(["register", "proj", *flags])):
        pairs = pair_options(args)
        assert (pairs.session_window, pairs.secondary_window, pairs.global_primaries) == (10, 2, 10)
    assert options_from_args(parse(["register", "proj", *flags])).pairs.global_primaries == 10
    default = pair_options(parse(["run", "a", "b"]))
    assert (default.session_window, default.global_primaries) == (PairOptions.session_window,
                                                                  PairOptions.global_primaries)
