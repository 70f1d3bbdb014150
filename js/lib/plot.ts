// Canvas helpers shared by the widgets: linear scales, axes, fast point rasterising into ImageData
// (one typed-array write per pixel, so 50k points cost a few milliseconds even without a GPU),
// and hit tests for brushing and lassoing. Colours come from the widget's theme (dom.ts readTheme).
import { type Theme, cssRgb } from "./dom";

const LIGHT: Theme = { bg: [255, 255, 255], fg: [34, 34, 34], fg2: [68, 68, 68], border: [153, 153, 153],
  faded: [222, 222, 222], dark: false };

export type Rect = { x: number; y: number; w: number; h: number };

export class Scale {
  constructor(public d0: number, public d1: number, public r0: number, public r1: number) {}
  map(v: number): number {
    return this.r0 + ((v - this.d0) / (this.d1 - this.d0 || 1)) * (this.r1 - this.r0);
  }
  invert(p: number): number {
    return this.d0 + ((p - this.r0) / (this.r1 - this.r0 || 1)) * (this.d1 - this.d0);
  }
}

/** Finite min and max of `values` (selected by `mask` if given); [0, 1] when there are none. */
export function extent(values: ArrayLike<number>): [number, number] {
  let lo = Infinity, hi = -Infinity;
  for (let i = 0; i < values.length; i++) {
    const v = values[i];
    if (v < lo) lo = v;
    if (v > hi) hi = v;
  }
  if (!Number.isFinite(lo) || !Number.isFinite(hi)) return [0, 1];
  if (lo === hi) return [lo - 0.5, hi + 0.5];
  return [lo, hi];
}

export function padded([lo, hi]: [number, number], frac = 0.04): [number, number] {
  const pad = (hi - lo) * frac;
  return [lo - pad, hi + pad];
}

/** About `count` round tick values between lo and hi. */
export function ticks(lo: number, hi: number, count = 5): number[] {
  const span = hi - lo;
  if (!(span > 0)) return [lo];
  const raw = span / count;
  const mag = Math.pow(10, Math.floor(Math.log10(raw)));
  const step = [1, 2, 2.5, 5, 10].map((m) => m * mag).find((s) => span / s <= count) ?? 10 * mag;
  const out: number[] = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) out.push(Number(v.toPrecision(12)));
  return out;
}

/** Tick values for a time axis in ms since the epoch: month or day boundaries. */
export function timeTicks(lo: number, hi: number, count = 5): number[] {
  const day = 86400e3;
  const spanDays = (hi - lo) / day;
  const out: number[] = [];
  if (spanDays > 60) {
    const d = new Date(lo);
    let y = d.getUTCFullYear(), m = d.getUTCMonth() + 1;
    const stepMonths = Math.max(1, Math.ceil(spanDays / 30 / count));
    for (let t = Date.UTC(y, m, 1); t <= hi; ) {
      out.push(t);
      m += stepMonths;
      y += Math.floor(m / 12);
      m %= 12;
      t = Date.UTC(y, m, 1);
    }
    return out;
  }
  const stepDays = Math.max(1, Math.ceil(spanDays / count));
  for (let t = Math.ceil(lo / day) * day; t <= hi; t += stepDays * day) out.push(t);
  return out;
}

export function formatTick(v: number, time: boolean, spanMs = 0): string {
  if (time) {
    const iso = new Date(v).toISOString();
    return spanMs > 60 * 86400e3 ? iso.slice(0, 7) : iso.slice(5, 10);
  }
  return Math.abs(v) >= 1000 ? v.toFixed(0) : String(Number(v.toPrecision(4)));
}

/** A canvas sized in CSS pixels with a backing store at the device pixel ratio. */
export function makeCanvas(width: number, height: number, className: string): HTMLCanvasElement {
  const c = document.createElement("canvas");
  const dpr = Math.min(2, window.devicePixelRatio || 1);
  c.width = Math.round(width * dpr);
  c.height = Math.round(height * dpr);
  c.style.width = `${width}px`;
  c.style.height = `${height}px`;
  c.className = className;
  return c;
}

export function context2d(c: HTMLCanvasElement): CanvasRenderingContext2D {
  const ctx = c.getContext("2d");
  if (!ctx) throw new Error("ptl widgets: this browser gives no 2D canvas context");
  const dpr = c.width / parseFloat(c.style.width || String(c.width));
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  return ctx;
}

