// LabelTool: a thumbnail grid of images or sessions for tagging and notes, virtualised (only the rows in view
// are in the DOM, so 10k photos scroll like 100).  Selection and filters live here; every edit is a message to
// the kernel, which saves it at once and sends the new tags back (so what the grid shows is what is on disk).
// In follow mode (`follow_selection`, as in the App) the grid shows the photos selected in the other views.
import type { AnyModel, RenderProps } from "@anywidget/types";
import { Column, PackedColumn, PackedTags, decodeColumns, decodeIds, decodeTags, encodeIds, formatValue } from "./lib/buffers";
import { h } from "./lib/dom";
import { ThumbClient } from "./lib/thumbs";

interface LabelModel {
  items: Record<string, PackedColumn>;
  n: number;
  tags: PackedTags;
  notes: Record<string, string>;
  group: "image" | "session";
  filter_ids: DataView;
  use_filter: boolean;
  selected_ids: DataView;
  quick_tags: string[];
  page_size: number;
  height: number;
  follow_selection: boolean;
  status: string;
  undo_depth: number;
}

type Model = AnyModel<LabelModel>;

interface Tile {
  key: string;
  rows: number[]; // rows of the item table
  ids: number[]; // image ids
  thumbId: number;
  caption: string;
  date: string;
}

class Data {
  cols = new Map<string, Column>();
  n = 0;
  ids = new Float64Array(0);
  rowTags: string[][] = [];
  notes: Record<string, string> = {};

  load(model: Model): void {
    this.cols = decodeColumns(model.get("items"));
    this.n = model.get("n");
    const c = this.cols.get("image_id");
    this.ids = c && c.kind === "num" ? Float64Array.from(c.values) : new Float64Array(this.n);
    this.loadTags(model);
  }

  loadTags(model: Model): void {
    const t = decodeTags(model.get("tags"));
    this.rowTags = [];
    for (let i = 0; i < this.n; i++) {
      const list: string[] = [];
      for (let k = t.offsets[i]; k < t.offsets[i + 1]; k++) list.push(t.vocab[t.codes[k]]);
      this.rowTags.push(list);
    }
    this.notes = model.get("notes") ?? {};
  }

  value(name: string, i: number): string {
    const c = this.cols.get(name);
    return c ? formatValue(c, i) : "";
  }

  tiles(group: "image" | "session"): Tile[] {
    const out: Tile[] = [];
    if (group === "image") {
      for (let i = 0; i < this.n; i++) {
        out.push({ key: `i${this.ids[i]}`, rows: [i], ids: [this.ids[i]], thumbId: this.ids[i],
          caption: `#${this.ids[i]} · ${this.value("time", i).slice(0, 16)}`, date: this.value("date", i) });
      }
      return out;
    }
    const bySession = new Map<string, number[]>();
    for (let i = 0; i < this.n; i++) {
      const s = this.value("session", i);
      const list = bySession.get(s);
      if (list) list.push(i);
      else bySession.set(s, [i]);
    }
    for (const [s, rows] of bySession) {
      const primary = rows.find((i) => this.value("is_primary", i) === "True") ?? rows[0];
      out.push({ key: `s${s}`, rows, ids: rows.map((i) => this.ids[i]), thumbId: this.ids[primary],
        caption: `session ${s} · ${rows.length} image${rows.length === 1 ? "" : "s"} · ` +
          this.value("time", primary).slice(0, 10), date: this.value("date", primary) });
    }
    return out;
  }

  /** Tag -> how many of `rows` carry it. */
  tagCounts(rows: Iterable<number>): Map<string, number> {
    const m = new Map<string, number>();
    for (const i of rows) for (const t of this.rowTags[i]) m.set(t, (m.get(t) ?? 0) + 1);
    return m;
  }

  allTags(): string[] {
    const s = new Set<string>();
    for (const list of this.rowTags) for (const t of list) s.add(t);
    return [...s].sort();
  }
}

