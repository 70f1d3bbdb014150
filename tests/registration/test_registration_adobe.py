"""Registration of a real hand-held panorama (Adobe `hotel`) against its ground-truth homographies.

``HaatoBB.txt`` maps pixel coordinates of image aa into image bb. Chaining the truth files along different
paths disagrees by tens of pixels (measured: H06to04 vs H05to04 @ H06to05, median 64 px), so each truth pair
is compared with the registration's own relative homography ``H_b^-1 H_a`` over the part of image a that
lands inside image b. The pixel convention of the files (0- or 1-based) moves the result by < 0.02 px here.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd
from PIL import Image

from ptl_core.project import Project
from ptl_core.registration import FeatureOptions, RegistrationOptions, register


def adobe_catalog(folder: Path) -> pd.DataFrame:
    rows = []
    for i, path in enumerate(sorted(folder.glob("*.png"))):
        with Image.open(path) as im:
            w, h = im.size
        rows.append({"image_id": i, "image": path.name, "session": 0, "is_primary": i == 0, "width": w,
                     "height": h, "orientation": 1, "format": "PNG", "sha1": path.name})
    return pd.DataFrame(rows)


def truth_pair_errors(folder: Path, table: pd.DataFrame, cat: pd.DataFrame) -> list[float]:
    """Median error (pixels of image b) of H_b^-1 H_a against every truth pair a -> b."""
    hs = {r.image_id: np.array([getattr(r, f"h{k}") for k in range(9)]).reshape(3, 3)
          for r in table.itertuples()}
    size = cat.set_index("image_id")[["width", "height"]]
    out = []
    for f in sorted(folder.glob("H*to*.txt")):
        a, b = (int(v) for v in re.findall(r"\d+", f.name))
        h_true = np.loadtxt(f)
        w, h = size.loc[a]
        gx, gy = np.meshgrid(np.linspace(0, w - 1, 33), np.linspace(0, h - 1, 25))
        pts = np.c_[gx.ravel(), gy.ravel(), np.ones(gx.size)]
        q = pts @ h_true.T
        q = q[:, :2] / q[:, 2:]
        wb, hb = size.loc[b]
        inside = (q[:, 0] >= 0) & (q[:, 0] <= wb - 1) & (q[:, 1] >= 0) & (q[:, 1] <= hb - 1)
        e = pts @ (np.linalg.inv(hs[b]) @ hs[a]).T
        e = e[:, :2] / e[:, 2:]
        out.append(float(np.median(np.linalg.norm(e - q, axis=1)[inside])))
    return out


def test_hotel_matches_ground_truth(shared_data, tmp_path):
    folder = shared_data / "adobe_panoramas" / "hotel"
    cat = adobe_catalog(folder)
    project = Project.create(tmp_path / "hotel", folder)
    project.write("catalog", cat)
    opt = RegistrationOptions(features=FeatureOptions(max_image_size=640, max_features=2048))
    opt.pairs.exhaustive = True
    result = register(project, opt)
    assert result.table["registered"].all()
    assert result.graph.n_components == 1
    errors = truth_pair_errors(folder, result.table, cat)
    assert len(errors) == 9
    assert np.median(errors) < 2.0, errors
    assert max(errors) < 6.0, errors
    ref = result.table.set_index("image").loc[result.reference_image]
    assert ref["hops"] == 0 and result.table["hops"].max() <= 4  # most central image of a 8-image strip


def test_yard_parallax_pairs_join_the_graph_by_their_homography(shared_data, tmp_path):
    # yard is hand-held with a near foreground: COLMAP's full classification calls some pairs CALIBRATED
    # (parallax), which the graph cannot use; verified by a homography alone they join it
    import sqlite3

    from ptl_core.registration import MatchOptions

    folder = shared_data / "adobe_panoramas" / "yard"
    cat = adobe_catalog(folder)
    registered, configs = {}, {}
    for homography_only in (True, False):
        project = Project.create(tmp_path / f"yard_{homography_only}", folder)
        project.write("catalog", cat)
        opt = RegistrationOptions(features=FeatureOptions(max_image_size=640, max_features=2048),
                                  matching=MatchOptions(homography_only=homography_only))
        opt.pairs.exhaustive = True
        result = register(project, opt)
        registered[homography_only] = int(result.table["registered"].sum())
        con = sqlite3.connect(project.colmap_db)
        configs[homography_only] = {c for (c,) in con.execute("SELECT config FROM two_view_geometries WHERE rows > 0")}
        con.close()
        if homography_only:
            errors = truth_pair_errors(folder, result.table, cat)
            assert np.median(errors) < 2.0, errors  # measured 1.27 px over 19 truth pairs
    assert configs[True] <= {6, 7}, configs  # PLANAR_OR_PANORAMIC (or WATERMARK): never E/F
    assert configs[False] - {6, 7}, configs  # the full classification finds parallax pairs
    assert registered[True] == len(cat) > registered[False], registered
