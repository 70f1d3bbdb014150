// SampleExplorer: linked views of every sample (scatter plots and histograms) with brushing and
// lassoing in any view, colouring by any column, and hover thumbnails.  Points are rasterised into
// ImageData (no DOM node per point); the brush is drawn on an overlay canvas so dragging never
// redraws the points.  The selection (image ids) is the synced `selected_ids` bytes trait.
import type { AnyModel, RenderProps } from "@anywidget/types";
import { Column, PackedColumn, decodeColumns, decodeIds, encodeIds, formatValue } from "./lib/buffers";
import { MISSING_RGB, VIRIDIS, categoryRgb, css, pack, viridisGradient } from "./lib/colors";
import { type Theme, cssRgb, h, readTheme, watchTheme } from "./lib/dom";
import {
  Rect, Scale, context2d, drawAxes, extent, inPolygon, makeCanvas, nearest, padded, rasterPoints,
} from "./lib/plot";
import { ThumbClient } from "./lib/thumbs";

interface ExplorerModel {
  columns: Record<string, PackedColumn>;
  n: number;
  views: [string, string][];
  histograms: string[];
  color_by: string;
  histogram_notes: Record<string, string>;
  selected_ids: DataView;
  hover_columns: string[];
  panel_width: number;
  panel_height: number;
  point_size: number;
}

type Model = AnyModel<ExplorerModel>;

const MARGIN = { left: 48, right: 10, top: 16, bottom: 36 };

/** Everything the panels share: the data, the selection mask and the per-point colours. */
class State {
  cols = new Map<string, Column>();
  n = 0;
  ids = new Float64Array(0);
  index = new Map<number, number>();
  mask: Uint8Array = new Uint8Array(0);
  count = 0;
  colors = new Uint32Array(0); // colour of each point by `color_by`
  effective = new Uint32Array(0); // colours with the selection applied (unselected faded)
  order = new Uint32Array(0); // drawing order: unselected first, selected on top
  faded = pack(222, 222, 222); // unselected points, from the theme

  load(model: Model): void {
    this.cols = decodeColumns(model.get("columns"));
    this.n = model.get("n");
    const idc = this.cols.get("image_id");
    this.ids = idc && idc.kind === "num" ? Float64Array.from(idc.values) : new Float64Array(this.n);
    this.index = new Map();
    this.ids.forEach((id, i) => this.index.set(id, i));
    this.mask = new Uint8Array(this.n);
    this.count = 0;
  }

  setColors(name: string): void {
    const c = this.cols.get(name);
    const out = new Uint32Array(this.n);
    if (!c) out.fill(pack(31, 119, 180));
    else if (c.kind === "cat") {
      for (let i = 0; i < this.n; i++) out[i] = pack(...categoryRgb(c.codes[i]));
    } else {
      const [lo, hi] = extent(c.values);
      const missing = pack(...MISSING_RGB);
      for (let i = 0; i < this.n; i++) {
        const v = c.values[i];
        out[i] = Number.isFinite(v) ? VIRIDIS[Math.round(((v - lo) / (hi - lo || 1)) * 255)] : missing;
      }
    }
    this.colors = out;
    this.applySelection();
  }

  /** Recompute the drawing order and faded colours after the mask changed. */
  applySelection(): void {
    const n = this.n;
    let count = 0;
    for (let i = 0; i < n; i++) count += this.mask[i];
    this.count = count;
    this.effective = new Uint32Array(n);
    this.order = new Uint32Array(n);
    let lo = 0, hi = n - count;
    for (let i = 0; i < n; i++) {
      if (count === 0 || this.mask[i]) {
        this.effective[i] = this.colors[i];
        if (count === 0) this.order[lo++] = i;
        else this.order[hi++] = i;
      } else {
        this.effective[i] = this.faded;
        this.order[lo++] = i;
      }
    }
  }