const GAP = 6;
const MIN_TILE = 132; // px: the narrowest tile; the grid fits as many columns as its width allows
const OVERSCAN = 2; // rows kept in the DOM above and below the view

function render({ model, el }: RenderProps<LabelModel>) {
  const t0 = performance.now();
  const data = new Data();
  const thumbs = new ThumbClient(model);
  let tiles: Tile[] = [];
  let visible: Tile[] = [];
  let focus = 0; // index into visible
  let anchor = 0;
  let selected = new Set<number>(); // image ids
  let follow: Set<number> | null = null; // follow mode: the images of the last selection made elsewhere
  let lastPushed = ""; // the selection this grid sent last, to tell it from selections made elsewhere

  // -- DOM --------------------------------------------------------------------------------------
  const groupSel = h("select", { class: "ptl-group" }, h("option", { value: "image" }, "images"),
    h("option", { value: "session" }, "sessions"));
  const tagFilter = h("select", { class: "ptl-tag-filter" });
  const dateFrom = h("input", { type: "date", class: "ptl-date-from" });
  const dateTo = h("input", { type: "date", class: "ptl-date-to" });
  const linked = h("input", { type: "checkbox", class: "ptl-linked" });
  const followBox = h("input", { type: "checkbox", class: "ptl-follow" });
  const pageInfo = h("span", { class: "ptl-status ptl-page" });
  const toolbar = h("div", { class: "ptl-toolbar" },
    h("label", {}, "show", groupSel), h("label", {}, "tag", tagFilter),
    h("label", {}, "from", dateFrom), h("label", {}, "to", dateTo),
    h("label", { class: "ptl-linked-label" }, linked, "explorer selection only"),
    h("label", { class: "ptl-follow-label", title: "show the photos selected in the other views" }, followBox,
      "selection only"), pageInfo);
  const grid = h("div", { class: "ptl-tiles" });
  const scroller = h("div", { class: "ptl-scroller", tabindex: "0" }, grid);

  const selInfo = h("div", { class: "ptl-sel-info" });
  const tagInput = h("input", { type: "text", class: "ptl-tag-input", placeholder: "tag, e.g. snow" });
  const addBtn = h("button", { type: "button", class: "ptl-add" }, "add tag");
  const removeBtn = h("button", { type: "button", class: "ptl-remove" }, "remove tag");
  const quick = h("div", { class: "ptl-quick" });
  const selTags = h("div", { class: "ptl-sel-tags" });
  const note = h("textarea", { class: "ptl-note", placeholder: "note for the selected images" });
  const saveNote = h("button", { type: "button", class: "ptl-save-note" }, "save note");
  const undoBtn = h("button", { type: "button", class: "ptl-undo" }, "undo");
  const status = h("div", { class: "ptl-status ptl-save-status" });
  const side = h("div", { class: "ptl-side" }, selInfo, h("div", {}, tagInput), h("div", {}, addBtn, " ", removeBtn),
    h("div", { class: "ptl-status" }, "quick tags (keys 1–9):"), quick, h("div", { class: "ptl-status" }, "tags on selection:"),
    selTags, note, h("div", {}, saveNote, " ", undoBtn), status);
  const root = h("div", { class: "ptl-root ptl-labeltool" },
    toolbar, h("div", { class: "ptl-layout" }, h("div", { class: "ptl-main" }, scroller), side));
  el.append(root);

  // -- filtering ----------------------------------------------------------------------------------
  const filterSet = () => {
    if (!model.get("use_filter")) return null;
    return new Set(decodeIds(model.get("filter_ids")));
  };

  const refilter = () => {
    const allowed = filterSet();
    const only = model.get("follow_selection") ? follow : null;
    const tf = tagFilter.value, from = dateFrom.value, to = dateTo.value;
    visible = tiles.filter((t) => t.rows.some((i) => {
      if (allowed && !allowed.has(data.ids[i])) return false;
      if (only && !only.has(data.ids[i])) return false;
      const d = data.value("date", i);
      if (from && d < from) return false;
      if (to && d > to) return false;
      if (tf === "__none__") return data.rowTags[i].length === 0;
      if (tf) return data.rowTags[i].includes(tf);
      return true;
    }));
    focus = Math.min(focus, Math.max(0, visible.length - 1));
    root.dataset.total = String(visible.length);
    root.dataset.following = only ? String(only.size) : "";
  };

  const tileSelected = (t: Tile) => t.ids.every((id) => selected.has(id));
  const selectedRows = () => {
    const rows: number[] = [];
    for (let i = 0; i < data.n; i++) if (selected.has(data.ids[i])) rows.push(i);
    return rows;
  };

  // -- the virtualised grid: only the rows in view (and a few around) are in the DOM --------------
  let cols = 1, tileW = MIN_TILE, rowH = MIN_TILE;
  const layout = () => {
    const width = Math.max(MIN_TILE, scroller.clientWidth - 2 || 600);
    cols = Math.max(1, Math.floor((width + GAP) / (MIN_TILE + GAP)));
    tileW = (width - GAP * (cols - 1)) / cols;
    rowH = Math.round(tileW * 0.75 + 46) + GAP; // 4:3 thumbnail, caption and one line of tags
    scroller.style.height = `${Math.max(rowH + 4, model.get("height") || 460)}px`;
    grid.style.height = `${Math.ceil(visible.length / cols) * rowH}px`;
  };
  const nodes = new Map<string, HTMLElement>(); // tile key -> its element while in view

  const makeTile = (t: Tile): HTMLElement => {
    const img = h("img", { class: "ptl-thumb", alt: t.caption });
    thumbs.get(t.thumbId).then((url) => {
      if (url) {
        img.onload = () => { img.dataset.loaded = "1"; };
        img.src = url;
      } else img.dataset.missing = "1";
    });
    const tile = h("div", { class: "ptl-tile", "data-key": t.key, "data-id": String(t.thumbId) },
      img, h("div", { class: "ptl-cap" }, t.caption), h("div", { class: "ptl-tile-tags" }));
    tile.addEventListener("click", (e) => clickTile(Number(tile.dataset.index), e));
    return tile;
  };
  const fillTile = (tile: HTMLElement, t: Tile, index: number) => {
    tile.dataset.index = String(index);
    tile.style.left = `${(index % cols) * (tileW + GAP)}px`;
    tile.style.top = `${Math.floor(index / cols) * rowH}px`;
    tile.style.width = `${tileW}px`;
    tile.style.height = `${rowH - GAP}px`;
    const tags = [...data.tagCounts(t.rows)].sort().map(([tag, c]) =>
      h("span", { class: "ptl-tag" }, c === t.rows.length ? tag : `${tag} (${c})`));
    (tile.lastElementChild as HTMLElement).replaceChildren(...tags);
    tile.classList.toggle("ptl-selected", tileSelected(t));
    tile.classList.toggle("ptl-focus", index === focus);
    const noteText = data.notes[String(t.thumbId)];
    if (noteText) tile.title = noteText;
    else tile.removeAttribute("title");
  };

  const drawGrid = () => {
    layout();
    const first = Math.max(0, Math.floor(scroller.scrollTop / rowH) - OVERSCAN);
    const last = Math.min(Math.ceil(visible.length / cols),
      Math.ceil((scroller.scrollTop + scroller.clientHeight) / rowH) + OVERSCAN);
    const keep = new Set<string>();
    const ordered: HTMLElement[] = [];
    for (let index = first * cols; index < Math.min(visible.length, last * cols); index++) {
      const t = visible[index];
      keep.add(t.key);
      let tile = nodes.get(t.key);
      if (!tile) {
        tile = makeTile(t);
        nodes.set(t.key, tile);
      }
      fillTile(tile, t, index);
      ordered.push(tile);
    }
    for (const key of [...nodes.keys()]) if (!keep.has(key)) nodes.delete(key);
    // the DOM in grid order (keyboard users and tests read it in that order); nodes kept are moved, not rebuilt
    const kids = grid.children;
    if (kids.length !== ordered.length || ordered.some((t, k) => kids[k] !== t)) grid.replaceChildren(...ordered);
    const what = model.get("group") === "session" ? "sessions" : "images";
    pageInfo.textContent = `${visible.length} ${what}` + (root.dataset.following ? " (the selection)" : "");
    root.dataset.tiles = String(nodes.size);
  };
  let scrollQueued = false;
  scroller.addEventListener("scroll", () => {
    if (scrollQueued) return;
    scrollQueued = true;
    requestAnimationFrame(() => { scrollQueued = false; drawGrid(); });
  });
  const resizer = new ResizeObserver(() => drawGrid());
  resizer.observe(scroller);

  /** Scroll so that tile `index` is in view. */
  const reveal = (index: number) => {
    if (index < 0 || index >= visible.length) return;
    layout();
    const top = Math.floor(index / cols) * rowH;
    if (top < scroller.scrollTop) scroller.scrollTop = top;
    else if (top + rowH > scroller.scrollTop + scroller.clientHeight) scroller.scrollTop = top + rowH - scroller.clientHeight;
  };

  const drawSide = () => {
    const rows = selectedRows();
    selInfo.textContent = rows.length ? `${rows.length} image${rows.length === 1 ? "" : "s"} selected` : "nothing selected";
    root.dataset.selected = String(rows.length);
    const counts = data.tagCounts(rows);
    selTags.replaceChildren(...[...counts].sort().map(([tag, c]) => {
      const x = h("button", { type: "button", title: `remove ${tag}` }, "×");
      x.addEventListener("click", () => edit([], [tag]));
      return h("span", { class: "ptl-tag", "data-tag": tag }, c === rows.length ? tag : `${tag} (${c})`, x);
    }));
    const q = quickTags();
    quick.replaceChildren(...q.map((tag, k) => {
      const b = h("button", { type: "button", class: "ptl-quick-tag", "data-tag": tag }, `${k + 1} ${tag}`);
      b.addEventListener("click", () => toggleTag(tag));
      return b;
    }));
    const noteValues = new Set(rows.map((i) => data.notes[String(data.ids[i])] ?? ""));
    if (document.activeElement !== note) {
      note.value = noteValues.size === 1 ? [...noteValues][0] : "";
      note.placeholder = noteValues.size > 1 ? "(different notes; saving replaces them all)" : "note for the selected images";
    }
    note.disabled = saveNote.disabled = addBtn.disabled = removeBtn.disabled = rows.length === 0;
    undoBtn.disabled = model.get("undo_depth") === 0;
  };

  const drawTagFilter = () => {
    const cur = tagFilter.value;
    tagFilter.replaceChildren(h("option", { value: "" }, "(any)"), h("option", { value: "__none__" }, "(untagged)"),
      ...data.allTags().map((t) => h("option", { value: t }, t)));
    tagFilter.value = [...tagFilter.options].some((o) => o.value === cur) ? cur : "";
  };

  const drawAll = () => {
    drawGrid();
    drawSide();
  };

  const quickTags = () => {
    const q = [...model.get("quick_tags")];
    for (const t of data.allTags()) if (q.length < 9 && !q.includes(t)) q.push(t);
    return q.slice(0, 9);
  };

  // -- selection ------------------------------------------------------------------------------
  const idsKey = (ids: ArrayLike<number>) => Array.from(ids).join(",");
  const pushSelection = () => {
    const ids = [...selected].sort((a, b) => a - b);
    lastPushed = idsKey(ids);
    model.set("selected_ids", encodeIds(ids));
    model.save_changes();
    drawAll();
  };
  const selectRange = (a: number, b: number, add: boolean) => {
    if (!add) selected = new Set();
    for (let k = Math.min(a, b); k <= Math.max(a, b); k++) for (const id of visible[k].ids) selected.add(id);
  };
  const clickTile = (index: number, e: MouseEvent) => {
    if (!visible[index]) return;
    scroller.focus({ preventScroll: true });
    if (e.shiftKey) selectRange(anchor, index, e.ctrlKey || e.metaKey);
    else if (e.ctrlKey || e.metaKey) {
      const t = visible[index];
      if (tileSelected(t)) for (const id of t.ids) selected.delete(id);
      else for (const id of t.ids) selected.add(id);
      anchor = index;
    } else {
      selected = new Set(visible[index].ids);
      anchor = index;
    }
    focus = index;
    pushSelection();
  };
  const moveFocus = (to: number, e: KeyboardEvent) => {
    if (visible.length === 0) return;
    focus = Math.max(0, Math.min(visible.length - 1, to));
    if (e.shiftKey) selectRange(anchor, focus, false);
    else if (!(e.ctrlKey || e.metaKey)) {
      selected = new Set(visible[focus].ids);
      anchor = focus;
    }
    reveal(focus);
    pushSelection();
  };

  // -- edits (saved by the kernel) -----------------------------------------------------------------
  const send = (content: Record<string, unknown>) => {
    const ids = [...selected].sort((a, b) => a - b);
    if (ids.length === 0) return;
    status.textContent = "saving…";
    root.dataset.saving = "1";
    model.send(content, undefined, [encodeIds(ids).buffer as ArrayBuffer]);
  };
  const edit = (add: string[], remove: string[]) => send({ type: "edit", add, remove });
  const toggleTag = (tag: string) => {
    const rows = selectedRows();
    if (rows.length === 0) return;
    const all = rows.every((i) => data.rowTags[i].includes(tag));
    if (all) edit([], [tag]);
    else edit([tag], []);
  };
  const typedTags = () => tagInput.value.split(",").map((s) => s.trim()).filter(Boolean);

  // -- events -----------------------------------------------------------------------------------
  addBtn.addEventListener("click", () => { const t = typedTags(); if (t.length) edit(t, []); });
  removeBtn.addEventListener("click", () => { const t = typedTags(); if (t.length) edit([], t); });
  tagInput.addEventListener("keydown", (e) => {
    if (e.key === "Enter") {
      const t = typedTags();
      if (t.length) edit(e.shiftKey ? [] : t, e.shiftKey ? t : []);
    }
  });
  const commitNote = () => send({ type: "note", note: note.value });
  saveNote.addEventListener("click", commitNote);
  note.addEventListener("keydown", (e) => {
    if (e.key === "Enter" && (e.ctrlKey || e.metaKey)) {
      e.preventDefault();
      commitNote();
    }
  });
  undoBtn.addEventListener("click", () => model.send({ type: "undo" }));
  for (const input of [tagFilter, dateFrom, dateTo]) input.addEventListener("change", () => { refilter(); drawGrid(); });
  linked.addEventListener("change", () => {
    model.set("use_filter", linked.checked);
    model.save_changes();
    refilter();
    drawGrid();
  });
  followBox.addEventListener("change", () => {
    model.set("follow_selection", followBox.checked);
    model.save_changes();
    onFollow();
  });
  groupSel.addEventListener("change", () => {
    model.set("group", groupSel.value as "image" | "session");
    model.save_changes();
    rebuildTiles();
  });
  scroller.addEventListener("keydown", (e) => {
    if (e.target !== scroller) return; // typing in the side panel is not navigation
    const ctrl = e.ctrlKey || e.metaKey;
    const screen = model.get("page_size") || Math.max(cols, Math.floor(scroller.clientHeight / rowH) * cols);
    let handled = true;
    if (e.key === "ArrowRight") moveFocus(focus + 1, e);
    else if (e.key === "ArrowLeft") moveFocus(focus - 1, e);
    else if (e.key === "ArrowDown") moveFocus(focus + cols, e);
    else if (e.key === "ArrowUp") moveFocus(focus - cols, e);
    else if (e.key === "PageDown") moveFocus(focus + screen, e);
    else if (e.key === "PageUp") moveFocus(focus - screen, e);
    else if (e.key === "Home") moveFocus(0, e);
    else if (e.key === "End") moveFocus(visible.length - 1, e);
    else if (e.key === " " && visible[focus]) {
      const t = visible[focus];
      if (tileSelected(t)) for (const id of t.ids) selected.delete(id);
      else for (const id of t.ids) selected.add(id);
      anchor = focus;
      pushSelection();
    } else if (ctrl && e.key.toLowerCase() === "a") {
      selected = new Set(visible.flatMap((t) => t.ids));
      pushSelection();
    } else if (ctrl && e.key.toLowerCase() === "z") model.send({ type: "undo" });
    else if (e.key === "Escape") {
      selected = new Set();
      pushSelection();
    } else if (!ctrl && /^[1-9]$/.test(e.key)) {
      const tag = quickTags()[Number(e.key) - 1];
      if (tag) toggleTag(tag);
    } else handled = false;
    if (handled) e.preventDefault();
  });

  // -- model changes ------------------------------------------------------------------------------
  const rebuildTiles = () => {
    groupSel.value = model.get("group");
    tiles = data.tiles(model.get("group"));
    refilter();
    drawAll();
  };
  const onTags = () => {
    data.loadTags(model);
    drawTagFilter();
    refilter();
    drawAll();
  };
  const onFilter = () => {
    linked.checked = model.get("use_filter");
    linked.disabled = decodeIds(model.get("filter_ids")).length === 0 && !model.get("use_filter");
    refilter();
    drawGrid();
  };
  const onFollow = () => {
    followBox.checked = model.get("follow_selection");
    refilter();
    scroller.scrollTop = 0;
    drawAll();
  };
  const onSelected = () => {
    const ids = decodeIds(model.get("selected_ids"));
    selected = new Set(ids);
    if (idsKey(ids) !== lastPushed) {
      // selected elsewhere (another view, a filter, Python): follow it, and bring its first tile into view
      lastPushed = idsKey(ids);
      follow = ids.length ? new Set(ids) : null;
      if (model.get("follow_selection")) {
        refilter();
        scroller.scrollTop = 0;
      }
      const first = visible.findIndex((t) => t.ids.some((id) => selected.has(id)));
      if (first >= 0) {
        focus = anchor = first;
        reveal(first);
      }
    }
    drawAll();
  };
  const onStatus = () => {
    status.textContent = model.get("status");
    status.classList.toggle("ptl-error", model.get("status").startsWith("error"));
    root.dataset.status = model.get("status");
    delete root.dataset.saving;
    undoBtn.disabled = model.get("undo_depth") === 0;
  };
  const onItems = () => {
    data.load(model);
    drawTagFilter();
    rebuildTiles();
  };

  onItems();
  onFilter();
  followBox.checked = model.get("follow_selection");
  onSelected();
  onStatus();
  root.dataset.rendered = "1";
  root.dataset.renderMs = (performance.now() - t0).toFixed(1);
  const handlers: [string, () => void][] = [
    ["change:items", onItems], ["change:tags", onTags], ["change:notes", onTags], ["change:group", rebuildTiles],
    ["change:filter_ids", onFilter], ["change:use_filter", onFilter], ["change:selected_ids", onSelected],
    ["change:follow_selection", onFollow],
    ["change:status", onStatus], ["change:undo_depth", onStatus], ["change:quick_tags", drawSide],
    ["change:height", drawGrid],
  ];
  for (const [ev, fn] of handlers) model.on(ev, fn);
  // ask the kernel now and then whether the label file changed elsewhere (another notebook or process);
  // it answers only when it did, with new tags
  const poll = window.setInterval(() => {
    if (document.visibilityState === "visible" && root.isConnected) model.send({ type: "sync" });
  }, 3000);
  return () => {
    window.clearInterval(poll);
    resizer.disconnect();
    for (const [ev, fn] of handlers) model.off(ev as `change:${keyof LabelModel & string}`, fn);
    thumbs.dispose();
  };
}

export default { render };
