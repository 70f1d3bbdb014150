"""The time-splatting model: reflectance and shading Gaussians over the image and over labels.

Two sets of 2D Gaussians live on the panorama canvas ("Pocket Time-Lapse", Sec. 6, eq. 4-5). Each Gaussian
is also a Gaussian over a label vector ``l``: reflectance Gaussians over ``(t,)`` (normalised capture time),
shading Gaussians over ``(t, sun_azimuth, sun_altitude, cloud_cover)`` (normalised, see
``ptl_core.splat.data.LABEL_NORMALISATION``). For a label vector ``l`` each Gaussian ``i`` has the weight::

    w_i(l) = exp(-0.5 * dl^T Sigma_i^-1 dl),   dl = wrap(l - mu_i),   Sigma_i = L_i D_i L_i^T

with ``L_i`` unit lower-triangular and ``D_i`` positive diagonal: the full label covariance (the paper's released
code keeps only the diagonal; ``full_covariance=False`` reproduces that). Periodic labels (sun azimuth, day of
year, time of day; period 1 after normalisation) use the wrapped difference ``d - round(d)``.
``Sigma_i^-1 dl`` never forms an inverse: ``||D^-1/2 L^-1 dl||^2`` by forward substitution.

Optionally (``moving_mean=True``) a Gaussian's image-space mean moves with the labels, as the conditional mean
of a joint Gaussian over (image, labels) does: ``mu_img(l) = mu_img + B_i dl`` with a learned 2 x k matrix ``B_i``
(4D Gaussian splatting's trick), so a shadow edge can slide with the sun instead of cross-fading.

The image (paper eq. 6)::

    R(x) = sum_i  c_i  w_i(l_R) g_i(x)              reflectance, RGB, additive
    S(x) = exp( sum_j s_j w_j(l_S) g_j(x) )          shading, one channel, additive in log space (S > 0, S = 1
                                                     where no shading Gaussian reaches); optionally
                                                     (``shading_channels=3``, beyond the paper) RGB: the
                                                     light's colour, e.g. a blue sky lighting a shadow
    I(x) = R(x) * S(x) * L_wb(l_S) * L_exp(e)        L_wb: 2-layer tanh MLP -> exp(3 outputs);
                                                     L_exp: exp(linear(per-image embedding)); mean embedding
                                                     at render time

Where the data has no cloud cover (no weather record), training can learn one per capture instead
(``ModelConfig.latent_labels``, ``SplatModel.latent_values``; beyond the paper, after NeRF in the Wild's
appearance codes): a render whose cloud cover is unknown (NaN) is the mean of renders over the captures'
learned values, the expected image over the weather seen, instead of one capture's weather; over the
weather of its season where the training captures say the weather follows the season
(``seasonal_width``, chosen by leave-one-out on their learned values).

``g_i(x)`` is the image-space Gaussian cut at 3 sigma (``ptl_core.splat.raster``). Everything is linear light on
the canvas; pixel coordinates follow OpenCV (pixel centres at integers) at the canvas's own size.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn

from ptl_core.splat.raster import conic_from_scales, rasterize
from ptl_core.splat.spec import LabelSpec  # defined there, torch-free (data and the export readers use it)


def wrapped_difference(a: torch.Tensor, b: torch.Tensor, periodic: torch.Tensor) -> torch.Tensor:
    """``a - b``, wrapped into [-0.5, 0.5] on the dimensions where ``periodic`` (bool, last axis) is true."""
    d = a - b
    return torch.where(periodic, d - torch.round(d), d)


def ldl_solve_norm(dl: torch.Tensor, lower: torch.Tensor, diag: torch.Tensor) -> torch.Tensor:
    """``dl^T (L D L^T)^-1 dl`` for each row, with ``L`` unit lower-triangular given by its strict lower part.

    Parameters
    ----------
    dl : (N, k) tensor
    lower : (N, k*(k-1)/2) tensor
        Strictly-lower entries of ``L`` row by row: (1,0), (2,0), (2,1), (3,0), ...
    diag : (N, k) tensor
        The positive diagonal ``D``.
    """
    y = torch.stack(_unit_lower_solve(dl, lower), dim=1)
    return (y * y / diag).sum(dim=1)


def _lower_index(k: int) -> dict[tuple[int, int], int]:
    """Column of entry (r, c), r > c, in the row-by-row strictly-lower layout: (1,0), (2,0), (2,1), ..."""
    pairs = [(r, c) for r in range(k) for c in range(r)]
    return {rc: i for i, rc in enumerate(pairs)}


def _unit_lower_solve(dl: torch.Tensor, lower: torch.Tensor) -> list[torch.Tensor]:
    """Columns of ``y`` with ``L y = dl`` by forward substitution (k <= 5, so a Python loop is cheapest)."""
    index = _lower_index(dl.shape[1])
    ys = []
    for r in range(dl.shape[1]):
        y = dl[:, r]
        for c in range(r):
            y = y - lower[:, index[r, c]] * ys[c]
        ys.append(y)
    return ys


def ldl_precision_times(dl: torch.Tensor, lower: torch.Tensor, diag: torch.Tensor) -> torch.Tensor:
    """``(L D L^T)^-1 dl`` for each row (forward then back substitution; same layout as ``ldl_solve_norm``)."""
    k = dl.shape[1]
    index = _lower_index(k)
    zs = [y / diag[:, r] for r, y in enumerate(_unit_lower_solve(dl, lower))]
    xs = [None] * k
    for r in reversed(range(k)):  # L^T x = z
        x = zs[r]
        for c in range(r + 1, k):
            x = x - lower[:, index[c, r]] * xs[c]
        xs[r] = x
    return torch.stack(xs, dim=1)


def ldl_matrices(lower: torch.Tensor, diag: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Full ``(N, k, k)`` covariance ``L D L^T`` and precision ``L^-T D^-1 L^-1`` (for export and tests)."""
    n, k = diag.shape
    L = torch.eye(k, dtype=diag.dtype, device=diag.device).repeat(n, 1, 1)
    rows, cols = torch.tril_indices(k, k, offset=-1, device=diag.device)
    L[:, rows, cols] = lower
    cov = L @ torch.diag_embed(diag) @ L.transpose(1, 2)
    Linv = torch.linalg.solve_triangular(L, torch.eye(k, dtype=diag.dtype, device=diag.device).expand(n, k, k),
                                         upper=False, unitriangular=True)
    prec = Linv.transpose(1, 2) @ torch.diag_embed(1.0 / diag) @ Linv
    return cov, prec


