"""The synthetic place: a street scene painted on the canvas, with a height field, and its renderer.

The canvas is the reference camera's image plane (see ``camera``). On it lies a 2.5-D street: sky, distant
hills, a row of facades (brick and plaster textures, windows, balconies, posters cut from the photos that ship
with scikit-image), trees, street lamps, a pavement, a road with manhole covers and parked cars, and a park
with footpaths, benches and flower beds. Every pixel has a reflectance (linear RGB) and a height out of the
picture plane (``relief``, pixels); facades, trees, lamps, benches and cars stand out.

Light (all in linear units, one grey channel; ``image = reflectance * shading``):

- the sun direction comes from its azimuth and altitude relative to the view direction; facades get
  Lambertian light on the normals of the height field, the ground gets ``sin(altitude)``;
- cast shadows: from every pixel march towards the sun, projected in the image plane, over the height field;
  a pixel is in shadow where the height field rises above the ray. Facades march along the sun's direction in
  the picture plane, the ground along the sun's horizontal direction (foreshortened), so evening shadows of the
  buildings fall across the street and morning light rakes the facades;
- clouds dim the sun, raise the ambient share and soften (blur) the shadows; the sky shows drifting clouds;
- below the horizon only a faint ambient light remains; street lamps and some windows light up;
- vegetation changes colour with the season and flower beds bloom from spring to autumn, snow days whiten
  the ground, the trees and the car roofs, a building rises floor by floor over the capture period (when
  ``construction`` is on), and cars park and leave every few hours (when ``parked_cars`` is on).

The renderer is deterministic: ``Scene.render(time, sun_azimuth, sun_altitude, cloud_cover)`` depends only on
its arguments and the scene (built from the config's seed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import pandas as pd

from .config import SynthConfig
from .schedule import period
from .shadows import cast_shadow
from .textures import fbm, gray_texture, photo, season_colour, tile

# horizontal projection of the ground plane: relief pixels per pixel of ground in the image
GROUND_SLOPE = 1.0
NIGHT_FLOOR = 0.0015
CONSTRUCTION_FLOORS = 8
CLOUD_SCALE = 4
# longest cast shadow, in canvas pixels at 480 rows (longer ones, of a sun near the horizon, are cut)
SHADOW_REACH = 300


def smoothstep(e0: float, e1: float, x):
    t = np.clip((np.asarray(x, dtype=np.float64) - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


@dataclass
class _Rect:
    x0: int
    y0: int
    x1: int
    y1: int

    def clip(self, w: int, h: int) -> _Rect:
        return _Rect(max(0, self.x0), max(0, self.y0), min(w, self.x1), min(h, self.y1))

    @property
    def empty(self) -> bool:
        return self.x1 <= self.x0 or self.y1 <= self.y0


@dataclass
class Scene:
    """The synthetic place on its canvas, and its renderer.

    Attributes
    ----------
    config : SynthConfig
        The options it was built from.
    canvas_size : (int, int)
        Canvas (width, height) in pixels.
    H_ref : ndarray
        3x3 homography from reference-image pixels to canvas pixels (a translation).
    K : ndarray
        3x3 camera matrix of every photo (OpenCV pixel-centre convention).
    k1 : float
        Radial distortion of the photos (0 = none).
    snow_days : list of str
        Local dates (YYYY-MM-DD) with snow on the ground.

    Notes
    -----
    ``y_ground`` (the canvas row where the facades meet the pavement) and ``reference_window`` (the canvas
    rows/columns of the reference view) locate the scene's parts for scoring.
    """

    config: SynthConfig
    canvas_size: tuple[int, int]
    H_ref: np.ndarray
    K: np.ndarray
    k1: float = 0.0
    snow_days: list[str] = field(default_factory=list)

    def __post_init__(self):
        self.H_ref = np.asarray(self.H_ref, dtype=np.float64)
        self.K = np.asarray(self.K, dtype=np.float64)
        self.canvas_size = (int(self.canvas_size[0]), int(self.canvas_size[1]))
        self._snow = set(self.snow_days)
        self._build()

    # -- layout ---------------------------------------------------------------------------------------
    def _build(self) -> None:
        cfg = self.config
        W, H = self.canvas_size
        rng = np.random.default_rng([cfg.seed, 3])
        s = cfg.height / 480.0
        self.scale = s
        tx, ty = self.H_ref[0, 2], self.H_ref[1, 2]
        ref_w, ref_h = cfg.width, cfg.height
        y_ground = int(round(ty + 0.72 * ref_h))
        self.y_ground = y_ground

        refl = np.zeros((H, W, 3), np.float32)
        relief = np.zeros((H, W), np.float32)
        sky = np.zeros((H, W), np.float32)
        ground = np.zeros((H, W), np.float32)
        glow = np.zeros((H, W), np.float32)

        brick = gray_texture("brick", 0.5 * s)
        gravel = gray_texture("gravel", 0.6 * s)
        grass = gray_texture("grass", 0.5 * s)
        plaster = 0.85 + 0.15 * gray_texture("gravel", 1.2 * s)

        # sky: everything above the far hills; its colour is drawn at render time
        ys = np.arange(H, dtype=np.float32)[:, None]
        hills = (y_ground - (0.10 + 0.06 * fbm(1, W, rng, 200 * s)[0]) * ref_h).astype(np.float32)
        sky[:] = (ys < hills[None, :]).astype(np.float32)
        far = (~sky.astype(bool)) & (ys < y_ground)
        haze = np.array([0.20, 0.24, 0.28], np.float32)
        refl[far] = (haze[None, :] * (0.8 + 0.2 * tile(gravel, H, W, rng)[far])[:, None])
        self.sky_gradient = np.clip((ys - (ty - 0.3 * ref_h)) / (hills.mean() - (ty - 0.3 * ref_h)), 0, 1)

        # facades: a row of buildings across the whole canvas, with one gap kept for the construction site
        site_w = int(0.2 * ref_w)
        site_x0 = int(tx + 0.56 * ref_w)
        self.site = _Rect(site_x0, int(y_ground - CONSTRUCTION_FLOORS * 0.065 * ref_h), site_x0 + site_w, y_ground)
        photos = ["astronaut", "coffee", "chelsea", "rocket", "cat", "immunohistochemistry", "hubble_deep_field",
                  "colorwheel", "retina"]
        signs = ["text", "page", "camera", "coins", "clock", "moon"]
        rng.shuffle(photos)
        rng.shuffle(signs)
        x = int(-rng.uniform(0, 0.2) * ref_w)
        n_building = 0
        while x < W:
            bw = int(rng.uniform(0.16, 0.36) * ref_w)
            if cfg.construction and x < self.site.x1 and x + bw > self.site.x0:
                # leave the site free: this building ends where the site begins
                bw = self.site.x0 - x
                if bw < 0.06 * ref_w:
                    x = self.site.x1 + int(rng.uniform(0, 0.03) * ref_w)
                    continue
            top = int(y_ground - rng.uniform(0.42, 0.8) * ref_h)
            r = _Rect(x, top, x + bw, y_ground).clip(W, H)
            if not r.empty:
                self._facade(refl, relief, sky, glow, r, rng, brick, plaster, photos, signs, n_building, s)
                n_building += 1
            gap = int(rng.uniform(0.0, 0.05) * ref_w) if rng.random() < 0.4 else 0
            x = x + bw + gap
            if cfg.construction and self.site.x0 <= x < self.site.x1:
                x = self.site.x1

        # ground: pavement, kerb, road with lane markings, grass verge
        g = _Rect(0, y_ground, W, H).clip(W, H)
        ground[g.y0:g.y1] = 1.0
        rows = np.arange(g.y0, g.y1)
        depth = (rows - y_ground) / ref_h  # 0 at the facades, growing towards the camera
        pav = depth < 0.07
        kerb = (depth >= 0.07) & (depth < 0.08)
        road = (depth >= 0.08) & (depth < 0.2)
        verge = depth >= 0.2
        tex = tile(gravel, g.y1 - g.y0, W, rng)
        base = np.zeros((g.y1 - g.y0, W, 3), np.float32)
        base[pav] = [0.30, 0.28, 0.25]
        base[kerb] = [0.45, 0.45, 0.43]
        base[road] = [0.07, 0.07, 0.075]
        base[verge] = [0.22, 0.20, 0.16]
        base *= (0.75 + 0.25 * tex)[..., None]
        # paving joints and lane markings give the ground features
        xs = np.arange(W)
        joint = (np.mod(xs, int(24 * s) + 2) < max(1, int(1.5 * s)))
        base[np.ix_(pav, joint)] *= 0.55
        lane_rows = (depth >= 0.135) & (depth < 0.143)
        dash = np.mod(xs + int(rng.integers(0, 100)), int(70 * s) + 2) < int(38 * s)
        base[np.ix_(lane_rows, dash)] = [0.7, 0.7, 0.66]
        refl[g.y0:g.y1] = base
        relief[g.y0:g.y1][kerb] = 3 * s
        self.verge = np.zeros((H, W), bool)
        self.verge[g.y0:g.y1][verge] = True
        self.verge_tex = (0.55 + 0.45 * tile(grass, H, W, rng)).astype(np.float32)
        self._park(refl, relief, g, depth, rng, s)

        # street lamps along the pavement: poles by day, light pools by night
        lamp_field = np.zeros((H, W), np.float32)
        spacing = 0.45 * ref_w
        lx = float(rng.uniform(0, spacing))
        yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
        while lx < W:
            px = int(lx)
            foot = int(y_ground + 0.05 * ref_h)
            head = int(foot - 0.3 * ref_h)
            pw = max(2, int(3 * s))
            pole = _Rect(px - pw // 2, head, px + pw - pw // 2, foot).clip(W, H)
            if not pole.empty:
                refl[pole.y0:pole.y1, pole.x0:pole.x1] = [0.05, 0.055, 0.06]
                relief[pole.y0:pole.y1, pole.x0:pole.x1] = 110 * s
            sig = 55 * s
            box = _Rect(int(px - 4 * sig), int(head - 2 * sig), int(px + 4 * sig), int(foot + 3 * sig)).clip(W, H)
            if not box.empty:
                sl = (slice(box.y0, box.y1), slice(box.x0, box.x1))
                pool = np.exp(-(((xx[sl] - px) / (1.6 * sig)) ** 2 + ((yy[sl] - foot) / sig) ** 2) / 2)
                bulb = np.exp(-(((xx[sl] - px) ** 2 + (yy[sl] - head) ** 2) / (2 * (5 * s) ** 2)))
                lamp_field[sl] += 0.05 * pool + 3.0 * bulb
                hb = _Rect(px - int(7 * s), head - int(4 * s), px + int(7 * s), head + int(3 * s)).clip(W, H)
                if not hb.empty:
                    refl[hb.y0:hb.y1, hb.x0:hb.x1] = [0.8, 0.75, 0.6]
            lx += spacing * rng.uniform(0.8, 1.2)
        self.lamp_field = lamp_field + 0.5 * glow

        # trees in front of the facades (drawn at render time: their colour follows the season)
        tree_alpha = np.zeros((H, W), np.float32)
        tree_relief = np.zeros((H, W), np.float32)
        crown = np.zeros((H, W), np.float32)
        trunk_refl = np.zeros((H, W, 3), np.float32)
        leaf = tile(grass, H, W, rng)
        tx_pos = float(rng.uniform(0, 0.3 * ref_w))
        while tx_pos < W:
            r = float(rng.uniform(28, 48) * s)
            trunk_h = float(rng.uniform(0.5, 1.0) * r)
            cxp, cyp = tx_pos, y_ground - trunk_h - 0.8 * r
            tw = max(2, int(0.16 * r))
            tr = _Rect(int(cxp - tw / 2), int(cyp), int(cxp + tw / 2), y_ground).clip(W, H)
            if not tr.empty:
                tree_alpha[tr.y0:tr.y1, tr.x0:tr.x1] = 1.0
                trunk_refl[tr.y0:tr.y1, tr.x0:tr.x1] = [0.09, 0.06, 0.04]
                tree_relief[tr.y0:tr.y1, tr.x0:tr.x1] = 80 * s
            box = _Rect(int(cxp - 1.4 * r), int(cyp - 1.2 * r), int(cxp + 1.4 * r), int(cyp + 1.2 * r)).clip(W, H)
            if not box.empty:
                sl = (slice(box.y0, box.y1), slice(box.x0, box.x1))
                d2 = ((xx[sl] - cxp) / (1.25 * r)) ** 2 + ((yy[sl] - cyp) / r) ** 2
                # ragged outline: leaves poke out where the texture is bright
                inside = d2 < 0.75 + 0.35 * leaf[sl]
                tree_alpha[sl][inside] = 1.0
                crown[sl][inside] = 1.0
                dome = (80 + 25 * np.sqrt(np.clip(1 - d2, 0, 1))) * s
                tree_relief[sl] = np.where(inside, np.maximum(tree_relief[sl], dome), tree_relief[sl])
            tx_pos += float(rng.uniform(0.12, 0.3) * ref_w)
        self.tree_alpha, self.tree_relief, self.crown, self.trunk_refl = tree_alpha, tree_relief, crown, trunk_refl
        self.leaf_tex = (0.45 + 0.55 * leaf).astype(np.float32)
        # snow lies on the upper half of each crown: where the crown's upper neighbour is sky-ward
        shifted = np.zeros_like(crown)
        k = max(1, int(12 * s))
        shifted[k:] = crown[:-k]
        self.crown_top = (crown * (1 - shifted) + 0.35 * crown).clip(0, 1)

        # static layers, arranged so that a render only touches the rows that change
        self.ground_rows = slice(g.y0, g.y1)
        self.verge_g = np.where(self.verge[g.y0:g.y1], self.verge_tex[g.y0:g.y1], 0).astype(np.float32)
        refl[g.y0:g.y1][self.verge[g.y0:g.y1]] = 0.0  # the verge colour is added per render
        self.snow_cover_g = np.clip(0.75 + 0.25 * self.verge_tex[g.y0:g.y1], 0, 1).astype(np.float32)
        self.snow_tex_g = (0.9 + 0.1 * self.verge_tex[g.y0:g.y1]).astype(np.float32)
        rows_t = np.flatnonzero(tree_alpha.any(axis=1))
        self.tree_rows = slice(int(rows_t.min()), int(rows_t.max()) + 1) if rows_t.size else slice(0, 0)
        rows_s = np.flatnonzero(sky.any(axis=1))
        self.sky_rows = slice(0, int(rows_s.max()) + 1) if rows_s.size else slice(0, 0)
        self.refl0 = refl
        self.relief0 = np.maximum(relief, tree_relief)
        self.sky0 = (sky * (1 - tree_alpha)).astype(np.float32)
        self.ground = (ground * (1 - tree_alpha)).astype(np.float32)
        # clouds are smooth: kept at a quarter of the resolution and drifted there
        self.clouds = fbm(H // CLOUD_SCALE + 2, W // CLOUD_SCALE + 2, rng, 260 * s / CLOUD_SCALE)
        self.clouds2 = fbm(H // CLOUD_SCALE + 2, W // CLOUD_SCALE + 2, rng, 120 * s / CLOUD_SCALE)
        grad = self.sky_gradient[self.sky_rows][..., None]
        self.sky_blue = (np.array([0.10, 0.22, 0.62], np.float32) * (1 - grad)
                         + np.array([0.42, 0.52, 0.68], np.float32) * grad).astype(np.float32)
        self.sky_blue = np.broadcast_to(self.sky_blue, (self.sky_blue.shape[0], W, 3)).copy()
        self.max_relief = float(self.relief0.max())
        rows_r = np.flatnonzero((self.relief0 > 0).any(axis=1))
        top = int(rows_r.min()) if rows_r.size else y_ground
        if cfg.construction:
            top = min(top, max(0, self.site.y0))
        # rows where upright things stand: facades, trees, lamps and the parked cars at the kerb
        self.facade_rows = slice(max(0, top - 1), min(H, y_ground + int(0.14 * ref_h) + 1))
        rows_l = np.flatnonzero((self.lamp_field > 0).any(axis=1))
        self.lamp_rows = slice(int(rows_l.min()), int(rows_l.max()) + 1) if rows_l.size else slice(0, 0)
        self.site_visible = False
        if cfg.construction:
            self._site_layers(rng, brick, s)
            if self.site_visible:
                self.max_relief = max(self.max_relief, self.site_relief)

    def _park(self, refl, relief, g: _Rect, depth: np.ndarray, rng, s: float) -> None:
        """The verge is a small park: paved footpaths with benches, flower beds, and manhole covers."""
        rows = np.arange(g.y0, g.y1)
        # footpath: grey setts (the brick texture) with joints
        for lo, hi in ((0.34, 0.4), (0.66, 0.7)):
            self._footpath(refl, relief, rows[(depth >= lo) & (depth < hi)], rng, s)
        self._flower_beds(g, rng, s)
        self._manholes(refl, g, rng, s)

    def _footpath(self, refl, relief, pr: np.ndarray, rng, s: float) -> None:
        """A paved footpath across the park (rows ``pr``), with benches and bins along its far edge."""
        W, H = self.canvas_size
        ref_w = self.config.width
        if pr.size:
            sett = tile(gray_texture("brick", 0.35 * s), len(pr), W, rng)
            refl[pr] = np.array([0.34, 0.33, 0.31], np.float32) * (0.6 + 0.4 * sett)[..., None]
            self.verge[pr] = False
            # benches and bins along the far edge of the path
            bx = float(rng.uniform(0, 0.3 * ref_w))
            while bx < W:
                bw, bh = int(46 * s), int(14 * s)
                y1 = int(pr[0] + 2 * s)
                b = _Rect(int(bx), y1 - bh, int(bx) + bw, y1).clip(W, H)
                if not b.empty:
                    slat = (np.arange(b.y0, b.y1) // max(1, int(3 * s))) % 2 == 0
                    seat = np.where(slat[:, None, None], np.array([0.30, 0.17, 0.08], np.float32),
                                    np.array([0.12, 0.07, 0.04], np.float32))
                    refl[b.y0:b.y1, b.x0:b.x1] = seat
                    relief[b.y0:b.y1, b.x0:b.x1] = 14 * s
                    self.verge[b.y0:b.y1, b.x0:b.x1] = False
                cx = int(bx + bw + 20 * s)
                c = _Rect(cx, y1 - int(20 * s), cx + int(10 * s), y1).clip(W, H)
                if not c.empty:
                    refl[c.y0:c.y1, c.x0:c.x1] = [0.04, 0.16, 0.08]
                    relief[c.y0:c.y1, c.x0:c.x1] = 18 * s
                    self.verge[c.y0:c.y1, c.x0:c.x1] = False
                bx += float(rng.uniform(0.35, 0.6) * ref_w)

    def _flower_beds(self, g: _Rect, rng, s: float) -> None:
        """Flower beds in the verge: soil, and blossoms from spring to autumn (blended at render time)."""
        W, H = self.canvas_size
        ref_w, ref_h = self.config.width, self.config.height
        yy, xx = np.mgrid[0:H, 0:W]
        beds = np.zeros((H, W), bool)
        n_beds = max(3, int(W * max(0, H - g.y0) / (0.08 * ref_w * ref_h)))
        for _ in range(n_beds):
            cx = rng.uniform(0, W)
            cy = g.y0 + rng.uniform(0.22, max(0.3, (H - g.y0) / ref_h)) * ref_h
            rx, ry = rng.uniform(30, 70) * s, rng.uniform(8, 18) * s
            box = _Rect(int(cx - rx), int(cy - ry), int(cx + rx) + 1, int(cy + ry) + 1).clip(W, H)
            if box.empty:
                continue
            sl = (slice(box.y0, box.y1), slice(box.x0, box.x1))
            beds[sl] |= ((xx[sl] - cx) / rx) ** 2 + ((yy[sl] - cy) / ry) ** 2 < 1
        beds &= self.verge
        idx = np.flatnonzero(beds)
        self.bed_idx = idx
        soil_tex = tile(gray_texture("gravel", 0.4 * s), H, W, rng).ravel()[idx]
        self.bed_soil = (np.array([0.11, 0.07, 0.045], np.float32) * (0.7 + 0.3 * soil_tex)[:, None])
        # blossoms: clumps of a few pixels in one of four colours
        clump = max(1, int(round(3 * s)))
        blossom = rng.random((H // clump + 1, W // clump + 1)).astype(np.float32)
        blossom = np.repeat(np.repeat(blossom, clump, axis=0), clump, axis=1)[:H, :W].ravel()[idx]
        palette = np.array([[0.55, 0.05, 0.06], [0.7, 0.55, 0.05], [0.35, 0.1, 0.45], [0.75, 0.7, 0.65]],
                           np.float32)
        pick = np.minimum((blossom * 11).astype(int) % 4, 3)
        flower = (blossom > 0.45)
        self.bed_bloom = np.where(flower[:, None], palette[pick], self.bed_soil * 1.2 + [0.0, 0.05, 0.0])
        self.verge[beds] = False

    def _manholes(self, refl, g: _Rect, rng, s: float) -> None:
        """Manhole covers in the road: the coins photo makes a fine cast-iron pattern."""
        W, H = self.canvas_size
        ref_w, ref_h = self.config.width, self.config.height
        coins = gray_texture("coins", 0.12 * s)
        ch, cw = coins.shape
        for _ in range(max(1, int(W / (0.5 * ref_w)))):
            cx = int(rng.uniform(0, W - cw))
            cy = int(g.y0 + rng.uniform(0.15, 0.18) * ref_h)
            r = _Rect(cx, cy, cx + cw, cy + ch).clip(W, H)
            if r.empty:
                continue
            ys, xs = np.mgrid[r.y0:r.y1, r.x0:r.x1]
            disc = ((xs - cx - cw / 2) / (cw / 2)) ** 2 + ((ys - cy - ch / 2) / (ch / 2)) ** 2 < 1
            patch = refl[r.y0:r.y1, r.x0:r.x1]
            patch[disc] = (np.float32(0.12) * coins[: r.y1 - r.y0, : r.x1 - r.x0][disc])[:, None]

    def _parked_cars(self, time: pd.Timestamp) -> list[tuple[int, int, int, int, np.ndarray]]:
        """Cars parked along the kerb at ``time``: they come and go every few hours (transient objects)."""
        if not self.config.parked_cars:
            return []
        W, _ = self.canvas_size
        s = self.scale
        bucket = int((time - pd.Timestamp("2000-01-01", tz="UTC")).total_seconds() // (5 * 3600))
        rng = np.random.default_rng([self.config.seed, 7, bucket])
        length, height = int(110 * s), int(38 * s)
        y1 = int(self.y_ground + 0.125 * self.config.height)
        cars = []
        x = int(rng.uniform(0, length))
        colours = np.array([[0.5, 0.03, 0.03], [0.05, 0.08, 0.25], [0.55, 0.55, 0.55], [0.03, 0.03, 0.03],
                            [0.7, 0.7, 0.68], [0.08, 0.2, 0.1], [0.6, 0.4, 0.05]], np.float32)
        while x < W:
            if rng.random() < 0.45:
                cars.append((x, y1 - height, x + length, y1, colours[rng.integers(len(colours))]))
            x += length + int(rng.uniform(10, 60) * s)
        return cars

    def _facade(self, refl, relief, sky, glow, r: _Rect, rng, brick, plaster, photos, signs, n, s) -> None:
        """One building: textured wall, a grid of windows (some lit at night), balconies, a poster."""
        h, w = r.y1 - r.y0, r.x1 - r.x0
        sl = (slice(r.y0, r.y1), slice(r.x0, r.x1))
        if rng.random() < 0.45:
            col = np.array(rng.choice([[0.35, 0.14, 0.09], [0.42, 0.2, 0.12], [0.3, 0.16, 0.12]]), np.float32)
            tex = tile(brick, h, w, rng)
        else:
            col = np.array(rng.choice([[0.55, 0.5, 0.4], [0.45, 0.47, 0.5], [0.6, 0.52, 0.35], [0.5, 0.38, 0.32],
                                       [0.62, 0.6, 0.56]]), np.float32)
            tex = tile(plaster, h, w, rng)
        wall = col[None, None, :] * (0.7 + 0.3 * tex)[..., None]
        height = float(rng.uniform(30, 60) * s)
        rel = np.full((h, w), height, np.float32)
        floor_h = max(8, int(rng.uniform(0.06, 0.08) * self.config.height))
        cell_w = max(8, int(rng.uniform(0.045, 0.075) * self.config.width))
        win_w, win_h = int(cell_w * rng.uniform(0.45, 0.65)), int(floor_h * rng.uniform(0.45, 0.65))
        margin = int(0.5 * (w % cell_w)) + (cell_w - win_w) // 2
        glass = np.array([0.04, 0.05, 0.06], np.float32)
        frame = np.array([0.6, 0.6, 0.58], np.float32)
        balcony_row = rng.random() < 0.5
        ground_floor = h - int(1.3 * floor_h)
        fy = int(0.6 * floor_h)
        while fy + win_h < ground_floor:
            fx = margin
            while fx + win_w <= w - 2:
                y0, x0 = fy, fx
                fw = max(1, int(2 * s))
                wall[y0 - fw:y0 + win_h + fw, x0 - fw:x0 + win_w + fw] = frame
                shade = float(rng.uniform(0.6, 3.0))  # curtains and blinds make every window different
                wall[y0:y0 + win_h, x0:x0 + win_w] = glass * shade
                if rng.random() < 0.3:
                    wall[y0:y0 + win_h // 2, x0:x0 + win_w] = np.array(rng.uniform(0.2, 0.6, 3), np.float32)
                rel[y0:y0 + win_h, x0:x0 + win_w] = height - 5 * s
                if rng.random() < 0.22:
                    glow[r.y0 + y0:r.y0 + y0 + win_h, r.x0 + x0:r.x0 + x0 + win_w] = float(rng.uniform(3, 8))
                fx += cell_w
            if balcony_row:
                by = fy + win_h + int(2 * s)
                rel[by:by + int(4 * s) + 1] = height + 9 * s
                wall[by:by + int(4 * s) + 1] *= 1.25
            fy += floor_h
        # cornice casting a shadow line under the roof edge
        rel[: int(5 * s) + 1] = height + 6 * s
        # ground floor: a shop with a poster or a sign
        if photos and rng.random() < 0.8:
            name = photos[n % len(photos)]
            pw = int(min(w * 0.7, rng.uniform(0.12, 0.2) * self.config.width))
            poster = photo(name, pw)
            ph = min(poster.shape[0], h - ground_floor + int(0.6 * floor_h), h)
            py = max(0, h - ph - int(0.15 * floor_h))
            px = int(rng.uniform(0.05, 0.95) * max(1, w - pw))
            wall[py:py + ph, px:px + pw] = poster[:ph, : min(pw, w - px)]
            rel[py:py + ph, px:px + pw] = height + 2 * s
        if signs and rng.random() < 0.6:
            sign = photo(signs[n % len(signs)], int(min(w * 0.5, 0.1 * self.config.width)))
            sh = min(sign.shape[0], max(0, ground_floor - 4))
            sx = int(rng.uniform(0, max(1, w - sign.shape[1])))
            sy = max(0, ground_floor - sh - 2)
            wall[sy:sy + sh, sx:sx + sign.shape[1]] = sign[:sh, : w - sx]
        refl[sl] = wall
        relief[sl] = rel
        sky[sl] = 0.0

    def _site_layers(self, rng, brick, s) -> None:
        """The building that rises on the construction site: concrete floors with windows, scaffold on top."""
        W, H = self.canvas_size
        r = self.site.clip(W, H)
        if r.empty:
            return
        self.site_visible = True
        h, w = r.y1 - r.y0, r.x1 - r.x0
        floor_px = (self.site.y1 - self.site.y0) / CONSTRUCTION_FLOORS
        concrete = np.array([0.38, 0.37, 0.35], np.float32)[None, None, :] * (
            0.8 + 0.2 * tile(brick, h, w, rng))[..., None]
        done = concrete.copy()
        rows = np.arange(r.y0, r.y1)
        floor_of_row = np.floor((self.site.y1 - 1 - rows) / floor_px).astype(int)  # 0 = ground floor
        # finished floors: ribbon windows; the floor being built: scaffolding and safety netting
        for f in range(CONSTRUCTION_FLOORS):
            fr = np.flatnonzero(floor_of_row == f)
            if fr.size == 0:
                continue
            a, b = fr.min() + int(0.3 * len(fr)), fr.min() + int(0.75 * len(fr))
            cols = np.mod(np.arange(w), max(6, int(22 * s))) > max(2, int(5 * s))
            done[np.ix_(np.arange(a, b), np.flatnonzero(cols))] = [0.05, 0.07, 0.09]
        scaffold = concrete.copy()
        yy, xx = np.mgrid[0:h, 0:w]
        bar_w = max(1, int(2 * s))
        bars = (np.mod(xx, max(6, int(18 * s))) < bar_w) | (np.mod(yy, max(6, int(14 * s))) < bar_w)
        scaffold[bars] = [0.6, 0.3, 0.05]
        net = (np.mod(xx + yy, max(4, int(9 * s))) < 2) & ~bars
        scaffold[net] = scaffold[net] * 0.6 + 0.4 * np.array([0.1, 0.35, 0.15], np.float32)
        self.site_done, self.site_scaffold = done, scaffold
        self.site_floor_of_row = floor_of_row
        self.site_relief = float(50 * s)
        self.site_rect = r

    @property
    def reference_window(self) -> tuple[slice, slice]:
        """Rows and columns of the canvas that the reference view covers (``H_ref`` is a whole-pixel shift)."""
        x0, y0 = int(round(self.H_ref[0, 2])), int(round(self.H_ref[1, 2]))
        return slice(y0, y0 + self.config.height), slice(x0, x0 + self.config.width)

    # -- state of the place at a time -------------------------------------------------------------------
    def floors_built(self, time) -> int:
        """Floors of the construction-site building standing at ``time`` (0 before it starts)."""
        if not self.config.construction:
            return 0
        start, end = period(self.config)
        frac = (pd.Timestamp(time).tz_convert("UTC") - start.tz_convert("UTC")) / (end - start)
        return int(np.clip(np.floor((frac - 0.15) / 0.7 * CONSTRUCTION_FLOORS + 1e-9), 0, CONSTRUCTION_FLOORS))

    def is_snow_day(self, time) -> bool:
        """Whether snow lies on the ground at ``time`` (local date in ``snow_days``)."""
        return pd.Timestamp(time).tz_convert(self.config.tz).strftime("%Y-%m-%d") in self._snow

    def lights_on(self, sun_altitude: float) -> float:
        """Street lamps and windows: off by day, fading in through dusk (0..1)."""
        return float(smoothstep(2.0, -5.0, sun_altitude))

    def surfaces(self, time, cloud_cover: float) -> dict[str, np.ndarray]:
        """Reflectance, height field and masks at ``time``: season, snow, construction, sky clouds."""
        time = _as_utc(time)
        c = _cloud_fraction(cloud_cover)
        W, H = self.canvas_size
        refl = self.refl0.copy()
        relief = self.relief0.copy()
        sky = self.sky0.copy()
        local = time.tz_convert(self.config.tz)
        foliage = season_colour(local.day_of_year + local.hour / 24.0, self.config.lat < 0)
        snow = self.is_snow_day(time)
        snow_col = np.array([0.82, 0.84, 0.88], np.float32)

        floors = self.floors_built(time)
        if floors and self.site_visible:
            r = self.site_rect
            rows = self.site_floor_of_row < floors
            top = self.site_floor_of_row == floors - 1
            layer = np.where((top & (floors < CONSTRUCTION_FLOORS))[:, None, None], self.site_scaffold,
                             self.site_done)
            sub = refl[r.y0:r.y1, r.x0:r.x1]
            sub[rows] = layer[rows]
            relief[r.y0:r.y1, r.x0:r.x1][rows] = np.maximum(self.site_relief,
                                                            self.tree_relief[r.y0:r.y1, r.x0:r.x1][rows])
            sky[r.y0:r.y1, r.x0:r.x1][rows] = 0.0

        # ground: the grass verge follows the season (grass stays greener than trees); snow covers it all
        bloom = float(np.clip(np.sin(2 * np.pi * (local.day_of_year + (182.6 if self.config.lat < 0 else 0)
                                                  - 80) / 365.25) * 1.5, 0, 1))
        flat = refl.reshape(-1, 3)
        flat[self.bed_idx] = self.bed_soil * (1 - bloom) + self.bed_bloom * bloom
        g = refl[self.ground_rows]
        grass_col = 0.5 * foliage + 0.5 * np.array([0.07, 0.14, 0.04], np.float32)
        g += self.verge_g[..., None] * grass_col[None, None, :]
        if snow:
            cover = self.snow_cover_g[..., None]
            g *= 1 - cover
            g += (cover * self.snow_tex_g[..., None]) * snow_col[None, None, :]

        ground = self.ground
        cars = self._parked_cars(time)
        if cars:
            ground = ground.copy()
            for x0, y0, x1, y1, colour in cars:
                _draw_car(refl, relief, ground, x0, y0, x1, y1, colour, self.scale, snow)

        # trees over everything behind them (the site building included)
        tr = self.tree_rows
        a = self.tree_alpha[tr][..., None]
        crown_col = self.leaf_tex[tr][..., None] * foliage[None, None, :]
        if snow:
            t = (0.8 * self.crown_top[tr])[..., None]
            crown_col = crown_col * (1 - t) + snow_col[None, None, :] * t
        tree = np.where(self.crown[tr][..., None] > 0, crown_col, self.trunk_refl[tr])
        band = refl[tr]
        band *= 1 - a
        band += tree * a

        # the sky: blue with clouds drifting with the wind
        sr = self.sky_rows
        hours = (time - pd.Timestamp("2000-01-01", tz="UTC")).total_seconds() / 3600.0
        wq = self.clouds.shape[1]
        shift = int(hours * 40 * self.scale / CLOUD_SCALE) % wq
        u = 0.7 * np.roll(self.clouds, shift, axis=1) + 0.3 * np.roll(self.clouds2, (2 * shift) % wq, axis=1)
        t = np.clip((u - np.float32(1.0 - c)) / np.float32(0.15), 0, 1)
        cloudy_q = t * t * (3 - 2 * t)
        n_rows = sr.stop - sr.start
        if n_rows > 0:
            cloudy = cv2.resize(cloudy_q, (cloudy_q.shape[1] * CLOUD_SCALE, cloudy_q.shape[0] * CLOUD_SCALE),
                                interpolation=cv2.INTER_LINEAR)[sr, :W, None]
            grey = np.array([0.62, 0.63, 0.66], np.float32) * np.float32(1.0 - 0.35 * c)
            sky_refl = (grey - self.sky_blue) * cloudy
            sky_refl += self.sky_blue
            np.copyto(refl[sr], sky_refl, where=(sky[sr] > 0.5)[..., None])
        # what the height field depends on: the normals are cached under it
        relief_key = (floors if self.site_visible else 0, tuple(c[:4] for c in cars))
        return {"reflectance": refl, "relief": relief, "sky": sky, "ground": ground,
                "snow": np.float32(snow), "floors": floors if self.site_visible else 0, "relief_key": relief_key}

    # -- light -------------------------------------------------------------------------------------------
    def shading(self, surfaces: dict, sun_azimuth: float, sun_altitude: float, cloud_cover: float) -> np.ndarray:
        """Grey irradiance (HxW float32) on the surfaces for a sun position and cloud cover."""
        c = _cloud_fraction(cloud_cover)
        relief, sky, ground = surfaces["relief"], surfaces["sky"], surfaces["ground"]
        s = self.scale
        alt = float(sun_altitude)
        d = math.radians(float(sun_azimuth) - self.config.view_azimuth)
        a = math.radians(alt)
        # towards the sun in camera coordinates: x right, y down, z towards the camera
        # (plain floats: NumPy scalars would promote the float32 maps to float64)
        L = (math.sin(d) * math.cos(a), -math.sin(a), -math.cos(d) * math.cos(a))
        sun = 2.2 * (1 - 0.85 * c) * float(smoothstep(-1.0, 6.0, alt))
        ambient = (0.32 + 0.25 * c) * float(smoothstep(-7.0, 12.0, alt)) * (1 - 0.3 * c)

        # ambient everywhere; direct sun only where it can land: facade rows and ground rows
        shade = np.empty(relief.shape, np.float32)
        np.multiply(ground, np.float32(ambient * 0.2), out=shade)
        shade += np.float32(ambient * 0.8 + NIGHT_FLOOR)
        H = relief.shape[0]
        reach = int(SHADOW_REACH * s)
        soft = (0.8 + 9.0 * c) * s
        if sun > 1e-4 and L[2] > 0:
            fr = self.facade_rows
            nx, ny, nz = self._normals(relief, surfaces.get("relief_key", surfaces.get("floors", 0)))
            lam_f = nx[fr] * np.float32(L[0])
            lam_f += ny[fr] * np.float32(L[1])
            lam_f += nz[fr] * np.float32(L[2])
            np.maximum(lam_f, 0, out=lam_f)
            hyp = math.hypot(L[0], L[1])
            if hyp > 1e-3:
                lam_f *= 1 - cast_shadow(relief[fr], (L[0] / hyp, L[1] / hyp), L[2] / hyp, soft,
                                          self.max_relief, reach)
            lam_f *= 1 - ground[fr]
            shade[fr] += np.float32(sun) * lam_f
        if sun > 1e-4 and a > 0:
            y0 = self.y_ground
            top = max(0, y0 - reach)
            band = slice(top, min(H, y0 + reach))
            lit = 1 - cast_shadow(relief[band], (math.sin(d), -math.cos(d)), math.tan(a) * GROUND_SLOPE, soft,
                                   self.max_relief, reach)
            gr = slice(y0, H)
            direct_g = ground[gr] * np.float32(sun * math.sin(a))
            direct_g[: band.stop - y0] *= lit[y0 - top:]
            shade[gr] += direct_g
        on = self.lights_on(alt)
        if on > 0:
            lr = self.lamp_rows
            shade[lr] += np.float32(on) * self.lamp_field[lr]
        sky_lum = NIGHT_FLOOR + 1.3 * float(smoothstep(-10.0, 10.0, alt)) * (1 - 0.3 * c)
        sr = self.sky_rows
        np.copyto(shade[sr], np.float32(sky_lum), where=sky[sr] > 0.5)
        return shade[..., None]

    def _normals(self, relief: np.ndarray, key) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unit normals (x, y, z towards the camera) of the height field, cached under ``key``: what the height
        field depends on (construction stage and parked cars; keyed by the stage alone, cars of an earlier
        render were lit on later ones, and the result depended on what was rendered before)."""
        cache = self.__dict__.setdefault("_normal_cache", {})
        if key not in cache:
            gy, gx = np.gradient(relief)
            inv = 1.0 / np.sqrt(gx * gx + gy * gy + 1.0)
            cache[key] = ((-gx * inv).astype(np.float32), (-gy * inv).astype(np.float32),
                             inv.astype(np.float32))
            if len(cache) > 3:  # the stages come in time order in a run; keep memory bounded
                cache.pop(next(iter(cache)))
        return cache[key]

    def render(self, time, sun_azimuth: float, sun_altitude: float, cloud_cover: float) -> dict[str, np.ndarray]:
        """The clean canvas for a set of labels.

        Parameters
        ----------
        time : timestamp
            Capture time (tz-aware; naive means UTC): season, snow, construction progress, clouds.
        sun_azimuth, sun_altitude : float
            Sun position in degrees (azimuth clockwise from north, apparent altitude).
        cloud_cover : float
            Percent 0..100 (NaN is taken as 50).

        Returns
        -------
        dict with ``'image'`` and ``'reflectance'`` (HxWx3 float32, linear) and ``'shading'`` (HxWx1);
        ``image == reflectance * shading``.
        """
        surf = self.surfaces(time, cloud_cover)
        shading = self.shading(surf, sun_azimuth, sun_altitude, cloud_cover)
        refl = surf["reflectance"]
        return {"image": refl * shading, "reflectance": refl, "shading": shading}


