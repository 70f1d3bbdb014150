"""Adaptive density control of the two Gaussian sets during training: prune, then split.

As in 3D Gaussian splatting (Kerbl et al. 2023), which "Pocket Time-Lapse" (Sec. 6, time splatting) follows,
the image-space gradient of each Gaussian's mean is accumulated over the steps between two densifications
(its norm, and how many steps it was non-zero). Every ``DensifyOptions.every`` steps, until
``DensifyOptions.until`` of the run:

1. Gaussians whose contribution ``max|amp| x label weight`` is below ``ModelOptions.min_weight`` at every
   training label vector are pruned: they draw nothing at any training moment.
2. Of the rest, the ``DensifyOptions.fraction`` with the largest mean accumulated gradient are split in two:
   the copies move apart by a random offset of half the Gaussian's size, each shrinks to 0.8x its size and
   takes half the amplitude (over 0.64, compensating the smaller footprint). Each set keeps at most half of
   ``DensifyOptions.max_gaussians``.

The statistics then start over. ``DensifyStrategy`` holds them, as gsplat's strategies do: the training loop
calls ``step_post_backward`` after every optimiser step and rebuilds its optimiser when it says the sets
changed. Its state travels in checkpoints (``state_dict``/``load_state_dict``), and the split offsets come
from a generator seeded by (seed, step), so a resumed run splits as the killed one would have.
"""

from __future__ import annotations

import math

import torch

from ptl_core.splat.model import GaussianSet, SplatModel
from ptl_core.splat.options import DensifyOptions


class DensifyStrategy:
    """Gradient statistics of both Gaussian sets and when to prune and split them (see the module docstring).

    Parameters
    ----------
    options : DensifyOptions
    iterations : int
        Steps of the run (``options.until`` is a fraction of them).
    gaussians : int
        Initial Gaussians of both sets; the cap is ``options.max_gaussians`` or 1.25 times this.
    min_weight : float
        Contribution below which a Gaussian is pruned (``ModelOptions.min_weight``).
    seed : int
        Seed of the split offsets (with the step).
    reflectance_labels, shading_labels : torch.Tensor
        The training label vectors of each set, (M, k), on the training device.
    """

    def __init__(self, options: DensifyOptions, iterations: int, gaussians: int, min_weight: float, seed: int,
                 reflectance_labels: torch.Tensor, shading_labels: torch.Tensor):
        self.options = options
        self.stop = int(options.until * iterations)
        self.cap = options.max_gaussians or int(1.25 * gaussians)
        self.min_weight = min_weight
        self.seed = seed
        self.labels = (reflectance_labels, shading_labels)
        self.grad_sum: list[torch.Tensor] = []
        self.grad_count: list[torch.Tensor] = []

    def reset(self, model: SplatModel) -> None:
        """Start the statistics over for the model's current Gaussians."""
        self.grad_sum = [torch.zeros(g.count, device=g.means.device) for g in _sets(model)]
        self.grad_count = [torch.zeros(g.count, device=g.means.device) for g in _sets(model)]

    def state_dict(self) -> list[list[torch.Tensor]]:
        """The statistics, per set ``[sum, count]`` on the CPU (what checkpoints hold as ``grad_stats``)."""
        return [[s.cpu(), c.cpu()] for s, c in zip(self.grad_sum, self.grad_count, strict=True)]

    def load_state_dict(self, state: list, device: torch.device) -> None:
        self.grad_sum = [s.to(device) for s, _ in state]
        self.grad_count = [c.to(device) for _, c in state]

    def due(self, step: int) -> bool:
        """Whether the sets are densified after ``step``."""
        every = self.options.every
        return bool(every) and step > 0 and step % every == 0 and step < self.stop

    @torch.no_grad()
    def step_post_backward(self, model: SplatModel, step: int) -> bool:
        """Accumulate this step's mean gradients; prune and split when due. True when the sets changed (the
        caller then rebuilds its optimiser)."""
        for i, gset in enumerate(_sets(model)):
            grad = gset.means.grad
            if grad is None:
                continue
            norm = grad.norm(dim=1)
            self.grad_sum[i] += norm
            self.grad_count[i] += (norm > 0).float()
        if not self.due(step):
            return False
        gen = torch.Generator().manual_seed(self.seed * 7919 + step)
        for i, gset in enumerate(_sets(model)):
            self._prune_and_split(gset, self.labels[i], self.grad_sum[i], self.grad_count[i], gen)
        self.reset(model)
        return True

    def _prune_and_split(self, gset: GaussianSet, labels: torch.Tensor, grad_sum: torch.Tensor,
                         grad_count: torch.Tensor, gen: torch.Generator) -> None:
        w, _ = gset.label_terms_all(labels)
        contrib = (gset.amps.abs().amax(1)[:, None] * w).amax(1)
        keep = contrib >= self.min_weight
        score = torch.where(keep, grad_sum / grad_count.clamp(min=1), torch.zeros_like(grad_sum))
        room = self.cap // 2 - int(keep.sum())
        n_split = max(0, min(room, int(self.options.fraction * gset.count)))
        split = torch.zeros_like(keep)
        if n_split > 0:
            split[torch.topk(score, n_split).indices] = True
            split &= score > 0
        keep_idx = torch.nonzero(keep).squeeze(1)
        split_idx = torch.nonzero(split).squeeze(1)
        gset.select(torch.cat([keep_idx, split_idx]))
        if split_idx.numel():
            n_keep = keep_idx.numel()
            new = torch.arange(n_keep, n_keep + split_idx.numel())
            old = torch.searchsorted(keep_idx, split_idx)  # the kept copy of each split Gaussian
            scales = gset.scales()[old]
            jitter = torch.randn(new.numel(), 2, generator=gen).to(scales.device) * scales * 0.5
            gset.means[new] += jitter
            gset.means[old] -= jitter
            gset.log_scales[new] += math.log(0.8)
            gset.log_scales[old] += math.log(0.8)
            gset.amps[new] *= 0.5 / 0.64  # half each, compensating the smaller footprint
            gset.amps[old] *= 0.5 / 0.64


def _sets(model: SplatModel) -> tuple[GaussianSet, GaussianSet]:
    return model.reflectance, model.shading