  selectedIds(): Float64Array {
    const out = new Float64Array(this.count);
    let k = 0;
    for (let i = 0; i < this.n; i++) if (this.mask[i]) out[k++] = this.ids[i];
    return out;
  }

  maskFromIds(ids: Float64Array): Uint8Array {
    const m = new Uint8Array(this.n);
    for (const id of ids) {
      const i = this.index.get(id);
      if (i !== undefined) m[i] = 1;
    }
    return m;
  }
}

type Combine = "replace" | "add" | "subtract";

function combine(mask: Uint8Array, hit: Uint8Array, how: Combine): Uint8Array {
  const out = new Uint8Array(mask.length);
  for (let i = 0; i < mask.length; i++) {
    out[i] = how === "replace" ? hit[i] : how === "add" ? mask[i] | hit[i] : mask[i] & (1 - hit[i]);
  }
  return out;
}

interface Panel {
  el: HTMLElement;
  draw(): void;
}

interface Host {
  state: State;
  mode: () => "brush" | "lasso";
  select: (hit: Uint8Array, how: Combine) => void;
  hover: (i: number, clientX: number, clientY: number) => void;
  pointSize: number;
  theme: Theme;
  notes: () => Record<string, string>;
}

function modifiers(e: PointerEvent | MouseEvent): Combine {
  return e.altKey ? "subtract" : e.shiftKey || e.ctrlKey || e.metaKey ? "add" : "replace";
}

/** One scatter plot of column `xName` against `yName`. */
class ScatterPanel implements Panel {
  el: HTMLElement;
  private base: HTMLCanvasElement;
  private overlay: HTMLCanvasElement;
  private plot: Rect;
  private xs: Scale;
  private ys: Scale;
  private px: Float32Array;
  private py: Float32Array;
  private x: Float64Array | Float32Array;
  private y: Float64Array | Float32Array;
  private xTime: boolean;
  private yTime: boolean;

  constructor(private host: Host, private xName: string, private yName: string, width: number, height: number) {
    const st = host.state;
    const xc = st.cols.get(xName), yc = st.cols.get(yName);
    this.x = numeric(xc, st.n);
    this.y = numeric(yc, st.n);
    this.xTime = !!(xc && xc.kind === "num" && xc.time);
    this.yTime = !!(yc && yc.kind === "num" && yc.time);
    this.plot = { x: MARGIN.left, y: MARGIN.top, w: width - MARGIN.left - MARGIN.right,
      h: height - MARGIN.top - MARGIN.bottom };
    const [x0, x1] = padded(extent(this.x));
    const [y0, y1] = padded(extent(this.y));
    this.xs = new Scale(x0, x1, this.plot.x, this.plot.x + this.plot.w);
    this.ys = new Scale(y0, y1, this.plot.y + this.plot.h, this.plot.y);
    this.px = new Float32Array(st.n);
    this.py = new Float32Array(st.n);
    for (let i = 0; i < st.n; i++) {
      const xv = this.x[i], yv = this.y[i];
      const ok = Number.isFinite(xv) && Number.isFinite(yv);
      this.px[i] = ok ? this.xs.map(xv) : NaN;
      this.py[i] = ok ? this.ys.map(yv) : NaN;
    }
    this.base = makeCanvas(width, height, "ptl-base");
    this.overlay = makeCanvas(width, height, "ptl-overlay");
    this.el = h("div", { class: "ptl-panel ptl-scatter", "data-x": xName, "data-y": yName,
      style: `width:${width}px;height:${height}px` },
      this.base, this.overlay, h("div", { class: "ptl-title" }, `${yName} vs ${xName}`));
    // the plot rectangle and domains, for tests and benchmarks that brush by data coordinates
    this.el.dataset.plot = JSON.stringify({ ...this.plot, x0, x1, y0, y1 });
    this.attach();
  }