@dataclass
class GaussianOptions:
    """How a Gaussian set is parameterised."""

    full_covariance: bool = True
    moving_mean: bool = False
    min_label_sigma: tuple[float, ...] = ()  # per label dim; () means 0.01 everywhere
    min_scale: float = 0.3  # image-space sigma bounds, canvas pixels
    max_scale: float = 40.0


class GaussianSet(nn.Module):
    """``N`` Gaussians over the canvas and over a ``k``-dimensional label space, with ``C`` amplitudes each."""

    def __init__(self, n: int, channels: int, spec: LabelSpec, options: GaussianOptions):
        super().__init__()
        k = spec.dim
        self.spec, self.options, self.channels = spec, options, channels
        self.means = nn.Parameter(torch.zeros(n, 2))
        self.log_scales = nn.Parameter(torch.zeros(n, 2))
        self.angles = nn.Parameter(torch.zeros(n))
        self.amps = nn.Parameter(torch.zeros(n, channels))
        self.label_mean = nn.Parameter(torch.zeros(n, k))
        self.label_log_d = nn.Parameter(torch.zeros(n, k))
        # Diagonal-only keeps the tensor (so the checkpoint layout is the same) but never trains it.
        self.label_lower = nn.Parameter(torch.zeros(n, k * (k - 1) // 2), requires_grad=options.full_covariance)
        self.shift = nn.Parameter(torch.zeros(n, 2, k), requires_grad=options.moving_mean)
        floor = options.min_label_sigma or (0.01,) * k
        self.register_buffer("min_sigma2", torch.tensor(floor, dtype=torch.float32) ** 2)
        self.register_buffer("periodic", torch.tensor(spec.periodic, dtype=torch.bool))

    @property
    def count(self) -> int:
        return self.means.shape[0]

    def scales(self) -> torch.Tensor:
        return torch.exp(self.log_scales).clamp(self.options.min_scale, self.options.max_scale)

    def label_diag(self) -> torch.Tensor:
        """Positive ``D``: a floor (keeps every Gaussian from collapsing onto one sample) plus exp()."""
        return self.min_sigma2 + torch.exp(self.label_log_d)

    def label_lower_used(self) -> torch.Tensor:
        return self.label_lower if self.options.full_covariance else torch.zeros_like(self.label_lower)

    def label_terms(self, labels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Weights ``w_i(l)`` (N,) and image-space means (N, 2) in canvas pixels for one label vector (k,)."""
        dl = wrapped_difference(labels[None, :], self.label_mean, self.periodic)
        w = torch.exp(-0.5 * ldl_solve_norm(dl, self.label_lower_used(), self.label_diag()))
        means = self.means
        if self.options.moving_mean:
            means = means + torch.einsum("nij,nj->ni", self.shift, dl)
        return w, means

    def label_terms_all(self, labels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Weights (N, M) and Mahalanobis distances (N, M) for M label vectors (M, k)."""
        n, k = self.label_mean.shape
        dl = wrapped_difference(labels[None, :, :], self.label_mean[:, None, :], self.periodic)
        md = ldl_solve_norm(dl.reshape(-1, k), self.label_lower_used().repeat_interleave(labels.shape[0], 0),
                            self.label_diag().repeat_interleave(labels.shape[0], 0)).reshape(n, -1)
        return torch.exp(-0.5 * md), md

    def render(self, labels: torch.Tensor, height: int, width: int, scale: float, min_weight: float = 0.0,
               method: str = "auto", derivative_dim: int | None = None) -> torch.Tensor:
        """Sum of the set's Gaussians at ``labels``, ``(C, height, width)``; ``scale`` = output px / canvas px.

        Gaussians whose label weight is below ``min_weight`` are skipped (training uses a small value; their
        gradient would be about zero anyway). With ``derivative_dim``, ``2C`` channels come back: the sum and
        its derivative along that label (through the label weights; a moving mean's motion is not included),
        from one rasterisation.
        """
        w, means = self.label_terms(labels)
        amps = self.amps * w[:, None]
        if derivative_dim is not None:
            dl = wrapped_difference(labels[None, :], self.label_mean, self.periodic)
            dlog_w = -ldl_precision_times(dl, self.label_lower_used(), self.label_diag())[:, derivative_dim]
            amps = torch.cat([amps, amps * dlog_w[:, None]], dim=1)
        if min_weight > 0:
            keep = torch.nonzero(w.detach() >= min_weight).squeeze(1)
        else:
            keep = None
        scales = self.scales()
        angles = self.angles
        if keep is not None:
            amps, means, scales, angles = amps[keep], means[keep], scales[keep], angles[keep]
        # Canvas pixel -> output pixel with pixel centres at integers in both: x' = (x + 0.5) s - 0.5.
        means_px = (means + 0.5) * scale - 0.5
        conic, half = conic_from_scales(scales * scale, angles)
        return rasterize(means_px, conic, amps, half, height, width, method)

    def select(self, keep: torch.Tensor) -> None:
        """Keep only the Gaussians indexed by ``keep`` (prune/densify); parameters are replaced."""
        for name, p in list(self.named_parameters(recurse=False)):
            setattr(self, name, nn.Parameter(p.detach()[keep].clone(), requires_grad=p.requires_grad))


@dataclass
class ModelConfig:
    """Everything needed to rebuild an empty model of the right shape (stored with every save)."""

    canvas_height: int
    canvas_width: int
    reflectance_labels: dict
    shading_labels: dict
    n_reflectance: int
    n_shading: int
    n_images: int
    reflectance_options: dict = field(default_factory=dict)
    shading_options: dict = field(default_factory=dict)
    wb_hidden: int = 16
    exposure_dim: int = 4
    # 1: grey shading (the paper); 3: RGB shading, whose colour is the light's (beyond the paper)
    shading_channels: int = 1
    # Shading labels the data did not record, learned per training capture instead (beyond the paper; in
    # practice ``("cloud_cover",)`` where no weather record exists). See ``SplatModel.latent_values``.
    latent_labels: tuple[str, ...] = ()
    # How many of the training captures' latent values a render with the latent unknown averages over.
    latent_samples: int = 16
    # Width in t of the season the latent's distribution is taken over at render time (weather depends on
    # the season); None: every capture's value alike. Chosen by training (``seasonal_width``).
    latent_season_width: float | None = None


def seasonal_width(t: np.ndarray, z: np.ndarray, widths: tuple = (0.05, 0.1, 0.2, 0.4),
                   bandwidth: float = 0.1) -> float | None:
    """The width in t of the season whose captures best predict each capture's latent value ``z`` (leave
    one out, log-likelihood of a Gaussian kernel density of bandwidth ``bandwidth``), or None where every
    capture alike predicts best. Training data only: no held-out capture is needed."""
    t, z = np.asarray(t, np.float64), np.asarray(z, np.float64).reshape(len(t), -1)
    density = np.exp(-0.5 * ((z[:, None, :] - z[None, :, :]) ** 2).sum(-1) / bandwidth ** 2)
    best, best_ll = None, -np.inf
    for width in (None, *widths):  # None first: ties keep the plain marginal
        w = np.ones((len(t), len(t))) if width is None else np.exp(-0.5 * ((t[:, None] - t[None, :]) / width) ** 2)
        np.fill_diagonal(w, 0.0)
        p = (w * density).sum(1) / np.maximum(w.sum(1), 1e-300)
        ll = float(np.log(np.maximum(p, 1e-300)).sum())
        if ll > best_ll + 1e-9:
            best, best_ll = width, ll
    return best


def _label_features(labels: torch.Tensor, periodic: torch.Tensor) -> torch.Tensor:
    """Periodic dims as (sin, cos) of 2 pi x, linear dims as x: the white-balance network's input."""
    ang = 2 * math.pi * labels
    return torch.cat([torch.where(periodic, torch.sin(ang), labels), torch.cos(ang)[periodic]], dim=-1)


class SplatModel(nn.Module):
    """Reflectance x shading Gaussians + white balance + exposure. See the module docstring."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        r_spec = LabelSpec.from_dict(config.reflectance_labels)
        s_spec = LabelSpec.from_dict(config.shading_labels)
        self.reflectance = GaussianSet(config.n_reflectance, 3, r_spec, GaussianOptions(**config.reflectance_options))
        self.shading = GaussianSet(config.n_shading, config.shading_channels, s_spec,
                                   GaussianOptions(**config.shading_options))
        n_feat = s_spec.dim + sum(s_spec.periodic)
        with torch.random.fork_rng(devices=[]):  # the same model for the same config, every run
            torch.manual_seed(0)
            self.wb_hidden = nn.Linear(n_feat, config.wb_hidden)
            self.wb_out = nn.Linear(config.wb_hidden, 3)
            self.exposure_out = nn.Linear(config.exposure_dim, 1)
        nn.init.zeros_(self.wb_out.weight)  # L_wb starts at exactly 1
        nn.init.zeros_(self.wb_out.bias)
        g = torch.Generator().manual_seed(0)
        self.exposure_embedding = nn.Parameter(0.1 * torch.randn(config.n_images, config.exposure_dim, generator=g))
        nn.init.zeros_(self.exposure_out.weight)  # L_exp starts at exactly 1
        nn.init.zeros_(self.exposure_out.bias)
        self.config.latent_labels = tuple(config.latent_labels)
        unknown = [n for n in self.config.latent_labels if n not in s_spec.names]
        if unknown:
            raise ValueError(f"latent labels {unknown} are not shading labels {list(s_spec.names)}")
        self.latent_dims = [s_spec.names.index(n) for n in self.config.latent_labels]
        # Logits of the per-capture latent labels (normalised values in (0, 1)); set by training. None
        # without latent labels, so models saved before them load unchanged.
        self.latent_raw = (nn.Parameter(torch.zeros(config.n_images, len(self.latent_dims))) if self.latent_dims
                           else None)
        if self.latent_dims:  # the training captures' t, for the seasonal marginal
            self.register_buffer("latent_t", torch.zeros(config.n_images))

    @property
    def canvas_size(self) -> tuple[int, int]:
        return self.config.canvas_height, self.config.canvas_width

    def output_size(self, long_side: int | None) -> tuple[int, int, float]:
        """(height, width, scale) of a render whose longer side is ``long_side`` px (None: the canvas)."""
        h0, w0 = self.canvas_size
        if long_side is None:
            return h0, w0, 1.0
        scale = long_side / max(h0, w0)
        return max(1, round(h0 * scale)), max(1, round(w0 * scale)), scale

    def white_balance(self, shading_labels: torch.Tensor) -> torch.Tensor:
        feat = _label_features(shading_labels, self.shading.periodic)
        return torch.exp(self.wb_out(torch.tanh(self.wb_hidden(feat))))

    def exposure(self, image_index: int | None) -> torch.Tensor:
        emb = self.exposure_embedding.mean(0) if image_index is None else self.exposure_embedding[image_index]
        return torch.exp(self.exposure_out(emb))[0]

    def latent_values(self) -> torch.Tensor:
        """The training captures' latent labels, normalised, ``(n_images, L)`` in (0, 1).

        A label no record holds (cloud cover without a weather station, the usual case for old photos) is
        a free variable per capture, as NeRF in the Wild's appearance codes: each capture's weather goes
        there instead of into the labels the model is asked about, and a render that does not know it
        averages over the captures' values (``render``), the expected image over the weather seen.
        """
        return torch.sigmoid(self.latent_raw)

    def _latent_support(self, t: float | None = None) -> torch.Tensor:
        """At most ``latent_samples`` rows of ``latent_values`` at evenly spaced quantiles of their
        distribution: every capture alike, or (``latent_season_width`` and ``t`` given) weighted by a
        Gaussian in t around ``t``, the weather of that season."""
        values = self.latent_values().detach()
        k = min(self.config.latent_samples, len(values))
        order = torch.argsort(values[:, 0])
        width = self.config.latent_season_width
        if width is None or t is None:
            return values[order[((torch.arange(k) + 0.5) * len(values) / k).long()]]
        w = torch.exp(-0.5 * ((self.latent_t.cpu() - t) / width) ** 2)[order]
        cum = torch.cumsum(w, 0) / w.sum().clamp(min=1e-12)
        at = torch.searchsorted(cum, (torch.arange(k, dtype=cum.dtype) + 0.5) / k).clamp(max=len(values) - 1)
        return values[order[at]]

    def render(self, reflectance_labels, shading_labels, long_side: int | None = None,
               image_index: int | None = None, min_weight: float = 0.0,
               method: str = "auto", reflectance_rate: bool = False) -> dict[str, torch.Tensor]:
        """Render at one label vector; a latent label given as NaN is averaged over (``latent_values``).

        Parameters
        ----------
        reflectance_labels, shading_labels : array-like
            Normalised label vectors (see ``ptl_core.splat.data.normalise_labels``).
        long_side : int, optional
            Output size (longer side, px); the canvas size if None.
        image_index : int, optional
            A training image's exposure embedding; None uses the mean embedding (render time).
        reflectance_rate : bool
            Also return ``reflectance_rate`` (3, H, W): dR/dt, the reflectance's derivative along capture
            time (label 0), from the same rasterisation as R (the training loss's temporal prior uses it).

        Returns
        -------
        dict with ``image`` (3, H, W), ``reflectance`` (3, H, W), ``shading`` (C, H, W) in linear light (C the
        model's ``shading_channels``, 1 by default).
        """
        dev = self.reflectance.means.device
        lr = torch.as_tensor(reflectance_labels, dtype=torch.float32, device=dev).reshape(-1)
        ls = torch.as_tensor(shading_labels, dtype=torch.float32, device=dev).reshape(-1)
        unknown = [d for d in self.latent_dims if torch.isnan(ls[d])]
        if unknown:
            renders = []
            for row in self._latent_support(float(lr[0])).to(dev):  # reflectance label 0 is t
                filled = ls.clone()
                filled[self.latent_dims] = torch.where(torch.isnan(ls[self.latent_dims]), row, ls[self.latent_dims])
                renders.append(self.render(lr, filled, long_side, image_index, min_weight, method, reflectance_rate))
            return {k: torch.stack([r[k] for r in renders]).mean(0) for k in renders[0]}
        h, w, scale = self.output_size(long_side)
        refl = self.reflectance.render(lr, h, w, scale, min_weight, method,
                                       derivative_dim=0 if reflectance_rate else None)
        out = {}
        if reflectance_rate:
            refl, out["reflectance_rate"] = refl[:3], refl[3:]
        log_shading = self.shading.render(ls, h, w, scale, min_weight, method)
        shading = torch.exp(log_shading.clamp(-8.0, 4.0))
        gain = self.white_balance(ls)[:, None, None] * self.exposure(image_index)
        return {"image": refl * shading * gain, "reflectance": refl, "shading": shading, **out}

    def config_dict(self) -> dict:
        return asdict(self.config)


MODEL_FORMAT = "ptl-splat-model"
MODEL_VERSION = 1


class ModelFileError(ValueError):
    """A model file is unreadable, from another version or from another project."""


def model_payload(model: SplatModel, project_id: str | None = None, extra: dict | None = None) -> dict:
    """What ``save_model`` writes: format, version, config (with current counts), state, project id."""
    model.config.n_reflectance = model.reflectance.count
    model.config.n_shading = model.shading.count
    return {"format": MODEL_FORMAT, "version": MODEL_VERSION, "project_id": project_id,
            "config": model.config_dict(), "state": {k: v.detach().cpu() for k, v in model.state_dict().items()},
            **(extra or {})}


def model_from_payload(payload: dict, source: str, project_id: str | None = None) -> SplatModel:
    """Rebuild a model from ``model_payload`` output; clear errors for foreign or stale files."""
    if not isinstance(payload, dict) or payload.get("format") != MODEL_FORMAT:
        raise ModelFileError(f"{source}: not a pocket-timelapse splat model")
    if payload.get("version") != MODEL_VERSION:
        raise ModelFileError(f"{source}: splat model version {payload.get('version')}, this build reads "
                             f"version {MODEL_VERSION}; retrain with `ptl splat train`")
    if project_id is not None and payload.get("project_id") not in (None, project_id):
        raise ModelFileError(f"{source}: model was trained on another project ({payload.get('project_id')}), "
                             f"not this one ({project_id})")
    model = SplatModel(ModelConfig(**payload["config"]))
    model.load_state_dict(payload["state"])
    return model


def save_model(model: SplatModel, path, project_id: str | None = None) -> None:
    """Save atomically (torch.save of plain tensors and dicts)."""
    from ptl_core.project import atomic_path

    with atomic_path(path) as tmp:
        torch.save(model_payload(model, project_id), tmp)


def load_model(path, project_id: str | None = None, device: str = "cpu") -> SplatModel:
    """Load a model saved by ``save_model``; ``project_id`` (if given) must match the one it was saved with."""
    try:
        payload = torch.load(path, map_location=device, weights_only=True)
    except FileNotFoundError:
        raise ModelFileError(f"{path}: model file not found; run `ptl splat train` first") from None
    except Exception as exc:
        raise ModelFileError(f"{path}: cannot read model ({exc.__class__.__name__}: {exc})") from exc
    return model_from_payload(payload, str(path), project_id).to(device)
