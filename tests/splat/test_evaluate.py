"""Scoring and choosing options on validation sessions."""

from __future__ import annotations

import numpy as np
import pytest

from ptl_core.splat import train
from ptl_core.splat.data import moving_shadow_scene
from ptl_core.splat.options import DensifyOptions


def test_choose_options_prefers_what_reconstructs_validation_sessions_better():
    from ptl_core.splat.evaluate import choose_options

    data, _, _ = moving_shadow_scene(n_images=12, height=16, width=24, seed=2)
    base = train.TrainOptions(gaussians=300, iterations=120, long_side=24, densify=DensifyOptions(every=0),
                              checkpoint_every=0)
    name, scores = choose_options(data, base, {"starved": {"iterations": 3}, "trained": {}}, n_validation=3,
                                  with_lpips=False)
    assert name == "trained" and set(scores) == {"starved", "trained"}
    assert scores["trained"]["psnr"] > scores["starved"]["psnr"] and "lpips" not in scores["trained"]
    with pytest.raises(ValueError, match="too few"):
        choose_options(data.subset(np.arange(4)), base, {"a": {}}, n_validation=3)



def test_gain_oracle_and_extended_baselines():
    from ptl_core.splat.evaluate import EXTENDED_METHODS, fit_gain, heldout_scores, oracle_index

    data, _, _ = moving_shadow_scene(n_images=10, height=16, width=24, seed=4)
    m = data.masks[0]
    gained = fit_gain(data.images[0] * np.array([0.5, 2.0, 1.5], np.float32), data.images[0], m)
    assert np.allclose(gained[m], data.images[0][m], atol=1e-5)  # a pure per-channel gain is undone
    tr, te = data.split([3, 7])
    # The oracle has the answer: a held-out image copied into the training set is its pick.
    tr2 = tr.subset(np.arange(len(tr)))
    tr2.images[5] = te.images[0]
    tr2.masks[5] = te.masks[0]
    assert oracle_index(tr2, te.images[0], te.masks[0]) == 5
    scores = heldout_scores(None, tr, te, extended=True, gain=True, per_image=True)
    assert set(EXTENDED_METHODS) - {"splat"} <= set(scores) and scores["knn"] >= 1
    for name in ("nearest_time", "nearest_labels"):  # no single capture beats the best single capture
        assert scores["oracle"]["psnr"] >= scores[name]["psnr"] - 1e-9
    assert len(scores["oracle"]["per_image"]) == 2 and len(scores["oracle_sessions"]) == 2


def test_lpips_reads_the_shipped_weights_offline():
    stlpips = pytest.importorskip("stlpips_pytorch.stlpips", reason="LPIPS needs stlpips-pytorch")
    from pathlib import Path

    import torch

    from ptl_core import metrics

    a = np.random.default_rng(0).random((48, 64, 3))
    b = np.clip(a + 0.3 * np.random.default_rng(1).random((48, 64, 3)), 0, 1)
    assert metrics.lpips(a, a) == 0.0 and metrics.lpips(a, b) > 0
    shipped = torch.load(Path(stlpips.__file__).parent / "weights" / "vST0.0" / "alex_shift_tolerant.pth",
                         map_location="cpu", weights_only=False)
    state = metrics._lpips_net().state_dict()
    for key in ("lin0.model.1.weight", "lin4.model.1.weight"):  # the trained heads, not a random start
        assert torch.equal(state[key], shipped[key])