export function drawAxes(
  ctx: CanvasRenderingContext2D, plot: Rect, xs: Scale, ys: Scale,
  xLabel: string, yLabel: string, xTime = false, yTime = false, theme: Theme = LIGHT,
): void {
  ctx.save();
  ctx.strokeStyle = cssRgb(theme.border);
  ctx.fillStyle = cssRgb(theme.fg2);
  ctx.lineWidth = 1;
  ctx.font = "10px sans-serif";
  ctx.strokeRect(plot.x - 0.5, plot.y - 0.5, plot.w + 1, plot.h + 1);
  // each tick inside the plot: its pixel position (on the pixel grid) and its label
  const eachTick = (sc: Scale, time: boolean, lo: number, len: number, mark: (p: number, label: string) => void) => {
    for (const t of time ? timeTicks(sc.d0, sc.d1, 4) : ticks(sc.d0, sc.d1, 5)) {
      const p = Math.round(sc.map(t)) + 0.5;
      if (p >= lo && p <= lo + len) mark(p, formatTick(t, time, sc.d1 - sc.d0));
    }
  };
  const tickLine = (x0: number, y0: number, x1: number, y1: number): void => {
    ctx.beginPath();
    ctx.moveTo(x0, y0);
    ctx.lineTo(x1, y1);
    ctx.stroke();
  };
  ctx.textAlign = "center";
  ctx.textBaseline = "top";
  eachTick(xs, xTime, plot.x, plot.w, (px, label) => {
    tickLine(px, plot.y + plot.h, px, plot.y + plot.h + 4);
    ctx.fillText(label, px, plot.y + plot.h + 5);
  });
  ctx.textAlign = "right";
  ctx.textBaseline = "middle";
  eachTick(ys, yTime, plot.y, plot.h, (py, label) => {
    tickLine(plot.x - 4, py, plot.x, py);
    ctx.fillText(label, plot.x - 6, py);
  });
  ctx.fillStyle = cssRgb(theme.fg);
  ctx.font = "11px sans-serif";
  ctx.textAlign = "center";
  ctx.textBaseline = "bottom";
  ctx.fillText(xLabel, plot.x + plot.w / 2, plot.y + plot.h + 30);
  ctx.translate(12, plot.y + plot.h / 2);
  ctx.rotate(-Math.PI / 2);
  ctx.textBaseline = "top";
  ctx.fillText(yLabel, 0, -10);
  ctx.restore();
}

/**
 * Rasterise points (CSS-pixel coordinates in px/py, NaN to skip) as squares of `size` device pixels
 * into `img`, in the order given by `order` (later ones on top).  Returns how many were drawn.
 */
export function rasterPoints(
  img: ImageData, dpr: number, px: Float32Array, py: Float32Array, colors: Uint32Array,
  order: Uint32Array | null, size: number, clip: Rect,
): number {
  const W = img.width, H = img.height;
  const buf = new Uint32Array(img.data.buffer);
  const x0 = Math.max(0, Math.floor(clip.x * dpr)), x1 = Math.min(W, Math.ceil((clip.x + clip.w) * dpr));
  const y0 = Math.max(0, Math.floor(clip.y * dpr)), y1 = Math.min(H, Math.ceil((clip.y + clip.h) * dpr));
  const half = size >> 1;
  const n = order ? order.length : px.length;
  let drawn = 0;
  for (let k = 0; k < n; k++) {
    const i = order ? order[k] : k;
    const fx = px[i], fy = py[i];
    if (fx !== fx || fy !== fy) continue; // NaN
    const cx = Math.round(fx * dpr) - half, cy = Math.round(fy * dpr) - half;
    const c = colors[i];
    let any = false;
    for (let y = Math.max(cy, y0); y < Math.min(cy + size, y1); y++) {
      const row = y * W;
      for (let x = Math.max(cx, x0); x < Math.min(cx + size, x1); x++) {
        buf[row + x] = c;
        any = true;
      }
    }
    if (any) drawn++;
  }
  return drawn;
}

/** Even-odd point-in-polygon test. */
export function inPolygon(x: number, y: number, poly: [number, number][]): boolean {
  let inside = false;
  for (let i = 0, j = poly.length - 1; i < poly.length; j = i++) {
    const [xi, yi] = poly[i], [xj, yj] = poly[j];
    if (yi > y !== yj > y && x < ((xj - xi) * (y - yi)) / (yj - yi) + xi) inside = !inside;
  }
  return inside;
}

/** Index of the point nearest to (x, y) within `radius` CSS pixels, or -1. */
export function nearest(px: Float32Array, py: Float32Array, x: number, y: number, radius: number): number {
  let best = -1, bestD = radius * radius;
  for (let i = 0; i < px.length; i++) {
    const dx = px[i] - x, dy = py[i] - y;
    const d = dx * dx + dy * dy;
    if (d <= bestD) {
      bestD = d;
      best = i;
    }
  }
  return best;
}
