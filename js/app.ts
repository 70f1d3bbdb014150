// App: the four widgets in one layout, linked by one selection (ptl_widgets/app.py).
//
// `initialize` runs once per App model, whether or not the App is shown: it fetches the four parts' models and
// keeps their `selected_ids` equal to the App's in the browser, so a brush in the explorer reaches the grid, the
// graph and the scrubber's step list without a round trip through the kernel (a page served by Voila links as
// fast as it draws). Python links the same traits for changes made in Python (app.py says how the two agree).
// `render` lays out the parts (each rendered by its own widget through anywidget's host.getWidget) in
// collapsible sections under a bar with the filter box, which the kernel evaluates in the safe filter language.
import type { AnyModel, Initialize, RenderProps } from "@anywidget/types";
import { decodeIds, encodeIds } from "./lib/buffers";
import { h } from "./lib/dom";

interface AppModel {
  explorer: string;
  labels: string;
  graph: string;
  scrubber: string;
  title: string;
  where: string;
  where_status: string;
  collapsed: string[];
  selected_ids: DataView;
  render_ms: number;
}

const PARTS = ["explorer", "labels", "graph", "scrubber"] as const;
const TITLES: Record<(typeof PARTS)[number], string> = {
  explorer: "sample explorer", labels: "label tool", graph: "alignment graph",
  scrubber: "time-lapse player and time-splatting scrubber",
};
const PREFIX = "anywidget:";

function bytesOf(v: DataView | ArrayBuffer | null | undefined): Uint8Array {
  if (!v) return new Uint8Array(0);
  if (v instanceof DataView) return new Uint8Array(v.buffer as ArrayBuffer, v.byteOffset, v.byteLength);
  return new Uint8Array(v);
}

function sameBytes(a: Uint8Array, b: Uint8Array): boolean {
  if (a.length !== b.length) return false;
  for (let i = 0; i < a.length; i++) if (a[i] !== b[i]) return false;
  return true;
}

type Sel = { selected_ids: DataView };

/** Keep `selected_ids` equal across `models`: a change on one is copied to every other that differs. */
export function linkSelection(models: AnyModel<Sel>[]): () => void {
  const handlers = models.map((source) => {
    const fn = () => {
      const value = bytesOf(source.get("selected_ids"));
      for (const m of models) {
        if (m === source || sameBytes(bytesOf(m.get("selected_ids")), value)) continue;
        m.set("selected_ids", new DataView(value.slice().buffer)); // each model owns its bytes
        m.save_changes();
      }
    };
    source.on("change:selected_ids", fn);
    return fn;
  });
  return () => models.forEach((m, k) => m.off("change:selected_ids", handlers[k]));
}

const initialize: Initialize<AppModel> = async ({ model }) => {
  const refs = PARTS.map((k) => String(model.get(k) ?? ""));
  const parts = await Promise.all(refs.map((ref) => model.widget_manager.get_model<Sel>(ref.slice(PREFIX.length))));
  const stop = linkSelection([model as unknown as AnyModel<Sel>, ...parts]);
  return () => stop();
};

async function render({ model, el, host }: RenderProps<AppModel>) {
  const t0 = performance.now();
  const where = h("input", { type: "text", class: "ptl-where", spellcheck: "false",
    placeholder: "filter, e.g. cloud_cover < 30 and 12 <= time_of_day <= 17 and not tag_snow (Enter)" });
  const apply = h("button", { type: "button", class: "ptl-apply" }, "select");
  const clear = h("button", { type: "button", class: "ptl-app-clear" }, "clear selection");
  const count = h("span", { class: "ptl-status ptl-app-count" });
  const whereStatus = h("span", { class: "ptl-status ptl-where-status" });
  const bar = h("div", { class: "ptl-app-bar" }, h("b", {}, model.get("title") || "pocket time-lapse"),
    where, apply, clear, count, whereStatus);
  const sections = new Map<string, HTMLElement>();
  const section = (name: (typeof PARTS)[number], flex: string): HTMLElement => {
    const head = h("div", { class: "ptl-section-head", title: "collapse / expand" }, TITLES[name]);
    const body = h("div", { class: "ptl-section-body" });
    const sec = h("div", { class: `ptl-section ptl-section-${name}`, "data-part": name, style: `flex:${flex}` }, head, body);
    head.addEventListener("click", () => {
      const now = new Set(model.get("collapsed") ?? []);
      if (now.has(name)) now.delete(name); else now.add(name);
      model.set("collapsed", [...now]);
      model.save_changes();
      onCollapsed();
    });
    sections.set(name, sec);
    return sec;
  };
  const top = h("div", { class: "ptl-app-row" }, section("explorer", "1 1 56%"), section("labels", "1 1 44%"));
  const bottom = h("div", { class: "ptl-app-row" }, section("graph", "1 1 50%"), section("scrubber", "1 1 50%"));
  const root = h("div", { class: "ptl-root ptl-app" }, bar, top, bottom);
  el.append(root);

  const onCollapsed = () => {
    const c = new Set(model.get("collapsed") ?? []);
    for (const [name, sec] of sections) sec.classList.toggle("ptl-collapsed", c.has(name));
  };
  const onSelection = () => {
    const n = decodeIds(model.get("selected_ids")).length;
    count.textContent = n ? `${n} selected` : "nothing selected";
    root.dataset.selected = String(n);
  };
  const onStatus = () => {
    const s = model.get("where_status") || "";
    whereStatus.textContent = s;
    whereStatus.classList.toggle("ptl-error", s.startsWith("error"));
    where.classList.toggle("ptl-bad", s.startsWith("error"));
    root.dataset.whereStatus = s;
  };
  const submit = () => {
    // the same text again still re-selects (the selection may have changed since)
    model.set("where", "");
    model.set("where", where.value);
    model.save_changes();
  };
  where.addEventListener("keydown", (e) => { if (e.key === "Enter") submit(); });
  apply.addEventListener("click", submit);
  clear.addEventListener("click", () => {
    model.set("selected_ids", encodeIds([]));
    model.save_changes();
  });
  model.on("change:collapsed", onCollapsed);
  model.on("change:selected_ids", onSelection);
  model.on("change:where_status", onStatus);
  where.value = model.get("where") || "";
  onCollapsed();
  onSelection();
  onStatus();

  // each part draws itself, into its section
  const errors: string[] = [];
  await Promise.all(PARTS.map(async (name) => {
    const body = sections.get(name)!.lastElementChild as HTMLElement;
    try {
      const part = await host.getWidget(String(model.get(name)));
      await part.render({ el: body });
    } catch (err) {
      errors.push(`${name}: ${err}`);
      body.append(h("div", { class: "ptl-error" }, `${TITLES[name]} could not be shown: ${err}`));
    }
  }));
  root.dataset.rendered = "1";
  if (errors.length) root.dataset.errors = errors.join("; ");
  model.set("render_ms", performance.now() - t0);
  model.save_changes();
  return () => {
    model.off("change:collapsed", onCollapsed);
    model.off("change:selected_ids", onSelection);
    model.off("change:where_status", onStatus);
  };
}

export default { initialize, render };
