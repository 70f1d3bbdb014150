// LabelTool: a paged thumbnail grid of images or sessions for tagging and notes.  Selection and
// filters live here; every edit is a message to the kernel, which saves it at once and sends the new
// tags back (so what the grid shows is always what is on disk).
import type { AnyModel, RenderProps } from "@anywidget/types";
import { Column, PackedColumn, PackedTags, decodeColumns, decodeIds, decodeTags, encodeIds, formatValue } from "./lib/buffers";
import { ensureStyle, h } from "./lib/dom";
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

function render({ model, el }: RenderProps<LabelModel>) {
  ensureStyle();
  const data = new Data();
  const thumbs = new ThumbClient(model);
  let tiles: Tile[] = [];
  let visible: Tile[] = [];
  let page = 0;
  let focus = 0; // index into visible
  let anchor = 0;
  let selected = new Set<number>(); // image ids

  // -- DOM --------------------------------------------------------------------------------------
  const groupSel = h("select", { class: "ptl-group" }, h("option", { value: "image" }, "images"),
    h("option", { value: "session" }, "sessions"));
  const tagFilter = h("select", { class: "ptl-tag-filter" });
  const dateFrom = h("input", { type: "date", class: "ptl-date-from" });
  const dateTo = h("input", { type: "date", class: "ptl-date-to" });
  const linked = h("input", { type: "checkbox", class: "ptl-linked" });
  const prev = h("button", { type: "button", class: "ptl-prev" }, "‹ prev");
  const next = h("button", { type: "button", class: "ptl-next" }, "next ›");
  const pageInfo = h("span", { class: "ptl-status ptl-page" });
  const toolbar = h("div", { class: "ptl-toolbar" },
    h("label", {}, "show", groupSel), h("label", {}, "tag", tagFilter),
    h("label", {}, "from", dateFrom), h("label", {}, "to", dateTo),
    h("label", {}, linked, "explorer selection only"), prev, pageInfo, next);
  const grid = h("div", { class: "ptl-tiles", tabindex: "0" });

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
    toolbar, h("div", { class: "ptl-layout" }, h("div", { class: "ptl-main" }, grid), side));
  el.append(root);

  // -- filtering and paging ----------------------------------------------------------------------
  const filterSet = () => {
    if (!model.get("use_filter")) return null;
    return new Set(decodeIds(model.get("filter_ids")));
  };

  const refilter = (keepPage = false) => {
    const allowed = filterSet();
    const tf = tagFilter.value, from = dateFrom.value, to = dateTo.value;
    visible = tiles.filter((t) => t.rows.some((i) => {
      if (allowed && !allowed.has(data.ids[i])) return false;
      const d = data.value("date", i);
      if (from && d < from) return false;
      if (to && d > to) return false;
      if (tf === "__none__") return data.rowTags[i].length === 0;
      if (tf) return data.rowTags[i].includes(tf);
      return true;
    }));
    const pages = Math.max(1, Math.ceil(visible.length / pageSize()));
    if (!keepPage) page = 0;
    page = Math.min(page, pages - 1);
    focus = Math.min(Math.max(focus, page * pageSize()), Math.max(0, visible.length - 1));
    root.dataset.total = String(visible.length);
  };
  const pageSize = () => Math.max(1, model.get("page_size") || 48);

  const tileSelected = (t: Tile) => t.ids.every((id) => selected.has(id));
  const selectedRows = () => {
    const rows: number[] = [];
    for (let i = 0; i < data.n; i++) if (selected.has(data.ids[i])) rows.push(i);
    return rows;
  };

  // -- rendering ----------------------------------------------------------------------------------
  const drawGrid = () => {
    const start = page * pageSize();
    const onPage = visible.slice(start, start + pageSize());
    const pages = Math.max(1, Math.ceil(visible.length / pageSize()));
    pageInfo.textContent = `page ${page + 1} of ${pages} · ${visible.length} ${model.get("group") === "session" ? "sessions" : "images"}`;
    prev.disabled = page === 0;
    next.disabled = page >= pages - 1;
    const nodes = onPage.map((t, k) => {
      const img = h("img", { class: "ptl-thumb", alt: t.caption });
      thumbs.get(t.thumbId).then((url) => {
        if (url) {
          img.onload = () => { img.dataset.loaded = "1"; };
          img.src = url;
        } else img.dataset.missing = "1";
      });
      const tags = [...data.tagCounts(t.rows)].sort().map(([tag, c]) =>
        h("span", { class: "ptl-tag" }, c === t.rows.length ? tag : `${tag} (${c})`));
      const tile = h("div", { class: "ptl-tile", "data-key": t.key, "data-id": String(t.thumbId) },
        img, h("div", { class: "ptl-cap" }, t.caption), h("div", { class: "ptl-tile-tags" }, ...tags));
      if (tileSelected(t)) tile.classList.add("ptl-selected");
      if (start + k === focus) tile.classList.add("ptl-focus");
      tile.addEventListener("click", (e) => clickTile(start + k, e));
      if (data.notes[String(t.thumbId)]) tile.title = data.notes[String(t.thumbId)];
      return tile;
    });
    grid.replaceChildren(...nodes);
    root.dataset.tiles = String(nodes.length);
    root.dataset.page = String(page);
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
  const pushSelection = () => {
    model.set("selected_ids", encodeIds([...selected].sort((a, b) => a - b)));
    model.save_changes();
    drawAll();
  };
  const selectRange = (a: number, b: number, add: boolean) => {
    if (!add) selected = new Set();
    for (let k = Math.min(a, b); k <= Math.max(a, b); k++) for (const id of visible[k].ids) selected.add(id);
  };
  const clickTile = (index: number, e: MouseEvent) => {
    grid.focus({ preventScroll: true });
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
    page = Math.floor(focus / pageSize());
    pushSelection();
  };
  const columns = () => {
    const kids = [...grid.children] as HTMLElement[];
    if (kids.length === 0) return 1;
    const top = kids[0].offsetTop;
    const n = kids.findIndex((k) => k.offsetTop !== top);
    return n <= 0 ? kids.length : n;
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
  prev.addEventListener("click", () => { page = Math.max(0, page - 1); focus = page * pageSize(); drawGrid(); });
  next.addEventListener("click", () => { page += 1; refilter(true); focus = page * pageSize(); drawGrid(); });
  for (const input of [tagFilter, dateFrom, dateTo]) input.addEventListener("change", () => { refilter(); drawGrid(); });
  linked.addEventListener("change", () => {
    model.set("use_filter", linked.checked);
    model.save_changes();
    refilter();
    drawGrid();
  });
  groupSel.addEventListener("change", () => {
    model.set("group", groupSel.value as "image" | "session");
    model.save_changes();
    rebuildTiles();
  });
  grid.addEventListener("keydown", (e) => {
    const cols = columns();
    const ctrl = e.ctrlKey || e.metaKey;
    let handled = true;
    if (e.key === "ArrowRight") moveFocus(focus + 1, e);
    else if (e.key === "ArrowLeft") moveFocus(focus - 1, e);
    else if (e.key === "ArrowDown") moveFocus(focus + cols, e);
    else if (e.key === "ArrowUp") moveFocus(focus - cols, e);
    else if (e.key === "PageDown") moveFocus(focus + pageSize(), e);
    else if (e.key === "PageUp") moveFocus(focus - pageSize(), e);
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
    refilter(true);
    drawAll();
  };
  const onFilter = () => {
    linked.checked = model.get("use_filter");
    linked.disabled = decodeIds(model.get("filter_ids")).length === 0 && !model.get("use_filter");
    refilter();
    drawGrid();
  };
  const onSelected = () => {
    selected = new Set(decodeIds(model.get("selected_ids")));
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
  onSelected();
  onStatus();
  root.dataset.rendered = "1";
  const handlers: [string, () => void][] = [
    ["change:items", onItems], ["change:tags", onTags], ["change:notes", onTags], ["change:group", rebuildTiles],
    ["change:filter_ids", onFilter], ["change:use_filter", onFilter], ["change:selected_ids", onSelected],
    ["change:status", onStatus], ["change:undo_depth", onStatus], ["change:quick_tags", drawSide],
    ["change:page_size", () => { refilter(); drawGrid(); }],
  ];
  for (const [ev, fn] of handlers) model.on(ev, fn);
  // ask the kernel now and then whether the label file changed elsewhere (another notebook or process);
  // it answers only when it did, with new tags
  const poll = window.setInterval(() => {
    if (document.visibilityState === "visible" && root.isConnected) model.send({ type: "sync" });
  }, 3000);
  return () => {
    window.clearInterval(poll);
    for (const [ev, fn] of handlers) model.off(ev as `change:${keyof LabelModel & string}`, fn);
    thumbs.dispose();
  };
}

export default { render };
