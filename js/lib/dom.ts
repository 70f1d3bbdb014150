// Tiny DOM helpers and the shared stylesheet of the widgets (injected once per page).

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
`;

export function ensureStyle(): void {
  if (document.getElementById(STYLE_ID)) return;
  const s = document.createElement("style");
  s.id = STYLE_ID;
  s.textContent = CSS;
  document.head.append(s);
}
