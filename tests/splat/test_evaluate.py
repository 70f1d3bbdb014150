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