  draw(): void {
    const st = this.host.state;
    const ctx = context2d(this.base);
    const dpr = this.base.width / parseFloat(this.base.style.width);
    const img = ctx.createImageData(this.base.width, this.base.height);
    new Uint32Array(img.data.buffer).fill(pack(...this.host.theme.bg));
    const drawn = rasterPoints(img, dpr, this.px, this.py, st.effective, st.order,
      Math.max(1, Math.round(this.host.pointSize * dpr)), this.plot);
    ctx.putImageData(img, 0, 0);
    drawAxes(ctx, this.plot, this.xs, this.ys, this.xName, this.yName, this.xTime, this.yTime, this.host.theme);
    this.el.dataset.drawn = String(drawn);
  }

  private local(e: PointerEvent | MouseEvent): [number, number] {
    const r = this.overlay.getBoundingClientRect();
    return [e.clientX - r.left, e.clientY - r.top];
  }

  private attach(): void {
    const ov = this.overlay;
    let path: [number, number][] | null = null;
    let raf = 0;
    const octx = () => context2d(ov);
    const clear = () => octx().clearRect(0, 0, ov.width, ov.height);
    ov.addEventListener("pointerdown", (e) => {
      if (e.button !== 0) return;
      ov.setPointerCapture(e.pointerId);
      path = [this.local(e)];
      this.host.hover(-1, 0, 0);
    });
    ov.addEventListener("pointermove", (e) => {
      const p = this.local(e);
      if (path) {
        if (this.host.mode() === "lasso") path.push(p);
        else path[1] = p;
        if (!raf) raf = requestAnimationFrame(() => { raf = 0; this.drawPath(path); });
        return;
      }
      const i = nearest(this.px, this.py, p[0], p[1], 8);
      this.host.hover(i, e.clientX, e.clientY);
    });
    ov.addEventListener("pointerleave", () => { if (!path) this.host.hover(-1, 0, 0); });
    ov.addEventListener("pointerup", (e) => {
      if (!path) return;
      const how = modifiers(e);
      const p = path;
      path = null;
      clear();
      if (p.length < 2) {
        // a click: select the nearest point (or clear on empty space)
        const i = nearest(this.px, this.py, p[0][0], p[0][1], 6);
        const hit = new Uint8Array(this.host.state.n);
        if (i >= 0) hit[i] = 1;
        this.host.select(hit, how);
        return;
      }
      this.host.select(this.mode() === "lasso" ? this.hitLasso(p) : this.hitBox(p[0], p[1]), how);
    });
  }

  private mode(): "brush" | "lasso" {
    return this.host.mode();
  }

  private drawPath(p: [number, number][] | null): void {
    const ctx = context2d(this.overlay);
    ctx.clearRect(0, 0, this.overlay.width, this.overlay.height);
    if (!p || p.length < 2) return;
    ctx.fillStyle = "rgba(31,119,180,0.12)";
    ctx.strokeStyle = "rgba(31,119,180,0.9)";
    ctx.lineWidth = 1;
    ctx.beginPath();
    if (this.mode() === "lasso") {
      ctx.moveTo(p[0][0], p[0][1]);
      for (const q of p) ctx.lineTo(q[0], q[1]);
      ctx.closePath();
    } else {
      ctx.rect(p[0][0], p[0][1], p[1][0] - p[0][0], p[1][1] - p[0][1]);
    }
    ctx.fill();
    ctx.stroke();
  }

  /** Points whose data values lie in the brushed box (tested in data space, so exact). */
  private hitBox(a: [number, number], b: [number, number]): Uint8Array {
    const xa = this.xs.invert(a[0]), xb = this.xs.invert(b[0]);
    const ya = this.ys.invert(a[1]), yb = this.ys.invert(b[1]);
    const [x0, x1] = xa < xb ? [xa, xb] : [xb, xa];
    const [y0, y1] = ya < yb ? [ya, yb] : [yb, ya];
    const st = this.host.state;
    const hit = new Uint8Array(st.n);
    for (let i = 0; i < st.n; i++) {
      const xv = this.x[i], yv = this.y[i];
      hit[i] = xv >= x0 && xv <= x1 && yv >= y0 && yv <= y1 ? 1 : 0;
    }
    return hit;
  }

