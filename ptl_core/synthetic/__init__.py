"""The synthetic pocket time-lapse: phone photos of one place over months, with exact ground truth.

Real multi-year hand-held captures with ground truth do not exist, so registration, stitching and time
splatting are tested against this generator. It paints a street scene with a height field on a canvas (the
reference camera's image plane), lights it with the real sun position (pvlib) for every capture time, moves
shadows, clouds, seasons, snow and a construction site through the period, photographs it from a hand-held
phone (pure rotations, auto exposure and white balance, vignetting, noise, JPEG, EXIF) and writes what it did.

Examples
--------
>>> from ptl_core import synthetic
>>> out = synthetic.generate("demo_data", "demo", n_sessions=8, width=320, height=240)  # doctest: +SKIP
>>> truth = synthetic.load_truth(out)                                                   # doctest: +SKIP
>>> scene = synthetic.load_scene(out)                                                   # doctest: +SKIP
>>> row = truth.iloc[0]                                                                 # doctest: +SKIP
>>> canvas = scene.render(row.time, row.sun_azimuth, row.sun_altitude, row.cloud_cover) # doctest: +SKIP

Modules: ``config`` (SynthConfig, presets), ``schedule`` (capture times, weather), ``camera`` (poses,
homographies, the image pipeline, EXIF), ``scene`` (the place and its renderer), ``textures`` (sample
photos, tiling, noise, foliage colour), ``shadows`` (cast shadows of a height field), ``generate`` (files).
"""

from .camera import undo_camera, vignetting_map
from .config import PRESETS, SynthConfig, preset
from .generate import (
                       GENERATOR_VERSION,
                       clean_view,
                       generate,
                       linear_photo,
                       load_scene,
                       load_truth,
                       plan,
                       truth_homography,
)
from .scene import Scene
from .textures import season_colour

__all__ = [
    "GENERATOR_VERSION", "PRESETS", "Scene", "SynthConfig", "clean_view", "generate", "linear_photo",
    "load_scene", "load_truth", "plan", "preset", "season_colour", "truth_homography", "undo_camera",
    "vignetting_map",
]
