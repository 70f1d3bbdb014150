"""Constants shared by splat modules that must not import each other.

``CUTOFF_Q`` defines each Gaussian's support: pixels with Mahalanobis distance squared ``q <= 9`` (3 sigma in
every direction), so a bounding-box renderer, a tiled one and a WebGL sprite agree (``raster``, the compiled
library, ``export``). ``WINDOW_HALF_WIDTHS`` are the size bins of the window rasterisers (px): a Gaussian is
evaluated on the smallest square window that holds its 3-sigma ellipse.

``LABEL_NORMALISATION`` maps each label to ``(divisor, periodic)``: a raw value (degrees, percent, ``t``)
becomes ``value / divisor``, then ``mod 1`` when periodic (``data``, ``export``); ``REFLECTANCE_LABELS`` and
``SHADING_LABELS`` are the default label vectors of the two Gaussian sets (``data``, ``options``).
"""

CUTOFF_Q = 9.0
WINDOW_HALF_WIDTHS = (2, 4, 8, 16, 32, 64, 128)

LABEL_NORMALISATION = {
    "t": (1.0, False),
    "sun_azimuth": (360.0, True),
    "sun_altitude": (90.0, False),
    "cloud_cover": (100.0, False),
    "day_of_year": (366.0, True),
    "time_of_day": (24.0, True),
}
REFLECTANCE_LABELS = ("t",)
SHADING_LABELS = ("t", "sun_azimuth", "sun_altitude", "cloud_cover")