  private hitLasso(p: [number, number][]): Uint8Array {
    const poly = p.map(([x, y]) => [this.xs.invert(x), this.ys.invert(y)] as [number, number]);
    const st = this.host.state;
    const hit = new Uint8Array(st.n);
    for (let i = 0; i < st.n; i++) {
      const xv = this.x[i], yv = this.y[i];
      if (Number.isFinite(xv) && Number.isFinite(yv)) hit[i] = inPolygon(xv, yv, poly) ? 1 : 0;
    }
    return hit;
  }
}

function numeric(c: Column | undefined, n: number): Float64Array | Float32Array {
  if (!c) return new Float32Array(n).fill(NaN);
  if (c.kind === "num") return c.values;
  const out = new Float32Array(n);
  for (let i = 0; i < n; i++) out[i] = c.codes[i] < 0 ? NaN : c.codes[i];
  return out;
}

/** A histogram of one column; brushing across bars selects the samples in them. */
class HistPanel implements Panel {
  el: HTMLElement;
  private base: HTMLCanvasElement;
  private overlay: HTMLCanvasElement;
  private plot: Rect;
  private bin: Int32Array; // bin of each sample, -1 for missing
  private labels: string[];
  private edges: number[] | null;
  private nbins: number;

  constructor(private host: Host, readonly name: string, width: number, height: number) {
    const st = host.state;
    const c = st.cols.get(name);
    this.plot = { x: 34, y: 16, w: width - 34 - 8, h: height - 16 - 30 };
    this.bin = new Int32Array(st.n).fill(-1);
    this.edges = null;
    if (c && c.kind === "cat") {
      this.nbins = Math.max(1, c.categories.length);
      this.labels = c.categories;
      for (let i = 0; i < st.n; i++) this.bin[i] = c.codes[i];
    } else {
      const v = numeric(c, st.n);
      const [lo, hi] = extent(v);
      this.nbins = 24;
      const step = (hi - lo) / this.nbins;
      this.edges = Array.from({ length: this.nbins + 1 }, (_, k) => lo + k * step);
      this.labels = [];
      for (let i = 0; i < st.n; i++) {
        const x = v[i];
        if (Number.isFinite(x)) this.bin[i] = Math.min(this.nbins - 1, Math.floor((x - lo) / (step || 1)));
      }
    }
    this.base = makeCanvas(width, height, "ptl-base");
    this.overlay = makeCanvas(width, height, "ptl-overlay");
    this.el = h("div", { class: "ptl-panel ptl-hist", "data-column": name,
      style: `width:${width}px;height:${height}px` },
      this.base, this.overlay, h("div", { class: "ptl-title" }, name));
    this.el.dataset.plot = JSON.stringify({ ...this.plot, nbins: this.nbins, edges: this.edges });
    this.attach();
  }

  private barX(k: number): number {
    return this.plot.x + (k / this.nbins) * this.plot.w;
  }

