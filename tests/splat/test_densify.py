"""Densification: pruning what draws nothing, splitting the highest-gradient Gaussians, its schedule and state."""

from __future__ import annotations

import numpy as np
import torch

from ptl_core.splat import train
from ptl_core.splat.densify import DensifyStrategy
from ptl_core.splat.options import DensifyOptions


def _model_and_strategy(data, **densify):
    opts = train.TrainOptions(gaussians=40, long_side=20)
    model = train.initialise(data, opts, data.images, data.masks)
    r_labels = torch.from_numpy(data.reflectance_labels)
    s_labels = torch.from_numpy(data.shading_labels)
    strategy = DensifyStrategy(DensifyOptions(**densify), iterations=100, gaussians=40, min_weight=1e-3, seed=0,
                               reflectance_labels=r_labels, shading_labels=s_labels)
    strategy.reset(model)
    return model, strategy


def test_prunes_gaussians_that_draw_nothing_and_splits_the_highest_gradients(two_image_set):
    model, strategy = _model_and_strategy(two_image_set, every=10, until=0.5, fraction=0.25)
    refl = model.reflectance
    n = refl.count
    with torch.no_grad():
        refl.amps[:4] = 0.0  # draw nothing at any label: pruned
    grad = torch.zeros_like(refl.means)
    grad[[7, 9, 12]] = torch.tensor([[3.0, 4.0], [0.0, 1.0], [0.6, 0.8]])  # the only Gaussians that moved
    refl.means.grad = grad
    before = {i: (refl.means[i].detach().clone(), float(refl.amps[i, 0].detach()),
                  refl.log_scales[i].detach().clone()) for i in (7, 9, 12)}
    assert not strategy.step_post_backward(model, 5)  # not due: only the statistics grow
    assert float(strategy.grad_sum[0][7]) == 5.0 and float(strategy.grad_count[0][7]) == 1.0
    assert float(strategy.grad_count[0].sum()) == 3.0
    assert strategy.step_post_backward(model, 10)  # due: the reflectance set changed
    # 4 pruned, 3 split (a quarter would be 5, but only 3 have a gradient); the shading set has no gradient
    # (no split) and loses only what draws nothing there.
    assert refl.count == n - 4 + 3
    kept = n - 4
    means, amps, log_scales = refl.means.detach(), refl.amps.detach(), refl.log_scales.detach()
    for k, i in enumerate((7, 9, 12)):
        mean, amp, log_scale = before[i]
        old, new = i - 4, kept + k  # the kept copy moved up by the 4 pruned before it; the new one appended
        assert torch.allclose((means[old] + means[new]) / 2, mean, atol=1e-5)  # moved apart evenly
        assert float((means[old] - means[new]).norm()) > 0
        for j in (old, new):
            assert np.isclose(float(amps[j, 0]), amp * 0.5 / 0.64, rtol=1e-5)
            assert torch.allclose(log_scales[j], log_scale + np.log(0.8), atol=1e-5)  # 0.8 x the size
    # The statistics start over for the new sets.
    assert [t.shape[0] for t in strategy.grad_sum] == [refl.count, model.shading.count]
    assert all(float(t.abs().sum()) == 0 for t in strategy.grad_sum + strategy.grad_count)


def test_schedule_cap_and_state_round_trip(two_image_set):
    model, strategy = _model_and_strategy(two_image_set, every=10, until=0.5)
    assert [s for s in range(100) if strategy.due(s)] == [10, 20, 30, 40]  # from step 10, before 0.5 of 100
    assert strategy.cap == 50  # 1.25 x the initial Gaussians
    _, never = _model_and_strategy(two_image_set, every=0, max_gaussians=30)
    assert not any(never.due(s) for s in range(100)) and never.cap == 30
    model.reflectance.means.grad = torch.ones_like(model.reflectance.means)
    strategy.step_post_backward(model, 3)
    state = strategy.state_dict()
    _, other = _model_and_strategy(two_image_set, every=10, until=0.5)
    other.load_state_dict(state, torch.device("cpu"))
    for a, b in zip(strategy.grad_sum + strategy.grad_count, other.grad_sum + other.grad_count, strict=True):
        assert torch.equal(a, b)
    assert float(other.grad_sum[0].sum()) > 0
