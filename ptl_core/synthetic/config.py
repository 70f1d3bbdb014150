"""Options of the synthetic pocket time-lapse and its named presets."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class SynthConfig:
    """Everything that shapes a synthetic data set; the same config and seed give the same bytes.

    Attributes
    ----------
    n_sessions : int
        Number of capture sessions (burst sessions included).
    width, height : int
        Photo size in pixels (landscape).
    seed : int
        Seed of every random choice (scene layout, schedule, poses, weather, noise).
    lat, lon, alt : float
        Site position (degrees, metres); written to EXIF GPS and used for the sun.
    tz : str
        IANA time zone of the site; EXIF times are local with their UTC offset.
    start : str
        First day of the capture period (local date, ISO).
    span_days : float
        Length of the capture period in days.
    secondaries : (int, int)
        Inclusive range of secondary photos per session.
    rotation_deg : (float, float)
        Range of a secondary's rotation away from its primary, degrees.
    jitter_deg : float
        Standard deviation of the hand jitter of a primary (yaw, pitch, roll), degrees.
    night_fraction : float
        Fraction of the ordinary sessions placed at night (sun below -8 degrees).
    snow_prob : float
        Probability that a winter day (Dec-Feb, Jun-Aug in the south) has snow on the ground.
    construction : bool
        Whether a building rises floor by floor over the period.
    exposure_swing_ev : (float, float)
        Range of the per-session auto-exposure error, in stops.
    mini_timelapse : int
        Number of burst sessions: one day with a session every ``burst_interval_min`` minutes. At most a fifth
        of the sessions; with ``span_days <= 1`` every session belongs to the burst.
    burst_interval_min : float
        Minutes between burst sessions.
    k1 : float
        Radial distortion of the lens (x_d = x_u (1 + k1 r_u^2) in focal-normalised coordinates); 0 = none.
    jpeg_quality : int
        JPEG quality of the written photos.
    focal_35mm : float
        35 mm-equivalent focal length of the phone's main camera.
    view_azimuth : float
        Compass direction (degrees clockwise from north) the reference view looks along.
    vignetting : float
        Relative light fall-off at the image corners (0 = none).
    noise : float
        Scale of the sensor noise (0 = none).
    parked_cars : bool
        Whether cars park along the kerb, coming and going every few hours (transient objects).
    """

    n_sessions: int = 60
    width: int = 640
    height: int = 480
    seed: int = 0
    lat: float = 47.3769
    lon: float = 8.5417
    alt: float = 408.0
    tz: str = "Europe/Zurich"
    start: str = "2025-03-01"
    span_days: float = 365.0
    secondaries: tuple[int, int] = (1, 4)
    rotation_deg: tuple[float, float] = (10.0, 30.0)
    jitter_deg: float = 2.0
    night_fraction: float = 0.1
    snow_prob: float = 0.15
    construction: bool = True
    exposure_swing_ev: tuple[float, float] = (-0.7, 0.7)
    mini_timelapse: int = 12
    burst_interval_min: float = 10.0
    k1: float = 0.0
    jpeg_quality: int = 90
    focal_35mm: float = 26.0
    view_azimuth: float = 200.0
    vignetting: float = 0.3
    noise: float = 1.0
    parked_cars: bool = True

    def __post_init__(self):
        problems = []
        if self.n_sessions < 1:
            problems.append(f"n_sessions must be >= 1 (got {self.n_sessions})")
        if self.width < 32 or self.height < 32:
            problems.append(f"image size {self.width}x{self.height} is too small (at least 32x32)")
        lo, hi = self.secondaries
        if not 0 <= lo <= hi:
            problems.append(f"secondaries range {self.secondaries} must be 0 <= low <= high")
        rlo, rhi = self.rotation_deg
        if not 0 <= rlo <= rhi <= 40:
            problems.append(f"rotation_deg {self.rotation_deg} must satisfy 0 <= low <= high <= 40")
        if not 0 <= self.night_fraction <= 1 or not 0 <= self.snow_prob <= 1:
            problems.append("night_fraction and snow_prob must lie in [0, 1]")
        if self.span_days <= 0:
            problems.append(f"span_days must be positive (got {self.span_days})")
        if not 1 <= self.jpeg_quality <= 100:
            problems.append(f"jpeg_quality must lie in 1..100 (got {self.jpeg_quality})")
        if self.mini_timelapse < 0:
            problems.append(f"mini_timelapse must be >= 0 (got {self.mini_timelapse})")
        if problems:
            raise ValueError("SynthConfig: " + "; ".join(problems))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> SynthConfig:
        """Inverse of ``to_dict`` (JSON turns tuples into lists); unknown keys are an error."""
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - set(names))
        if unknown:
            raise ValueError(f"SynthConfig: unknown options {unknown}")
        fixed = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
        return cls(**fixed)


PRESETS: dict[str, dict[str, Any]] = {
    # a year of mixed captures with one burst day
    "demo": {},
    # everything that makes registration and relighting hard
    "hard": dict(start="2024-11-15", span_days=200, night_fraction=0.3, snow_prob=0.5, construction=True,
                 exposure_swing_ev=(-2.0, 2.0), jitter_deg=4.0, rotation_deg=(15.0, 30.0), noise=2.0,
                 jpeg_quality=80),
    # one summer day, a primary every 10 minutes: the time-splatting benchmark
    "mini": dict(n_sessions=70, mini_timelapse=70, secondaries=(0, 0), start="2025-06-21", span_days=1,
                 night_fraction=0.0, snow_prob=0.0, construction=False),
    # the demo street at the paper's working size (long side 1024 px) over five years, for the scale
    # benchmark: `ptl synth OUT --preset scale --sessions 2900` is about 10,000 photos, written a session at a time
    "scale": dict(width=1024, height=768, span_days=5 * 365.0),
}


def preset(name: str, **overrides: Any) -> SynthConfig:
    """The named preset (``demo``, ``hard`` or ``mini``) with ``overrides`` applied."""
    if name not in PRESETS:
        raise ValueError(f"unknown synthetic preset {name!r} (choose from {', '.join(PRESETS)})")
    return SynthConfig(**{**PRESETS[name], **overrides})