  draw(): void {
    const st = this.host.state;
    const total = new Float64Array(this.nbins), sel = new Float64Array(this.nbins);
    for (let i = 0; i < st.n; i++) {
      const b = this.bin[i];
      if (b < 0) continue;
      total[b]++;
      if (st.mask[i]) sel[b]++;
    }
    let max = 1;
    for (const v of total) if (v > max) max = v;
    const theme = this.host.theme;
    const ctx = context2d(this.base);
    ctx.clearRect(0, 0, this.base.width, this.base.height);
    ctx.fillStyle = cssRgb(theme.bg);
    ctx.fillRect(0, 0, this.base.width, this.base.height);
    const bw = this.plot.w / this.nbins;
    for (let k = 0; k < this.nbins; k++) {
      const x = this.barX(k);
      const hT = (total[k] / max) * this.plot.h, hS = (sel[k] / max) * this.plot.h;
      ctx.fillStyle = st.count ? cssRgb(theme.faded) : this.edges ? "#7aa6c8" : css(categoryRgb(k));
      ctx.fillRect(x + 0.5, this.plot.y + this.plot.h - hT, Math.max(1, bw - 1), hT);
      if (st.count) {
        ctx.fillStyle = this.edges ? "#1f77b4" : css(categoryRgb(k));
        ctx.fillRect(x + 0.5, this.plot.y + this.plot.h - hS, Math.max(1, bw - 1), hS);
      }
    }
    ctx.strokeStyle = cssRgb(theme.border);
    ctx.strokeRect(this.plot.x - 0.5, this.plot.y - 0.5, this.plot.w + 1, this.plot.h + 1);
    ctx.fillStyle = cssRgb(theme.fg2);
    ctx.font = "10px sans-serif";
    ctx.textAlign = "right";
    ctx.textBaseline = "middle";
    ctx.fillText(String(max), this.plot.x - 4, this.plot.y + 4);
    ctx.fillText("0", this.plot.x - 4, this.plot.y + this.plot.h);
    ctx.textAlign = "center";
    ctx.textBaseline = "top";
    if (this.edges) {
      const e = this.edges;
      for (const k of [0, this.nbins / 2, this.nbins]) {
        ctx.fillText(String(Number(e[k].toPrecision(3))), this.barX(k), this.plot.y + this.plot.h + 4);
      }
    } else {
      const every = Math.ceil(this.nbins / Math.max(1, Math.floor(this.plot.w / 40)));
      for (let k = 0; k < this.nbins; k += every) {
        ctx.fillText(this.labels[k].slice(0, 8), this.barX(k) + bw / 2, this.plot.y + this.plot.h + 4);
      }
    }
    const drawn = total.reduce((a, b) => a + b, 0);
    this.el.dataset.drawn = String(drawn);
    const note = this.host.notes()[this.name] ?? (drawn === 0 ? `no ${this.name} known` : "");
    this.el.dataset.note = note;
    if (drawn === 0 && note) {
      // nothing to draw: say why (e.g. no cloud cover because the labels were computed offline)
      ctx.fillStyle = cssRgb(theme.fg2);
      ctx.font = "11px sans-serif";
      ctx.textAlign = "center";
      ctx.textBaseline = "middle";
      ctx.fillText(note, this.plot.x + this.plot.w / 2, this.plot.y + this.plot.h / 2);
    }
  }

  private binAt(x: number): number {
    return Math.max(0, Math.min(this.nbins - 1, Math.floor(((x - this.plot.x) / this.plot.w) * this.nbins)));
  }

  private attach(): void {
    const ov = this.overlay;
    let start: number | null = null;
    const drawBand = (a: number, b: number) => {
      const ctx = context2d(ov);
      ctx.clearRect(0, 0, ov.width, ov.height);
      const k0 = Math.min(this.binAt(a), this.binAt(b)), k1 = Math.max(this.binAt(a), this.binAt(b));
      ctx.fillStyle = "rgba(31,119,180,0.15)";
      ctx.fillRect(this.barX(k0), this.plot.y, this.barX(k1 + 1) - this.barX(k0), this.plot.h);
    };
    const x = (e: PointerEvent) => e.clientX - ov.getBoundingClientRect().left;
    ov.addEventListener("pointerdown", (e) => {
      if (e.button !== 0) return;
      ov.setPointerCapture(e.pointerId);
      start = x(e);
      drawBand(start, start);
    });
    ov.addEventListener("pointermove", (e) => { if (start !== null) drawBand(start, x(e)); });
    ov.addEventListener("pointerup", (e) => {
      if (start === null) return;
      const a = this.binAt(start), b = this.binAt(x(e));
      start = null;
      context2d(ov).clearRect(0, 0, ov.width, ov.height);
      const k0 = Math.min(a, b), k1 = Math.max(a, b);
      const st = this.host.state;
      const hit = new Uint8Array(st.n);
      for (let i = 0; i < st.n; i++) hit[i] = this.bin[i] >= k0 && this.bin[i] <= k1 ? 1 : 0;
      this.host.select(hit, modifiers(e));
    });
  }
}

