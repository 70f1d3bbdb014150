// The colour maps of every widget: packed 0xAABBGGRR words (the byte order of ImageData on little-endian
// machines) for canvas plots, CSS strings for legends and one GLSL function for WebGL, all from one table,
// so the explorer's points, the graph's nodes and both legends give a value the same colour.

type RGB = [number, number, number];

// viridis (matplotlib's; van der Walt & Smith, CC0) at t = k / 32, sRGB 0-255. Linear interpolation between
// these stops stays within 2/255 of matplotlib's 256-entry table (tests/test_widgets_colors.py checks).
export const VIRIDIS_STOPS: readonly RGB[] = [
  [68, 1, 84], [71, 13, 96], [72, 24, 106], [72, 35, 116], [71, 45, 123], [69, 55, 129],
  [66, 64, 134], [62, 73, 137], [59, 82, 139], [55, 91, 141], [51, 99, 141], [47, 107, 142],
  [44, 114, 142], [41, 122, 142], [38, 130, 142], [35, 137, 142], [33, 145, 140], [31, 151, 139],
  [31, 159, 136], [33, 166, 133], [39, 173, 129], [49, 181, 123], [61, 188, 116], [76, 194, 108],
  [92, 200, 99], [110, 206, 88], [129, 211, 77], [149, 216, 64], [170, 220, 50], [192, 223, 37],
  [213, 226, 26], [234, 229, 26], [253, 231, 37],
];

// Tableau 10, for categories
export const CATEGORY_RGB: RGB[] = [
  [31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
  [140, 86, 75], [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207],
];

export const MISSING_RGB: RGB = [190, 190, 190];
export const FADED_RGB: RGB = [222, 222, 222];

export function pack(r: number, g: number, b: number, a = 255): number {
  return ((a << 24) | (b << 16) | (g << 8) | r) >>> 0;
}

export function css([r, g, b]: RGB): string {
  return `rgb(${r},${g},${b})`;
}

/** Viridis at t in [0, 1] (clamped), 0-255 floats: linear between the stops, as the GLSL `viridis` is. */
export function viridisRgb(t: number): RGB {
  const n = VIRIDIS_STOPS.length - 1;
  const x = Math.min(Math.max(Number.isFinite(t) ? t : 0, 0), 1) * n;
  const k = Math.min(Math.floor(x), n - 1);
  const f = x - k;
  const a = VIRIDIS_STOPS[k], b = VIRIDIS_STOPS[k + 1];
  return [a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), a[2] + f * (b[2] - a[2])];
}

/** 256 packed entries of viridis, for colouring many points by index `round(t * 255)`. */
export const VIRIDIS: Uint32Array = Uint32Array.from({ length: 256 }, (_, i) => {
  const [r, g, b] = viridisRgb(i / 255);
  return pack(Math.round(r), Math.round(g), Math.round(b));
});

export function viridisCss(t: number): string {
  return css(viridisRgb(t).map(Math.round) as RGB);
}

/** A CSS `linear-gradient` through every stop, for the colour-ramp legends. */
export function viridisGradient(direction = "to right"): string {
  const n = VIRIDIS_STOPS.length - 1;
  const stops = VIRIDIS_STOPS.map((c, k) => `${css(c)} ${((100 * k) / n).toFixed(2)}%`);
  return `linear-gradient(${direction},${stops.join(",")})`;
}

/** `vec3 viridis(float t)` (0-1 RGB, t clamped) over the same stops and interpolation, for shaders. */
export const VIRIDIS_GLSL = `
vec3 viridis(float t) {
  const vec3 c[${VIRIDIS_STOPS.length}] = vec3[${VIRIDIS_STOPS.length}](${VIRIDIS_STOPS.map((c) => `vec3(${c.map((v) => (v / 255).toFixed(6)).join(",")})`).join(",")});
  float x = clamp(t, 0.0, 1.0) * ${(VIRIDIS_STOPS.length - 1).toFixed(1)};
  int i = int(min(floor(x), ${(VIRIDIS_STOPS.length - 2).toFixed(1)}));
  return mix(c[i], c[i + 1], x - float(i));
}`;

export function categoryRgb(code: number): RGB {
  return code < 0 ? MISSING_RGB : CATEGORY_RGB[code % CATEGORY_RGB.length];
}
