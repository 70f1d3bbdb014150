"""Compute the labels of every image: sun azimuth/altitude (pvlib), local day of year and time of day,
their periodic encodings, normalised capture time, and cloud cover per session (meteostat hourly `cldc`,
cached in the project's weather/ folder; offline it is detected in seconds and cloud cover is left empty).

Images without GPS take their session's position, else the catalog's, else --lat/--lon.
Writes labels.parquet; user labels (user_labels.parquet) are never touched.
"""

from __future__ import annotations

import argparse

from ..labels import LabelOptions, WeatherOptions, label_project
from ._checks import latitude, longitude, positive_int


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("project_dir", metavar="PROJECT_DIR")
    p.add_argument("--lat", type=latitude, default=None, help="latitude for photos without GPS (-90..90)")
    p.add_argument("--lon", type=longitude, default=None, help="longitude for photos without GPS (-180..180)")
    p.add_argument("--weather-file", default=None, metavar="FILE",
                   help="local meteostat-format hourly CSV (year,month,day,hour,...,cldc) instead of the network; "
                        "remembered in project.json for later runs")
    p.add_argument("--offline", action="store_true", help="do not try the network for weather")
    p.add_argument("--stations", type=positive_int, default=WeatherOptions.stations,
                   help="nearest stations to try (default %(default)s)")


def run(args: argparse.Namespace) -> int:
    if (args.lat is None) != (args.lon is None):
        raise ValueError("give both --lat and --lon, or neither")
    opts = LabelOptions(lat=args.lat, lon=args.lon,
                        weather=WeatherOptions(weather_file=args.weather_file, offline=args.offline,
                                               stations=args.stations))
    print(label_project(args.project_dir, opts).summary())
    return 0
