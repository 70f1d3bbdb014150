// DOM helpers of every widget: `h` builds elements, `jpegUrl` shows JPEG bytes from a bytes trait or a custom
// message, and `readTheme` / `watchTheme` give canvases the colours of the theme in force (the stylesheet itself
// is js/lib/widgets.css, which anywidget loads from each widget's `_css`).

export function h<K extends keyof HTMLElementTagNameMap>(
  tag: K, attrs: Record<string, string> = {}, ...children: (Node | string)[]
): HTMLElementTagNameMap[K] {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") e.className = v;
    else e.setAttribute(k, v);
  }
  for (const c of children) e.append(c);
  return e;
}

/**
 * A blob URL for JPEG bytes (null for none). A previous URL passed as `old` is revoked later, once an
 * <img> still showing it has loaded.
 */
export function jpegUrl(view: DataView | null | undefined, old: string | null = null): string | null {
  if (old) setTimeout(() => URL.revokeObjectURL(old), 30000);
  if (!view || view.byteLength === 0) return null;
  const bytes = new Uint8Array(view.buffer as ArrayBuffer, view.byteOffset, view.byteLength);
  return URL.createObjectURL(new Blob([bytes], { type: "image/jpeg" })); // Blob copies the bytes
}

type RGB = [number, number, number];

/** The colours a widget draws its canvases with, read from its root's `--ptl-*` CSS variables (widgets.css). */
export interface Theme {
  bg: RGB; // background
  fg: RGB; // text
  fg2: RGB; // secondary text, ticks
  border: RGB; // axes, frames
  faded: RGB; // unselected points: between background and text
  dark: boolean;
}

let probe: CanvasRenderingContext2D | null = null;

/** A CSS colour (any syntax the browser knows) as RGB 0-255, or `fallback` when it cannot be parsed. */
export function parseColor(text: string, fallback: RGB): RGB {
  probe ??= document.createElement("canvas").getContext("2d");
  if (!probe || !text) return fallback;
  probe.fillStyle = "#010203";
  probe.fillStyle = text.trim();
  const v = String(probe.fillStyle);
  if (v === "#010203" && text.trim() !== "#010203") return fallback;
  if (v.startsWith("#")) return [1, 3, 5].map((i) => parseInt(v.slice(i, i + 2), 16)) as RGB;
  const m = v.match(/[\d.]+/g);
  return m && m.length >= 3 ? [Number(m[0]), Number(m[1]), Number(m[2])] : fallback;
}

export function mix(a: RGB, b: RGB, t: number): RGB {
  return [0, 1, 2].map((i) => Math.round(a[i] + t * (b[i] - a[i]))) as RGB;
}

export function cssRgb([r, g, b]: RGB): string {
  return `rgb(${r},${g},${b})`;
}

/** The theme in force at `el` (a widget root, whose stylesheet defines the `--ptl-*` variables). */
export function readTheme(el: Element): Theme {
  const style = getComputedStyle(el);
  const get = (name: string, fallback: RGB): RGB => parseColor(style.getPropertyValue(name), fallback);
  const bg = get("--ptl-bg", [255, 255, 255]);
  const fg = get("--ptl-fg", [34, 34, 34]);
  const lum = (0.2126 * bg[0] + 0.7152 * bg[1] + 0.0722 * bg[2]) / 255;
  return { bg, fg, fg2: get("--ptl-fg2", [85, 85, 85]), border: get("--ptl-border", [170, 170, 170]),
    faded: mix(bg, fg, lum < 0.5 ? 0.22 : 0.13), dark: lum < 0.5 };
}

/**
 * Call `onChange(theme)` whenever the theme at `el` changes (JupyterLab's theme switch sets attributes on
 * <body> once its stylesheet is in; VS Code swaps body classes). Returns the function that stops watching.
 */
export function watchTheme(el: Element, onChange: (theme: Theme) => void): () => void {
  // what the caller drew with (read now, maybe before `el` is in the page, so the light defaults)
  let last = JSON.stringify(readTheme(el));
  const check = () => {
    if (!el.isConnected) return;
    const t = readTheme(el);
    const key = JSON.stringify(t);
    if (key !== last) {
      last = key;
      onChange(t);
    }
  };
  const timers: number[] = [];
  // a view is rendered into an element that joins the page a little later: read the theme once it has
  let tries = 0;
  const untilConnected = () => {
    if (el.isConnected) check();
    else if (tries++ < 600) timers.push(window.setTimeout(untilConnected, 16));
  };
  timers.push(window.setTimeout(untilConnected, 0)); // never call back before the caller has set up
  const soon = () => {
    check();
    // a theme's stylesheet may still be loading when the attribute flips: look again a little later
    for (const ms of [50, 300, 1000]) timers.push(window.setTimeout(check, ms));
  };
  const obs = new MutationObserver(soon);
  obs.observe(document.body, { attributes: true, attributeFilter: ["data-jp-theme-light", "data-jp-theme-name", "class", "style"] });
  obs.observe(document.documentElement, { attributes: true, attributeFilter: ["class", "style", "data-theme"] });
  const media = window.matchMedia?.("(prefers-color-scheme: dark)");
  media?.addEventListener?.("change", soon);
  return () => {
    obs.disconnect();
    media?.removeEventListener?.("change", soon);
    timers.forEach((t) => window.clearTimeout(t));
  };
}

type Listenable = { on(ev: string, fn: () => void): void; off(ev: string, fn: () => void): void };

/**
 * Subscribe each handler to its trait's `change:` event; returns the function that unsubscribes them all, so a
 * widget's cleanup cannot forget one.
 */
export function listen(model: unknown, handlers: Record<string, () => void>): () => void {
  const m = model as Listenable;
  const pairs = Object.entries(handlers).map(([k, fn]) => [`change:${k}`, fn] as const);
  for (const [ev, fn] of pairs) m.on(ev, fn);
  return () => {
    for (const [ev, fn] of pairs) m.off(ev, fn);
  };
}
