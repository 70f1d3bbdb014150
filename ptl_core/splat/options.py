"""Options of time-splatting training, in four groups as the training loop uses them.

``TrainOptions`` holds the run (size, steps, device, seed, checkpoints) and four groups, kept apart the way
gsplat keeps a densification strategy's options apart from the rasteriser's:

``ModelOptions``
    What is fitted and how it starts: the labels reflectance is a Gaussian over, grey or RGB shading, full or
    diagonal label covariance, the moving mean, label-width floors and the placement by change (paper
    6.1.5).
``OptimOptions``
    The data term and the optimiser: SSIM's share of the image loss and the space it is taken in, the label
    noise, the learning-rate scale and the coarse-to-fine schedule.
``PriorOptions``
    The regularisers added to the data term: the reflectance priors (total variation over time and the
    shadow-free estimate, both decaying), the R x S gauge, the shading L1 and chroma priors, the exposure
    prior.
``DensifyOptions``
    When and how much Gaussians are pruned and split (``ptl_core.splat.densify``).

Every option also has a flat name (the group's field name; the densification ones prefixed ``densify_``
except ``max_gaussians``): checkpoints, ``report.json`` and ``model.train_options`` record the flat form, and
``TrainOptions.from_flat`` / ``TrainOptions.replace`` take it, so option changes can be written as plain
dicts (``{"reflectance_tv": 0.0}``). Every value is checked when the options are made: a ``ValueError``
names the option.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from ptl_core.splat._constants import REFLECTANCE_LABELS

RASTERIZER_METHODS = ("auto", "compiled", "windows", "tiles", "dense")
LOSS_SPACES = ("srgb", "linear")


def _check(cond: bool, name: str, want: str, value: Any) -> None:
    if not cond:
        raise ValueError(f"{name} must be {want}, got {value!r}")


def _fraction(name: str, value: float) -> None:
    _check(0.0 <= value <= 1.0, name, "in [0, 1]", value)


def _non_negative(name: str, value: float) -> None:
    _check(value >= 0, name, ">= 0", value)


def _positive(name: str, value: float) -> None:
    _check(value > 0, name, "> 0", value)


@dataclass
class ModelOptions:
    """What is fitted and how it starts (see ``ptl_core.splat.train.initialise``)."""

    # The labels reflectance is a Gaussian over; "t" first (the priors act along it). Adding "cloud_cover"
    # (beyond the paper) lets what the weather changes in colour (the sky's clouds over its blue) go to R,
    # which one-channel shading cannot carry; a label the data lacks is left out with a warning.
    reflectance_labels: tuple[str, ...] = REFLECTANCE_LABELS
    # 1: grey shading, as in the paper. 3 (beyond the paper): RGB shading, so the light's colour (and what the
    # weather changes in colour) can follow all the shading labels (see ``PriorOptions.shading_chroma``).
    shading_channels: int = 1
    full_covariance: bool = True  # False: diagonal label covariance, as the paper's released code
    moving_mean: bool = False  # image-space means shift with the labels (``ptl_core.splat.model``)
    # Floors of the label widths: reflectance cannot follow one capture's shadows, only change over months,
    # so what varies with the sun must go to S.
    reflectance_min_sigma_t: float = 0.08
    shading_min_sigma: float = 0.03
    # A Gaussian whose label weight is below this draws nothing in a training render, and one below it at
    # every training label vector is pruned.
    min_weight: float = 1e-3
    # Initialisation: the reflectance share of the Gaussians, each set's share placed uniformly (the rest
    # where pixels change over time), the initial label width.
    reflectance_share: float = 0.5
    reflectance_uniform_share: float = 0.6
    shading_uniform_share: float = 0.2
    initial_label_sigma: float = 0.25
    # Reflectance colours start at a high percentile over nearby times (``shadow_free_reference``), not at
    # one random capture that may hold a shadow; 0 keeps the one-capture start.
    reflectance_init_percentile: float = 80.0
    # Beyond the paper: where the data has no cloud cover (no weather record: old photos, offline runs, a
    # webcam), shading is still conditioned on one, learned per capture (started from an overcast index,
    # ``ptl_core.splat.data.estimated_cloud_cover``); a render that does not know it averages over the
    # captures' values (``SplatModel.render``). The day's weather then goes there instead of smearing into
    # what the sun and the season predict. False: shading without cloud cover, as before.
    latent_cloud_cover: bool = True

    def __post_init__(self) -> None:
        from ptl_core.splat.data import check_reflectance_labels  # the label names live with the data

        self.reflectance_labels = check_reflectance_labels(self.reflectance_labels)
        _check(self.shading_channels in (1, 3), "shading_channels", "1 (grey) or 3 (RGB)", self.shading_channels)
        for name in ("reflectance_min_sigma_t", "shading_min_sigma", "initial_label_sigma"):
            _positive(name, getattr(self, name))
        _non_negative("min_weight", self.min_weight)
        for name in ("reflectance_share", "reflectance_uniform_share", "shading_uniform_share"):
            _fraction(name, getattr(self, name))
        _check(0 <= self.reflectance_init_percentile <= 100, "reflectance_init_percentile", "in [0, 100]",
               self.reflectance_init_percentile)


@dataclass
class OptimOptions:
    """The data term and the optimiser (see ``ptl_core.splat.train``)."""

    # Loss = (1 - ssim_weight) L1 + ssim_weight (1 - SSIM) on covered pixels.
    ssim_weight: float = 0.3
    # On sRGB-encoded values (as scored and as seen), not linear light: dark regions such as cast shadows
    # otherwise weigh a fraction of bright ones.
    loss_space: str = "srgb"
    # Label noise std, as a multiple of the mean distance to a sample's 2 nearest neighbours in label space.
    label_noise: float = 0.3
    lr_scale: float = 1.0  # multiplies every learning rate
    coarse_fraction: float = 0.3  # the first steps at half resolution
    # Beyond the paper: this fraction of each render's covered pixels, those the model fits worst (mean
    # channel residual), is left out of L1 and SSIM (a trimmed loss, as RobustNeRF's): people, cars and
    # other transients one capture holds then do not smear into the Gaussians. 0: every covered pixel.
    trim_fraction: float = 0.0
    # Learning rate of the per-capture latent labels' logits (``ModelOptions.latent_cloud_cover``); 0 keeps
    # them at their estimate.
    latent_lr: float = 0.003

    def __post_init__(self) -> None:
        _fraction("ssim_weight", self.ssim_weight)
        _non_negative("latent_lr", self.latent_lr)
        _check(0 <= self.trim_fraction < 1, "trim_fraction", "in [0, 1)", self.trim_fraction)
        _check(self.loss_space in LOSS_SPACES, "loss_space", f"one of {LOSS_SPACES}", self.loss_space)
        _non_negative("label_noise", self.label_noise)
        _positive("lr_scale", self.lr_scale)
        _fraction("coarse_fraction", self.coarse_fraction)


@dataclass
class PriorOptions:
    """The regularisers of the loss (their formulas are in ``ptl_core.splat.train``)."""

    # L1 of the reflectance's derivative along capture time (a total-variation prior over t): reflectance is
    # piecewise constant in time (it changes when something is built or painted), shadows are not.
    reflectance_tv: float = 0.1
    # L1 of log R against the shadow-free estimate of each capture (``shadow_free_reference``), up to scale.
    reflectance_prior: float = 0.3
    reflectance_prior_percentile: float = 90.0
    # Half-width in t of the captures the shadow-free estimate of a capture looks at.
    reflectance_prior_window: float = 0.15
    # Large scales of the estimate from Weiss over the same captures (Gaussian sigma, fraction of the long
    # side; 0: the percentile alone). See ``shadow_free_reference``.
    reflectance_prior_lowpass: float = 0.0
    # The window in days instead, where the data knows its capture times (``TrainingSet.capture_days``):
    # reflectance changes over weeks whether the time-lapse spans a day or years, and a window in t (a
    # fraction of the span) is hours on a one-day time-lapse, where the facades' morning sun then looks like
    # reflectance. None: ``reflectance_prior_window`` in t.
    reflectance_prior_days: float | None = None
    # Both reflectance priors fall geometrically to this fraction of their weight by the last step: they set
    # the R/S split early, then let the data term sharpen the fit.
    prior_decay: float = 0.3
    gauge_weight: float = 1.0  # mean(log S)^2: fixes the R x S scale ambiguity
    # mean |log S|; off by default: it pushes shadows that most captures share into R.
    shading_l1: float = 0.0
    # L1 on RGB shading's colour (log S minus its channel mean): keeps it grey unless the data asks for
    # colour (no effect on grey shading). Its weight trades SSIM for LPIPS on unpredictable clouds.
    shading_chroma: float = 0.5
    # log(L_exp)^2: lighting goes to the labels, not to the per-image exposure a held-out render cannot know.
    exposure_weight: float = 1.0

    def __post_init__(self) -> None:
        for name in ("reflectance_tv", "reflectance_prior", "reflectance_prior_window", "reflectance_prior_lowpass",
                     "gauge_weight", "shading_l1", "shading_chroma", "exposure_weight"):
            _non_negative(name, getattr(self, name))
        _check(0 <= self.reflectance_prior_percentile <= 100, "reflectance_prior_percentile", "in [0, 100]",
               self.reflectance_prior_percentile)
        if self.reflectance_prior_days is not None:
            _positive("reflectance_prior_days", self.reflectance_prior_days)
        _check(0 < self.prior_decay <= 1, "prior_decay", "in (0, 1]", self.prior_decay)


@dataclass
class DensifyOptions:
    """Pruning and splitting (``ptl_core.splat.densify.DensifyStrategy``)."""

    every: int = 250  # steps between densifications; 0: never
    until: float = 0.6  # fraction of the steps after which the set of Gaussians stays fixed
    fraction: float = 0.05  # of each set split per densification, the highest accumulated gradients
    max_gaussians: int | None = None  # both sets together; None: 1.25 x ``TrainOptions.gaussians``

    def __post_init__(self) -> None:
        _non_negative("densify_every", self.every)
        _fraction("densify_until", self.until)
        _fraction("densify_fraction", self.fraction)
        if self.max_gaussians is not None:
            _check(self.max_gaussians >= 1, "max_gaussians", ">= 1 or None", self.max_gaussians)


# group -> (options class, {flat name: field name})
_GROUPS: dict[str, tuple[type, dict[str, str]]] = {
    "model": (ModelOptions, {f.name: f.name for f in dataclasses.fields(ModelOptions)}),
    "optim": (OptimOptions, {f.name: f.name for f in dataclasses.fields(OptimOptions)}),
    "priors": (PriorOptions, {f.name: f.name for f in dataclasses.fields(PriorOptions)}),
    "densify": (DensifyOptions, {"densify_every": "every", "densify_until": "until",
                                 "densify_fraction": "fraction", "max_gaussians": "max_gaussians"}),
}


@dataclass
class TrainOptions:
    """Options of ``fit``: the run, and the model, optimiser, prior and densification groups.

    Every option is recorded in checkpoints and in ``report.json`` (flat, see ``flat``).

    Examples
    --------
    >>> opts = TrainOptions(gaussians=6000, iterations=400, densify=DensifyOptions(every=100))
    >>> opts.replace(reflectance_tv=0.0).priors.reflectance_tv
    0.0
    """

    gaussians: int = 20000  # initial Gaussians, both sets together
    iterations: int = 3000
    long_side: int = 256  # training resolution, longer side in px
    device: str = "cpu"
    seed: int = 0
    checkpoint_every: int = 250  # steps; 0: no checkpoints
    # 1: torch's OpenMP threads spin at barriers and collapse when the cores are shared with other work;
    # pass 2 on an idle machine. None: torch's default.
    threads: int | None = 1
    method: str = "auto"  # rasteriser: "auto" is the compiled one on CPU where it builds, else "windows"
    # Where the weather is unknown (the latent cloud cover is learned), hold back every n-th training session
    # to choose between ``ptl_core.splat.select.WEATHERLESS_CANDIDATES`` (each trained on the rest), then
    # train the winner on every session: about 3x the training time. 0 (the default): the options as given.
    # Off by default: with 4-6 validation frames (the real webcams' 24-35 training frames) it chose the
    # setting that scored worse on the held-out frames on both sets (``benchmarks/splat_real.py``).
    validation_every: int = 0
    # Hold back every n-th training session to choose how far the residual correction trusts the model's
    # light (``ptl_core.splat.select.choose_relight_weight``; one more training, on 2/3 of the sessions at 3);
    # 0: in full, no second training. Every 3rd: on the real webcams of ``benchmarks/splat_real.py`` (every
    # frame held out once) it chose 0 on every fold of the one whose time stamps are wrong and 0.25-0.5 on the
    # other, where every 6th (4-6 validation frames) chose noisily.
    relight_validation_every: int = 3
    model: ModelOptions = field(default_factory=ModelOptions)
    optim: OptimOptions = field(default_factory=OptimOptions)
    priors: PriorOptions = field(default_factory=PriorOptions)
    densify: DensifyOptions = field(default_factory=DensifyOptions)

    def __post_init__(self) -> None:
        _check(self.gaussians >= 1, "gaussians", ">= 1", self.gaussians)
        _check(self.iterations >= 1, "iterations", ">= 1", self.iterations)
        _check(self.long_side >= 1, "long_side", ">= 1", self.long_side)
        _non_negative("checkpoint_every", self.checkpoint_every)
        _non_negative("validation_every", self.validation_every)
        _non_negative("relight_validation_every", self.relight_validation_every)
        if self.threads is not None:
            _check(self.threads >= 1, "threads", ">= 1 or None", self.threads)
        _check(self.method in RASTERIZER_METHODS, "method", f"one of {RASTERIZER_METHODS}", self.method)
        for group, (cls, _) in _GROUPS.items():
            _check(isinstance(getattr(self, group), cls), group, f"a {cls.__name__}", getattr(self, group))

    def flat(self) -> dict[str, Any]:
        """Every option under its flat name: what checkpoints, ``report.json`` and ``model.train_options``
        record."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in _GROUPS}
        for group, (_, names) in _GROUPS.items():
            values = getattr(self, group)
            out.update({flat: getattr(values, name) for flat, name in names.items()})
        return out

    @classmethod
    def from_flat(cls, flat: Mapping[str, Any] | None = None, **changes: Any) -> TrainOptions:
        """Options from flat names (``flat`` then ``changes``; what ``flat`` returns, or part of it), the rest
        at their defaults. An unknown name is a ``ValueError`` naming it."""
        values = {**(flat or {}), **changes}
        top = {f.name for f in dataclasses.fields(cls) if f.name not in _GROUPS}
        groups = {}
        for group, (group_cls, names) in _GROUPS.items():
            groups[group] = group_cls(**{name: values.pop(flat_name) for flat_name, name in names.items()
                                         if flat_name in values})
        unknown = sorted(set(values) - top)
        if unknown:
            raise ValueError(f"unknown training option(s) {unknown}")
        return cls(**values, **groups)

    def replace(self, **changes: Any) -> TrainOptions:
        """A copy with ``changes``: flat names (``reflectance_tv=0.0``) or whole groups (``densify=...``)."""
        groups = {g: changes.pop(g) for g in list(changes) if g in _GROUPS}
        return TrainOptions.from_flat(dataclasses.replace(self, **groups).flat(), **changes)
