// AlignmentGraphView: the alignment graph of a project drawn with WebGL2 (ptl_widgets/graphview.py).
// Drag to pan, wheel to zoom, click a node to see its image and path to the reference, ctrl/cmd-click to
// toggle it in the selection, shift-drag to add a box of nodes to the selection. The selection is the
// synced `selected_ids` trait (int64 image ids, as in every widget), so Python can act on it.

import type { RenderProps } from "@anywidget/types";
import { decodeIds, encodeIds, typedFrom } from "./lib/buffers";
import { viridisGradient } from "./lib/colors";
import { type Theme, h, jpegUrl, listen, readTheme, watchTheme } from "./lib/dom";
import { GraphRenderer, STATE_CLICKED, STATE_ON_PATH, STATE_SELECTED, type GraphData } from "./lib/graph_render";

interface GraphModel {
  node_ids: DataView;
  node_xy: DataView;
  node_value: DataView;
  node_flags: DataView;
  parent: DataView;
  edge_nodes: DataView;
  edge_usage: DataView;
  edge_in_tree: DataView;
  value_label: string;
  color_by: string;
  color_options: string[];
  legend: string[];
  value_range: number[];
  summary: string;
  tree_only: boolean;
  node_size: number;
  height: number;
  clicked: number;
  selected_ids: DataView;
  info: Record<string, unknown>;
  image_jpeg: DataView;
  warp_jpeg: DataView;
  render_ms: number;
  frame_ms: number;
}