def _draw_car(refl, relief, ground, x0: int, y0: int, x1: int, y1: int, colour: np.ndarray, s: float,
              snow: bool) -> None:
    """A side view of a small car: body, cabin with windows, wheels; it stands out of the ground plane."""
    H, W = relief.shape
    r = _Rect(x0, y0, x1, y1).clip(W, H)
    if r.empty:
        return
    ys, xs = np.mgrid[r.y0:r.y1, r.x0:r.x1].astype(np.float32)
    u = (xs - x0) / (x1 - x0)          # 0..1 along the car
    v = (ys - y0) / (y1 - y0)          # 0 at the roof, 1 at the road
    body = (v > 0.42) & (v < 0.85) & (u > 0.02) & (u < 0.98)
    cabin = (v >= 0.05) & (v <= 0.42) & (u > 0.22 + 0.12 * (0.42 - v)) & (u < 0.8 - 0.1 * (0.42 - v))
    window = cabin & (v > 0.12) & (np.abs(u - 0.5) > 0.015) & (u > 0.26) & (u < 0.76)
    wheel_r = 0.27 * (y1 - y0)
    wheels = np.zeros_like(body)
    for cu in (0.2, 0.8):
        wheels |= ((xs - (x0 + cu * (x1 - x0))) ** 2 + (ys - (y1 - wheel_r * 0.95)) ** 2) < wheel_r ** 2
    sub = refl[r.y0:r.y1, r.x0:r.x1]
    sub[body | cabin] = colour
    sub[window] = [0.05, 0.06, 0.08]
    if snow:
        sub[cabin & (v < 0.12)] = [0.8, 0.82, 0.86]
    lights = body & (v > 0.5) & (v < 0.6) & ((u < 0.05) | (u > 0.95))
    sub[lights] = [0.7, 0.6, 0.3]
    sub[wheels] = [0.02, 0.02, 0.02]
    car = body | cabin | wheels
    relief[r.y0:r.y1, r.x0:r.x1][car] = np.float32(45 * s)
    ground[r.y0:r.y1, r.x0:r.x1][car] = 0.0


def _as_utc(time) -> pd.Timestamp:
    t = pd.Timestamp(time)
    return t.tz_localize("UTC") if t.tzinfo is None else t.tz_convert("UTC")


def _cloud_fraction(cloud_cover: float) -> float:
    c = float(cloud_cover)
    return 0.5 if math.isnan(c) else float(np.clip(c / 100.0, 0.0, 1.0))
