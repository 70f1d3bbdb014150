// DOM helpers of every widget: `h` builds elements, `ensureStyle` injects the one stylesheet of the
// package (once per page; every class is `ptl-`-prefixed or scoped under a widget's root class) and
// `jpegUrl` shows JPEG bytes from a bytes trait or a custom message.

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

const STYLE_ID = "ptl-widgets-style";

const CSS = `
.ptl-root { font: 12px/1.35 system-ui, sans-serif; color: #222; }
.ptl-toolbar { display: flex; flex-wrap: wrap; gap: 6px 12px; align-items: center; margin: 0 0 6px 0; }
.ptl-toolbar label { display: inline-flex; gap: 4px; align-items: center; }
.ptl-toolbar select, .ptl-toolbar input, .ptl-toolbar button { font: inherit; }
.ptl-status { color: #555; }
.ptl-grid { display: flex; flex-wrap: wrap; gap: 8px; }
.ptl-panel { position: relative; border: 1px solid #e3e3e3; background: #fff; }
.ptl-panel canvas { position: absolute; left: 0; top: 0; }
.ptl-panel canvas.ptl-overlay { cursor: crosshair; touch-action: none; }
.ptl-title { position: absolute; right: 6px; top: 2px; font-size: 11px; color: #666; pointer-events: none; }
.ptl-tooltip { position: absolute; z-index: 10; pointer-events: none; background: rgba(255,255,255,0.97);
  border: 1px solid #bbb; box-shadow: 0 2px 6px rgba(0,0,0,0.2); padding: 4px; display: none; max-width: 260px; }
.ptl-tooltip img { display: block; max-width: 240px; max-height: 180px; margin-bottom: 3px; }
.ptl-tooltip table { border-collapse: collapse; font-size: 11px; }
.ptl-tooltip td { padding: 0 6px 0 0; }
.ptl-legend { display: inline-flex; gap: 6px; align-items: center; font-size: 11px; }
.ptl-swatch { display: inline-block; width: 10px; height: 10px; border-radius: 2px; margin-right: 2px; }
.ptl-gradient { display: inline-block; width: 80px; height: 10px; }
.ptl-tiles { display: grid; grid-template-columns: repeat(auto-fill, minmax(132px, 1fr)); gap: 6px; outline: none; }
.ptl-tile { border: 2px solid transparent; border-radius: 4px; padding: 2px; cursor: pointer; background: #fafafa;
  user-select: none; }
.ptl-tile.ptl-selected { border-color: #1f77b4; background: #e8f1fa; }
.ptl-tile.ptl-focus { outline: 2px dashed #ff7f0e; outline-offset: 1px; }
.ptl-tile .ptl-thumb { width: 100%; aspect-ratio: 4 / 3; object-fit: cover; background: #ddd; display: block; }
.ptl-tile .ptl-cap { font-size: 11px; color: #444; white-space: nowrap; overflow: hidden; text-overflow: ellipsis; }
.ptl-tag { display: inline-block; background: #eef; border: 1px solid #ccd; border-radius: 8px; padding: 0 5px;
  margin: 1px 2px 0 0; font-size: 10px; }
.ptl-tag button { border: none; background: none; padding: 0 0 0 3px; cursor: pointer; font-size: 10px; }
.ptl-side { display: flex; flex-direction: column; gap: 4px; min-width: 220px; max-width: 280px; }
.ptl-side textarea { width: 100%; min-height: 60px; font: inherit; box-sizing: border-box; }
.ptl-layout { display: flex; gap: 10px; align-items: flex-start; }
.ptl-main { flex: 1; min-width: 0; }
.ptl-error { color: #b00020; }

.ptl-graph { display: flex; gap: 8px; }
.ptl-graph .main { flex: 1 1 auto; min-width: 300px; position: relative; }
.ptl-graph canvas { width: 100%; display: block; border: 1px solid #ccc; cursor: grab; touch-action: none; }
.ptl-graph .bar { display: flex; gap: 6px; align-items: center; margin-bottom: 4px; flex-wrap: wrap; }
.ptl-graph .ramp { width: 120px; height: 10px; border: 1px solid #999; }
.ptl-graph .box { position: absolute; border: 1px dashed #d0c; background: rgba(220,0,200,.08); pointer-events: none;
  display: none; }
.ptl-graph .side { width: 280px; flex: 0 0 280px; overflow: auto; }
.ptl-graph .side img { max-width: 100%; display: block; margin: 4px 0; }
.ptl-graph table { border-collapse: collapse; } .ptl-graph td { padding: 0 6px 0 0; }
.ptl-graph .key span { display: inline-block; width: 10px; height: 10px; border-radius: 50%; vertical-align: middle; }
.ptl-graph .key .ref { background: #444; width: 16px; height: 16px; }
.ptl-graph .key .unreg { border: 2px solid #d11; background: #fff; }
.ptl-graph .key .path { border: 2px solid #f50; }
.ptl-graph .key .sel { border: 2px solid #f0d; }

.ptl-scrub .row { display: flex; gap: 10px; align-items: center; flex-wrap: wrap; margin: 2px 0; }
.ptl-scrub label { display: inline-flex; gap: 4px; align-items: center; }
.ptl-scrub input[type=range] { width: 170px; }
.ptl-scrub .out { font-variant-numeric: tabular-nums; min-width: 9ch; display: inline-block; }
.ptl-scrub .views { display: flex; gap: 8px; align-items: flex-start; margin-top: 4px; }
.ptl-scrub canvas, .ptl-scrub img.frame { image-rendering: pixelated; border: 1px solid #ccc; }
.ptl-scrub figure { margin: 0; } .ptl-scrub figcaption { color: #555; }
.ptl-scrub .near img { border: 1px solid #ccc; }
`;

/** Add the widgets' stylesheet to the page, or bring it up to date (a hot-reloaded bundle may change it). */
export function ensureStyle(): void {
  const old = document.getElementById(STYLE_ID);
  if (old) {
    if (old.textContent !== CSS) old.textContent = CSS;
    return;
  }
  document.head.append(h("style", { id: STYLE_ID }, CSS));
}
