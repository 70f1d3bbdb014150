// Colour maps as packed 0xAABBGGRR words (the byte order of ImageData on little-endian machines).

// viridis, 9 control points (matplotlib), interpolated to 256 entries
const VIRIDIS_STOPS: [number, number, number][] = [
  [68, 1, 84], [71, 44, 122], [59, 81, 139], [44, 113, 142], [33, 144, 141],
  [39, 173, 129], [92, 200, 99], [170, 220, 50], [253, 231, 37],
];

// Tableau 10, for categories
export const CATEGORY_RGB: [number, number, number][] = [
  [31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
  [140, 86, 75], [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207],
];

export const MISSING_RGB: [number, number, number] = [190, 190, 190];
export const FADED_RGB: [number, number, number] = [222, 222, 222];

export function pack(r: number, g: number, b: number, a = 255): number {
  return ((a << 24) | (b << 16) | (g << 8) | r) >>> 0;
}

export function css([r, g, b]: [number, number, number]): string {
  return `rgb(${r},${g},${b})`;
}

function buildViridis(): Uint32Array {
  const lut = new Uint32Array(256);
  const n = VIRIDIS_STOPS.length - 1;
  for (let i = 0; i < 256; i++) {
    const t = (i / 255) * n;
    const k = Math.min(n - 1, Math.floor(t));
    const f = t - k;
    const a = VIRIDIS_STOPS[k], b = VIRIDIS_STOPS[k + 1];
    lut[i] = pack(
      Math.round(a[0] + f * (b[0] - a[0])),
      Math.round(a[1] + f * (b[1] - a[1])),
      Math.round(a[2] + f * (b[2] - a[2])),
    );
  }
  return lut;
}

export const VIRIDIS = buildViridis();

export function viridisCss(t: number): string {
  const w = VIRIDIS[Math.max(0, Math.min(255, Math.round(t * 255)))];
  return `rgb(${w & 255},${(w >>> 8) & 255},${(w >>> 16) & 255})`;
}

export function categoryRgb(code: number): [number, number, number] {
  return code < 0 ? MISSING_RGB : CATEGORY_RGB[code % CATEGORY_RGB.length];
}