function legend(st: State, name: string): HTMLElement {
  const c = st.cols.get(name);
  const el = h("span", { class: "ptl-legend" });
  if (!c) return el;
  if (c.kind === "cat") {
    c.categories.slice(0, 10).forEach((cat, k) => {
      el.append(h("span", {}, h("span", { class: "ptl-swatch", style: `background:${css(categoryRgb(k))}` }), cat));
    });
    if (c.categories.length > 10) el.append(`+${c.categories.length - 10}`);
  } else {
    const [lo, hi] = extent(c.values);
    el.append(String(Number(lo.toPrecision(3))),
      h("span", { class: "ptl-gradient", style: `background:${viridisGradient()}` }),
      String(Number(hi.toPrecision(3))));
  }
  return el;
}

function render({ model, el }: RenderProps<ExplorerModel>) {
  const t0 = performance.now();
  const st = new State();
  const thumbs = new ThumbClient(model);
  let mode: "brush" | "lasso" = "brush";
  let panels: Panel[] = [];

  const colorSelect = h("select", { class: "ptl-color-by" });
  const modeSelect = h("select", { class: "ptl-mode" },
    h("option", { value: "brush" }, "brush (box)"), h("option", { value: "lasso" }, "lasso"));
  const clearBtn = h("button", { class: "ptl-clear", type: "button" }, "clear selection");
  const status = h("span", { class: "ptl-status" });
  const legendBox = h("span", {});
  const toolbar = h("div", { class: "ptl-toolbar" },
    h("label", {}, "colour by", colorSelect), legendBox, h("label", {}, "select by", modeSelect), clearBtn, status);
  const grid = h("div", { class: "ptl-grid" });
  const tip = h("div", { class: "ptl-tooltip" });
  const root = h("div", { class: "ptl-root ptl-explorer", style: "position:relative" }, toolbar, grid, tip);
  el.append(root);

  const updateStatus = () => {
    status.textContent = st.count ? `${st.count} of ${st.n} selected` : `${st.n} samples (none selected)`;
    root.dataset.selected = String(st.count);
  };
  const drawAll = () => {
    const t = performance.now();
    for (const p of panels) p.draw();
    updateStatus();
    root.dataset.drawMs = (performance.now() - t).toFixed(1); // every view, for the benchmark
  };

  let hovered = -1;
  const host: Host = {
    state: st,
    mode: () => mode,
    pointSize: model.get("point_size") || 3,
    theme: readTheme(root),
    notes: () => model.get("histogram_notes") ?? {},
    select: (hit, how) => {
      st.mask = combine(st.mask, hit, how);
      st.applySelection();
      // tell the kernel first and redraw in the next task, so the message is not held up by the drawing
      model.set("selected_ids", encodeIds(st.selectedIds()));
      model.save_changes();
      updateStatus();
      setTimeout(drawAll, 0);
    },
    hover: (i, cx, cy) => {
      if (i === hovered) {
        if (i >= 0) placeTip(cx, cy);
        return;
      }
      hovered = i;
      if (i < 0) {
        tip.style.display = "none";
        delete root.dataset.hover;
        return;
      }
      const id = st.ids[i];
      root.dataset.hover = String(id);
      const img = h("img", { class: "ptl-hover-thumb", alt: `image ${id}` });
      const rows = h("table", {});
      for (const name of ["image_id", ...model.get("hover_columns")]) {
        const c = st.cols.get(name);
        if (c) rows.append(h("tr", {}, h("td", {}, name), h("td", {}, formatValue(c, i))));
      }
      tip.replaceChildren(img, rows);
      tip.style.display = "block";
      placeTip(cx, cy);
      thumbs.get(id).then((url) => {
        if (hovered !== i) return;
        if (url) {
          img.onload = () => { img.dataset.loaded = "1"; };
          img.src = url;
        } else {
          img.replaceWith(h("div", { class: "ptl-status" }, "no thumbnail"));
        }
      });
    },
  };
  const placeTip = (cx: number, cy: number) => {
    const r = root.getBoundingClientRect();
    tip.style.left = `${cx - r.left + 14}px`;
    tip.style.top = `${cy - r.top + 14}px`;
  };

  const applyTheme = (t: Theme) => {
    host.theme = t;
    st.faded = pack(...t.faded);
    st.applySelection();
  };
  const stopTheme = watchTheme(root, (t) => { applyTheme(t); drawAll(); });

  const build = () => {
    st.load(model);
    st.faded = pack(...host.theme.faded);
    st.mask = st.maskFromIds(decodeIds(model.get("selected_ids")));
    colorSelect.replaceChildren(h("option", { value: "" }, "(none)"),
      ...[...st.cols.keys()].filter((k) => k !== "image_id").map((k) => h("option", { value: k }, k)));
    colorSelect.value = st.cols.has(model.get("color_by")) ? model.get("color_by") : "";
    st.setColors(colorSelect.value);
    legendBox.replaceChildren(legend(st, colorSelect.value));
    const w = model.get("panel_width") || 340, hgt = model.get("panel_height") || 260;
    panels = [];
    for (const [x, y] of model.get("views")) {
      if (st.cols.has(x) && st.cols.has(y)) panels.push(new ScatterPanel(host, x, y, w, hgt));
    }
    const hw = Math.round(w * 0.66), hh = Math.round(hgt * 0.62);
    for (const name of model.get("histograms")) {
      if (st.cols.has(name)) panels.push(new HistPanel(host, name, hw, hh));
    }
    grid.replaceChildren(...panels.map((p) => p.el));
    root.dataset.n = String(st.n);
    drawAll();
  };

  const onSelection = () => {
    const m = st.maskFromIds(decodeIds(model.get("selected_ids")));
    if (m.every((v, i) => v === st.mask[i])) return;
    st.mask = m;
    st.applySelection();
    drawAll();
  };
  const onColor = () => {
    const name = model.get("color_by");
    colorSelect.value = st.cols.has(name) ? name : "";
    st.setColors(colorSelect.value);
    legendBox.replaceChildren(legend(st, colorSelect.value));
    drawAll();
  };
  colorSelect.addEventListener("change", () => {
    model.set("color_by", colorSelect.value);
    model.save_changes();
    onColor();
  });
  modeSelect.addEventListener("change", () => { mode = modeSelect.value as "brush" | "lasso"; });
  clearBtn.addEventListener("click", () => host.select(new Uint8Array(st.n), "replace"));

  build();
  root.dataset.renderMs = (performance.now() - t0).toFixed(1);
  root.dataset.rendered = "1";
  model.on("change:selected_ids", onSelection);
  model.on("change:color_by", onColor);
  // new tags change the columns and the histograms in one message: rebuild once
  let buildQueued = false;
  const scheduleBuild = () => {
    if (buildQueued) return;
    buildQueued = true;
    queueMicrotask(() => { buildQueued = false; build(); });
  };
  model.on("change:columns", scheduleBuild);
  model.on("change:views", scheduleBuild);
  model.on("change:histograms", scheduleBuild);
  model.on("change:histogram_notes", drawAll);
  return () => {
    stopTheme();
    model.off("change:histogram_notes", drawAll);
    model.off("change:selected_ids", onSelection);
    model.off("change:color_by", onColor);
    model.off("change:columns", scheduleBuild);
    model.off("change:views", scheduleBuild);
    model.off("change:histograms", scheduleBuild);
    thumbs.dispose();
  };
}

export default { render };