function render({ model, el }: RenderProps<GraphModel>): () => void {
  const t0 = performance.now();
  const treeButton = h("button", { type: "button" });
  const fitButton = h("button", { type: "button" }, "fit");
  const clearButton = h("button", { type: "button" }, "clear selection");
  const colorSel = h("select", { title: "colour nodes by" });
  const legend = h("div", { class: "ptl-legend" });
  const summary = h("span", {});
  const bar = h("div", { class: "bar" }, treeButton, fitButton, clearButton, colorSel, legend, summary);
  const canvas = h("canvas", {});
  const box = h("div", { class: "box" });
  const nbsp = "\u00a0\u00a0";
  const key = h("div", { class: "key" },
    h("span", { class: "ref" }), ` reference${nbsp}`, h("span", { class: "unreg" }), ` unregistered${nbsp}`,
    h("span", { class: "path" }), ` path${nbsp}`, h("span", { class: "sel" }), " selected", h("br"),
    "edge width: images whose path uses the edge; components are laid out apart");
  const main = h("div", { class: "main" }, bar, canvas, box, key);
  const side = h("div", { class: "side" }, "Click a node.");
  const root = h("div", { class: "ptl-root ptl-graph", "data-selected": "0" }, main, side);
  el.append(root);

  let renderer: GraphRenderer;
  try {
    renderer = new GraphRenderer(canvas);
  } catch (err) {
    main.replaceChildren(h("div", { class: "ptl-error" }, `AlignmentGraphView needs WebGL2: ${err}`));
    return () => undefined;
  }
  (canvas as unknown as Record<string, unknown>).ptlGraph = renderer; // for tests: world <-> screen
  const applyTheme = (t: Theme): void => {
    renderer.bg = t.bg.map((v) => v / 255) as [number, number, number];
    renderer.fg = t.fg.map((v) => v / 255) as [number, number, number];
    renderer.dark = t.dark;
  };
  applyTheme(readTheme(root));
  const stopTheme = watchTheme(root, (t) => { applyTheme(t); dirty = true; });

  let data: GraphData;
  let ids = new Float64Array(0);
  let parent = new Int32Array(0);
  let state = new Uint8Array(0);
  let dirty = true;
  let firstFrame = true;
  let rafId = 0;

  const resize = (): void => {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(300, main.clientWidth || 640);
    const height = model.get("height") || 520;
    canvas.style.height = `${height}px`;
    if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(height * dpr)) {
      canvas.width = Math.round(w * dpr);
      canvas.height = Math.round(height * dpr);
      dirty = true;
    }
  };

  let lastInteraction = -1e9;
  const interact = (): void => {
    lastInteraction = performance.now();
    renderer.interacting = true;
    dirty = true;
  };
  const frame = (): void => {
    rafId = requestAnimationFrame(frame);
    if (renderer.interacting && performance.now() - lastInteraction > 200) {
      renderer.interacting = false; // still for a moment: draw every edge again
      dirty = true;
    }
    if (!dirty) return;
    dirty = false;
    const f0 = performance.now();
    renderer.draw();
    renderer.finish();
    const now = performance.now();
    model.set("frame_ms", now - f0);
    if (firstFrame) {
      firstFrame = false;
      model.set("render_ms", now - t0);
    }
    model.save_changes();
    canvas.dataset.frames = String(Number(canvas.dataset.frames || 0) + 1);
  };

  const loadData = (): void => {
    ids = typedFrom(Float64Array, model.get("node_ids"));
    parent = typedFrom(Int32Array, model.get("parent"));
    data = {
      xy: typedFrom(Float32Array, model.get("node_xy")),
      value: typedFrom(Float32Array, model.get("node_value")),
      flags: typedFrom(Uint8Array, model.get("node_flags")),
      edges: typedFrom(Uint32Array, model.get("edge_nodes")),
      usage: typedFrom(Float32Array, model.get("edge_usage")),
      inTree: typedFrom(Uint8Array, model.get("edge_in_tree")),
    };
    state = new Uint8Array(ids.length);
    renderer.setData(data);
    resize();
    renderer.fit(data.xy);
    updateState();
    dirty = true;
  };

  const indexOf = new Map<number, number>();
  const updateState = (): void => {
    if (indexOf.size !== ids.length) {
      indexOf.clear();
      ids.forEach((id, i) => indexOf.set(id, i));
    }
    state.fill(0);
    const selected = decodeIds(model.get("selected_ids"));
    root.dataset.selected = String(selected.length);
    for (const id of selected) {
      const i = indexOf.get(id);
      if (i !== undefined) state[i] |= STATE_SELECTED;
    }
    const clicked = indexOf.get(model.get("clicked"));
    const path: number[] = [];
    if (clicked !== undefined) {
      // Walk the parent array here too, so the highlight appears before Python answers.
      for (let i = clicked, guard = 0; i >= 0 && guard <= ids.length; i = parent[i], guard++) {
        path.push(i);
        state[i] |= STATE_ON_PATH;
      }
      state[clicked] |= STATE_CLICKED;
    }
    renderer.setPath(data, path);
    renderer.setState(state);
    // the highlighted nodes' ids, for tests and the App (left out for big selections: the count says enough)
    const lit: number[] = [];
    if (selected.length <= 500) state.forEach((s, i) => { if (s & STATE_SELECTED) lit.push(ids[i]); });
    root.dataset.highlighted = String(state.reduce((n, s) => n + (s & STATE_SELECTED), 0));
    root.dataset.selectedIds = lit.sort((a, b) => a - b).join(",");
    dirty = true;
  };

  const updateColorOptions = (): void => {
    colorSel.replaceChildren(...(model.get("color_options") || []).map((c) => new Option(c, c)));
    colorSel.value = model.get("color_by");
  };
  colorSel.addEventListener("change", () => {
    model.set("color_by", colorSel.value);
    model.save_changes();
  });
  const onValues = (): void => {
    data.value = typedFrom(Float32Array, model.get("node_value"));
    renderer.setValues(data.value);
    dirty = true;
  };
  const updateLegend = (): void => {
    const r = model.get("value_range") || [0, 1];
    renderer.range = [r[0], r[1]];
    const labels = model.get("legend") || ["", ""];
    legend.replaceChildren(h("b", {}, model.get("value_label")), h("span", {}, labels[0] ?? ""),
      h("div", { class: "ramp", style: `background:${viridisGradient()}` }), h("span", {}, labels[1] ?? ""));
    summary.textContent = model.get("summary");
    dirty = true;
  };

  const updateTree = (): void => {
    renderer.treeOnly = model.get("tree_only");
    treeButton.textContent = renderer.treeOnly ? "show all verified edges" : "show shortest-path tree only";
    dirty = true;
  };

  let imageUrl: string | null = null;
  let warpUrl: string | null = null;
  const onImages = (): void => {
    imageUrl = jpegUrl(model.get("image_jpeg"), imageUrl);
    warpUrl = jpegUrl(model.get("warp_jpeg"), warpUrl);
    scheduleInfo();
  };
  // info, image and warp arrive as three changes of one message: rebuild the panel once.
  let infoQueued = false;
  const scheduleInfo = (): void => {
    if (infoQueued) return;
    infoQueued = true;
    queueMicrotask(() => { infoQueued = false; updateInfo(); });
  };
  const updateInfo = (): void => {
    const info = model.get("info") || {};
    if (!("image_id" in info)) {
      side.replaceChildren("Click a node.");
      return;
    }
    const rows: [string, unknown][] = [
      ["image id", info.image_id], ["session", info.session], ["time", info.time],
      ["registered", info.registered], ["component", info.component], ["hops to reference", info.hops],
    ];
    const table = h("table", {}, ...rows.map(([k, v]) =>
      h("tr", {}, h("td", {}, k), h("td", {}, v === null || v === undefined ? "-" : String(v)))));
    side.replaceChildren(h("div", {}, h("b", {}, String(info.image))), table);
    if (imageUrl) side.append(h("img", { src: imageUrl, alt: "image" }));
    const path = (info.path as number[]) || [];
    const inl = (info.path_inliers as number[]) || [];
    if (path.length > 1) {
      side.append(h("div", {}, h("b", {}, "path to reference"), " (inliers per edge)"),
        h("div", { class: "path" }, path.map((id, k) => (k < inl.length ? `${id} -(${inl[k]})-> ` : `${id}`)).join("")));
    }
    if (warpUrl) {
      side.append(h("div", {}, h("b", {}, "warped onto the reference"), " (50% blend)"),
        h("img", { src: warpUrl, alt: "warped" }));
    }
    if (info.error) side.append(h("div", { class: "ptl-error" }, String(info.error)));
  };

  // -- interaction ------------------------------------------------------------------------------------
  const pick = (px: number, py: number): number => {
    const dpr = window.devicePixelRatio || 1;
    const radius = Math.max(8, renderer.nodeSize) * dpr;
    let best = -1;
    let bestD = radius * radius;
    for (let i = 0; i < ids.length; i++) {
      const [sx, sy] = renderer.worldToScreen(data.xy[2 * i], data.xy[2 * i + 1]);
      const d = (sx - px) ** 2 + (sy - py) ** 2;
      if (d < bestD) { bestD = d; best = i; }
    }
    return best;
  };
  const devicePos = (ev: PointerEvent | WheelEvent): [number, number] => {
    const rect = canvas.getBoundingClientRect();
    return [(ev.clientX - rect.left) * (canvas.width / rect.width), (ev.clientY - rect.top) * (canvas.height / rect.height)];
  };
  let drag: { x: number; y: number; cx: number; cy: number; box: boolean; moved: boolean } | null = null;
  canvas.addEventListener("pointerdown", (ev) => {
    canvas.setPointerCapture(ev.pointerId);
    const [x, y] = devicePos(ev);
    drag = { x, y, cx: renderer.center[0], cy: renderer.center[1], box: ev.shiftKey, moved: false };
  });
  canvas.addEventListener("pointermove", (ev) => {
    if (!drag) return;
    const [x, y] = devicePos(ev);
    if (Math.abs(x - drag.x) + Math.abs(y - drag.y) > 4) drag.moved = true;
    if (!drag.moved) return;
    if (drag.box) {
      const rect = canvas.getBoundingClientRect();
      const k = rect.width / canvas.width;
      box.style.display = "block";
      box.style.left = `${canvas.offsetLeft + Math.min(x, drag.x) * k}px`;
      box.style.top = `${canvas.offsetTop + Math.min(y, drag.y) * k}px`;
      box.style.width = `${Math.abs(x - drag.x) * k}px`;
      box.style.height = `${Math.abs(y - drag.y) * k}px`;
    } else {
      renderer.center = [drag.cx - (x - drag.x) / renderer.scale, drag.cy - (y - drag.y) / renderer.scale];
      interact();
    }
  });
  canvas.addEventListener("pointerup", (ev) => {
    if (!drag) return;
    const [x, y] = devicePos(ev);
    const d = drag;
    drag = null;
    box.style.display = "none";
    if (d.box && d.moved) {
      const [ax, ay] = renderer.screenToWorld(Math.min(x, d.x), Math.min(y, d.y));
      const [bx, by] = renderer.screenToWorld(Math.max(x, d.x), Math.max(y, d.y));
      const sel = new Set(decodeIds(model.get("selected_ids")));
      for (let i = 0; i < ids.length; i++) {
        const wx = data.xy[2 * i], wy = data.xy[2 * i + 1];
        if (wx >= ax && wx <= bx && wy >= ay && wy <= by) sel.add(ids[i]);
      }
      model.set("selected_ids", encodeIds([...sel].sort((a, b) => a - b)));
      model.save_changes();
      updateState();
      return;
    }
    if (d.moved) return;
    const i = pick(x, y);
    if (ev.ctrlKey || ev.metaKey) {
      if (i < 0) return;
      const sel = new Set(decodeIds(model.get("selected_ids")));
      if (sel.has(ids[i])) sel.delete(ids[i]); else sel.add(ids[i]);
      model.set("selected_ids", encodeIds([...sel].sort((a, b) => a - b)));
    } else {
      model.set("clicked", i < 0 ? -1 : ids[i]);
    }
    model.save_changes();
    updateState();
  });
  canvas.addEventListener("wheel", (ev) => {
    ev.preventDefault();
    const [x, y] = devicePos(ev);
    const [wx, wy] = renderer.screenToWorld(x, y);
    renderer.scale *= Math.exp(-ev.deltaY * 0.0015);
    // Keep the world point under the cursor fixed while zooming.
    const [nx, ny] = renderer.screenToWorld(x, y);
    renderer.center = [renderer.center[0] + wx - nx, renderer.center[1] + wy - ny];
    interact();
  }, { passive: false });
  treeButton.addEventListener("click", () => {
    model.set("tree_only", !model.get("tree_only"));
    model.save_changes();
  });
  fitButton.addEventListener("click", () => { renderer.fit(data.xy); dirty = true; });
  clearButton.addEventListener("click", () => {
    model.set("selected_ids", encodeIds([]));
    model.save_changes();
  });

  const onData = (): void => loadData();
  const onState = (): void => updateState();
  const onLegend = (): void => updateLegend();
  const onTree = (): void => updateTree();
  const onInfo = (): void => scheduleInfo();
  const onSize = (): void => { renderer.nodeSize = model.get("node_size"); dirty = true; };
  const dataKeys = ["node_xy", "node_ids", "node_flags", "parent", "edge_nodes", "edge_usage", "edge_in_tree"];
  const onColorBy = (): void => updateColorOptions();
  const unlisten = listen(model, {
    node_value: onValues,
    color_by: onColorBy,
    color_options: onColorBy,
    ...Object.fromEntries(dataKeys.map((k) => [k, onData])),
    selected_ids: onState,
    clicked: onState,
    legend: onLegend,
    value_range: onLegend,
    summary: onLegend,
    tree_only: onTree,
    info: onInfo,
    image_jpeg: onImages,
    warp_jpeg: onImages,
    node_size: onSize,
  });
  const observer = new ResizeObserver(() => resize());
  observer.observe(main);

  renderer.nodeSize = model.get("node_size") || 7;
  updateColorOptions();
  updateLegend();
  updateTree();
  loadData();
  onImages();
  rafId = requestAnimationFrame(frame);

  return () => {
    cancelAnimationFrame(rafId);
    stopTheme();
    observer.disconnect();
    unlisten();
    if (imageUrl) URL.revokeObjectURL(imageUrl);
    if (warpUrl) URL.revokeObjectURL(warpUrl);
  };
}

export default { render };
