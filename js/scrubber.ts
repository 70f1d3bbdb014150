// SplatScrubber: the time-splatting model rendered in the browser (ptl_widgets/scrubber.py).
// Sliders set the moment (date, day of year, time of day -> sun angle through the scene's location, or the
// sun directly) and the cloud cover; every change re-renders on the GPU from the exported Gaussians without
// asking the kernel. Views: image, reflectance, shading, or all three side by side; relight takes the
// reflectance from a second date. Where WebGL2 float rendering is missing, Python renders the frames.
// The player steps through the selection's sessions (`selected_ids` -> the step list, computed here from the
// image -> session table, so a selection made in another view needs no round trip); the step under its cursor
// moves the model to that session's moment, next to the session's real panorama (frames from the kernel).

import type { RenderProps } from "@anywidget/types";
import { type PackedColumn, decodeColumns, decodeIds, encodeIds, typedFrom } from "./lib/buffers";
import { h, jpegUrl, listen } from "./lib/dom";
import { type ResidualSpec, correctionFactor, residualQuery } from "./lib/splat_correction";
import { SplatRenderer, type SplatSet } from "./lib/splat_render";
import { sunPosition } from "./lib/splat_solar";

interface SetSpec { count: number; texels: number; names: string[]; periodic: boolean[] }
interface Spec {
  out_size: [number, number]; // height, width
  scale: number;
  reflectance: SetSpec;
  shading: SetSpec;
  normalisation: Record<string, [number, boolean]>;
  wb: { w1: number[][]; b1: number[]; w2: number[][]; b2: number[] };
  exposure: number;
}
interface ScrubModel {
  reflectance: DataView;
  shading: DataView;
  spec: Spec;
  location: { lat: number; lon: number; utc_offset_min: number };
  time_range: number[];
  time_ms: number;
  sun_mode: string;
  sun_azimuth: number;
  sun_altitude: number;
  cloud_cover: number;
  view: string;
  relight: boolean;
  relight_time_ms: number;
  webgl: string;
  frame_ms: number;
  frames: number;
  frame_jpeg: DataView;
  nearest_jpeg: DataView;
  nearest_info: Record<string, unknown>;
  zoom: number;
  renderer: string;
  selected_ids: DataView;
  images: Record<string, PackedColumn>;
  sessions: Record<string, PackedColumn>;
  frame_size: number;
  smooth: number;
  fps: number;
  cursor_session: number;
  model_status: string;
  residuals: DataView;
  residual_spec: ResidualSpec;
  corrected: boolean;
}

interface Step { session: number; time: number; cloud: number; hasPanorama: boolean; ids: number[] }

/** Frames of the player from the kernel (JPEG buffers), cached as object URLs. */
class FrameClient {
  private urls = new Map<string, string | null>();
  private waiting = new Map<string, ((url: string | null) => void)[]>();
  error = "";
  constructor(private model: { send: (c: unknown) => void; on: (e: "msg:custom", cb: (m: any, b: DataView[]) => void) => void }) {
    model.on("msg:custom", (msg: any, buffers: DataView[]) => {
      if (!msg || msg.type !== "frames") return;
      this.error = msg.error || "";
      let b = 0;
      (msg.indices as number[]).forEach((i, k) => {
        const key = `${msg.key}#${i}`;
        const url = msg.has[k] ? jpegUrl(buffers[b++]) : null;
        this.urls.set(key, url);
        for (const resolve of this.waiting.get(key) ?? []) resolve(url);
        this.waiting.delete(key);
      });
    });
  }
  /** Frame `index` of the time-lapse over `sessions` with smoothing `smooth` (a promise of its URL). */
  get(sessions: number[], smooth: number, index: number): Promise<string | null> {
    // unsmoothed frames are one session's panorama whatever the list: cache them by session
    const key = smooth > 0 ? `${smooth}|${sessions.join(",")}` : `s${sessions[index]}`;
    const full = smooth > 0 ? `${key}#${index}` : `${key}#0`;
    if (this.urls.has(full)) return Promise.resolve(this.urls.get(full) ?? null);
    return new Promise((resolve) => {
      const list = this.waiting.get(full);
      if (list) { list.push(resolve); return; }
      this.waiting.set(full, [resolve]);
      if (smooth > 0) this.model.send({ type: "frames", key, sessions, smooth, indices: [index] });
      else this.model.send({ type: "frames", key, sessions: [sessions[index]], smooth: 0, indices: [0] });
    });
  }
  dispose(): void {
    for (const url of this.urls.values()) if (url) URL.revokeObjectURL(url);
  }
}

const DAY = 86400000;
const VIEWS: Record<string, number[]> = { image: [0], reflectance: [1], shading: [2], "side by side": [0, 1, 2] };

/** Normalised label vector for `names` from raw values (degrees, percent, t). */
export function labelVector(names: string[], raw: Record<string, number>, norm: Record<string, [number, boolean]>): number[] {
  return names.map((n) => {
    const [div, periodic] = norm[n] ?? [1, false];
    const v = (raw[n] ?? 0) / div;
    return periodic ? v - Math.floor(v) : v;
  });
}

/** White balance L_wb(l_S): the model's 2-layer tanh MLP on (sin/linear, cos) label features, exp'd. */
export function whiteBalance(spec: Spec, shade: number[]): [number, number, number] {
  const per = spec.shading.periodic;
  const feat = shade.map((x, i) => (per[i] ? Math.sin(2 * Math.PI * x) : x));
  shade.forEach((x, i) => { if (per[i]) feat.push(Math.cos(2 * Math.PI * x)); });
  const hidden = spec.wb.w1.map((row, j) => Math.tanh(row.reduce((s, w, i) => s + w * feat[i], spec.wb.b1[j])));
  const out = spec.wb.w2.map((row, c) => Math.exp(row.reduce((s, w, j) => s + w * hidden[j], spec.wb.b2[c])));
  return [out[0], out[1], out[2]];
}

function slider(label: string, min: number, max: number, step: number): { wrap: HTMLLabelElement; input: HTMLInputElement; out: HTMLSpanElement } {
  const input = h("input", { type: "range", min: String(min), max: String(max), step: String(step), "data-name": label });
  const out = h("span", { class: "out" });
  return { wrap: h("label", {}, label, input, out), input, out };
}

function checkbox(label: string): { wrap: HTMLLabelElement; input: HTMLInputElement } {
  const input = h("input", { type: "checkbox" });
  return { wrap: h("label", {}, input, label), input };
}

function render({ model, el }: RenderProps<ScrubModel>): () => void {
  const root = h("div", { class: "ptl-root ptl-scrub" });
  el.append(root);
  const loc = () => model.get("location");
  const offsetMs = () => (loc().utc_offset_min || 0) * 60000;
  const range = () => model.get("time_range");
  // Local calendar days since 1970 and local hours of a UTC instant, and back.
  const localDay = (utc: number) => Math.floor((utc + offsetMs()) / DAY);
  const localHours = (utc: number) => (((utc + offsetMs()) % DAY) + DAY) % DAY / 3600000;
  const fromLocal = (day: number, hours: number) => day * DAY + hours * 3600000 - offsetMs();
  const tOf = (utc: number) => {
    const [t0, t1] = range();
    return t1 > t0 ? (utc - t0) / (t1 - t0) : 0;
  };

  const date = slider("date", 0, 1, 1);
  const doy = slider("day of year", 0, 365, 1);
  const tod = slider("time of day", 0, 24, 0.05);
  const az = slider("sun azimuth", 0, 360, 0.5);
  const alt = slider("sun altitude", -20, 90, 0.5);
  const cloud = slider("cloud cover", 0, 100, 1);
  const relDate = slider("reflectance from", 0, 1, 1);
  const { wrap: direct, input: directBox } = checkbox("set sun directly");
  const { wrap: relight, input: relightBox } = checkbox("relight");
  const { wrap: correctedWrap, input: correctedBox } = checkbox("corrected by the captures");
  correctedWrap.title = "the image view times what the model missed at the training captures nearest in the labels";
  correctedWrap.classList.add("ptl-corrected");
  const viewSel = h("select", {}, ...Object.keys(VIEWS).map((v) => new Option(v, v)));
  const playDay = h("button", { type: "button" }, "▶ day");
  const playYear = h("button", { type: "button" }, "▶ year");
  const status = h("span", {});
  const canvas = h("canvas", {});
  const fallbackImg = h("img", { class: "frame", style: "display:none" });
  const reconCap = h("figcaption", {});
  const nearImg = h("img", { alt: "nearest capture" });
  const nearCap = h("figcaption", {});
  // the player over the selection's sessions
  const selInfo = h("span", { class: "ptl-status ptl-sel-info" });
  const prevStep = h("button", { type: "button", class: "ptl-prev-step", title: "previous step" }, "◀");
  const playSel = h("button", { type: "button", class: "ptl-play" }, "▶ play selection");
  const nextStep = h("button", { type: "button", class: "ptl-next-step", title: "next step" }, "▶");
  const cursor = h("input", { type: "range", class: "ptl-cursor", min: "0", max: "0", step: "1", value: "0" });
  const smoothSel = h("select", { class: "ptl-smooth", title: "Gaussian temporal smoothing (ptl_core.timelapse)" },
    ...[[0, "no smoothing"], [0.5, "smooth 0.5 step"], [1, "smooth 1 step"], [2, "smooth 2 steps"], [4, "smooth 4 steps"]]
      .map(([v, label]) => new Option(String(label), String(v))));
  const stepsEl = h("div", { class: "ptl-steps" });
  const playerImg = h("img", { class: "ptl-player-frame", alt: "real panorama" });
  const playerCap = h("figcaption", {});
  const playerFig = h("figure", { class: "player" }, playerImg, playerCap);
  const modelStatus = h("div", { class: "ptl-status ptl-model-status" });
  const hasModel = !!(model.get("spec") && model.get("spec").out_size);
  const modelRows = [
    h("div", { class: "row" }, date.wrap, doy.wrap, tod.wrap, playDay, playYear),
    h("div", { class: "row" }, direct, az.wrap, alt.wrap, cloud.wrap),
    h("div", { class: "row" }, viewSel, relight, relDate.wrap, correctedWrap),
    h("div", { class: "row" }, status),
  ];
  const reconFig = h("figure", {}, canvas, fallbackImg, reconCap);
  const nearFig = h("figure", { class: "near" }, nearImg, nearCap);
  root.append(
    h("div", { class: "row" }, selInfo, prevStep, playSel, nextStep, cursor, smoothSel),
    stepsEl, modelStatus, ...(hasModel ? modelRows : []),
    h("div", { class: "views" }, ...(hasModel ? [reconFig] : []), playerFig, nearFig));

  let renderer: SplatRenderer | null = null;
  try {
    if (!hasModel) throw new Error("no model");
    if (model.get("renderer") === "python") throw new Error("Python renderer requested");
    renderer = new SplatRenderer(canvas);
    model.set("webgl", renderer.precision);
  } catch (err) {
    model.set("webgl", `unavailable: ${err instanceof Error ? err.message : err}`);
    canvas.style.display = "none";
    fallbackImg.style.display = "";
  }
  model.save_changes();

  const loadModel = (): void => {
    if (!renderer) return;
    const spec = model.get("spec");
    const set = (bytes: DataView, s: SetSpec): SplatSet => ({
      records: typedFrom(Float32Array, bytes), count: s.count, texels: s.texels, labels: s.names.length, periodic: s.periodic,
    });
    renderer.setSet(0, set(model.get("reflectance"), spec.reflectance));
    renderer.setSet(1, set(model.get("shading"), spec.shading));
    const [h, w] = spec.out_size;
    renderer.setSize(w, h, spec.scale);
    sizeCanvas();
  };
  const sizeCanvas = (): void => {
    if (!renderer) return;
    const n = (VIEWS[model.get("view")] ?? [0]).length;
    const [h, w] = model.get("spec").out_size;
    canvas.width = n * w;
    canvas.height = h;
    const zoom = model.get("zoom") || 1;
    canvas.style.width = `${n * w * zoom}px`;
    canvas.style.height = `${h * zoom}px`;
  };

  // -- the moment -> labels -------------------------------------------------------------------------
  const sun = (): { azimuth: number; altitude: number } => {
    if (model.get("sun_mode") === "direct") return { azimuth: model.get("sun_azimuth"), altitude: model.get("sun_altitude") };
    const p = sunPosition(model.get("time_ms"), loc().lat, loc().lon);
    return { azimuth: p.azimuth, altitude: p.altitude };
  };
  const labels = (): { refl: number[]; shade: number[] } => {
    const spec = model.get("spec");
    const s = sun();
    const now = { t: tOf(model.get("time_ms")), sun_azimuth: s.azimuth, sun_altitude: s.altitude,
      cloud_cover: model.get("cloud_cover"), day_of_year: localDayOfYear(model.get("time_ms")),
      time_of_day: localHours(model.get("time_ms")) };
    const reflTime = model.get("relight") ? model.get("relight_time_ms") : model.get("time_ms");
    const reflRaw = { ...now, t: tOf(reflTime) };
    return {
      refl: labelVector(spec.reflectance.names, reflRaw, spec.normalisation),
      shade: labelVector(spec.shading.names, now, spec.normalisation),
    };
  };
  const localDayOfYear = (utc: number): number => {
    const d = new Date(utc + offsetMs());
    const jan1 = Date.UTC(d.getUTCFullYear(), 0, 1);
    return (utc + offsetMs() - jan1) / DAY;
  };

  let dirty = true;
  let rafId = 0;
  let lastSave = 0;
  let pendingSave = false;
  const saveSoon = (): void => {
    pendingSave = true;
  };
  // the residual correction: its int16 buffer decoded once, its factor recomputed when the moment changes
  let residuals: Int16Array | null = null;
  let factor: Float32Array | undefined;
  const loadResiduals = (): void => {
    const rs = model.get("residual_spec");
    residuals = rs && rs.count ? typedFrom(Int16Array, model.get("residuals")) : null;
    correctedWrap.style.display = residuals ? "" : "none";
  };
  const applyCorrection = (): void => {
    const rs = model.get("residual_spec");
    if (!renderer) return;
    if (!residuals || !model.get("corrected")) { renderer.setCorrection(null); return; }
    const s = sun();
    const now = { t: tOf(model.get("time_ms")), sun_azimuth: s.azimuth, sun_altitude: s.altitude,
      cloud_cover: model.get("cloud_cover") };
    factor = correctionFactor(rs, residuals, residualQuery(rs, now), factor);
    renderer.setCorrection(factor, rs.width, rs.height, rs.relight_weight ?? 1);
  };
  const draw = (): number => {
    if (!renderer) return 0;
    const spec = model.get("spec");
    const { refl, shade } = labels();
    const t0 = performance.now();
    applyCorrection();
    renderer.render(refl, shade, whiteBalance(spec, shade).map((g) => g * spec.exposure) as [number, number, number],
      VIEWS[model.get("view")] ?? [0]);
    renderer.finish();
    return performance.now() - t0;
  };
  const frame = (): void => {
    rafId = requestAnimationFrame(frame);
    tickPlay();
    if (dirty && renderer) {
      dirty = false;
      const ms = draw();
      model.set("frame_ms", ms);
      model.set("frames", (model.get("frames") || 0) + 1);
      canvas.dataset.frames = String(model.get("frames"));
      reconCap.textContent = `reconstruction (${model.get("view")}), ${ms.toFixed(0)} ms/frame, WebGL ${renderer.precision}`;
      pendingSave = true;
    }
    const now = performance.now();
    // Saving throttled: scrubbing re-renders at frame rate, the kernel hears about it ~8 times a second.
    if (pendingSave && now - lastSave > 120) {
      pendingSave = false;
      lastSave = now;
      model.save_changes();
    }
  };

  // -- play -----------------------------------------------------------------------------------------
  let playing: "day" | "year" | null = null;
  const tickPlay = (): void => {
    if (!playing) return;
    const t = model.get("time_ms");
    if (playing === "day") {
      const day = localDay(t);
      const h = (localHours(t) + 0.25) % 24;
      model.set("time_ms", fromLocal(day, h));
    } else {
      const [t0, t1] = range();
      let next = t + 3 * DAY;
      if (next > t1) next = t0 + (next - t1);
      model.set("time_ms", next);
    }
  };
  const setPlaying = (p: "day" | "year" | null): void => {
    playing = playing === p ? null : p;
    playDay.textContent = playing === "day" ? "❚❚ day" : "▶ day";
    playYear.textContent = playing === "year" ? "❚❚ year" : "▶ year";
  };
  playDay.addEventListener("click", () => setPlaying("day"));
  playYear.addEventListener("click", () => setPlaying("year"));

  // -- controls <-> model ---------------------------------------------------------------------------
  const syncControls = (): void => {
    const [t0, t1] = range();
    const t = model.get("time_ms");
    date.input.min = String(localDay(t0));
    date.input.max = String(Math.max(localDay(t1), localDay(t0) + 1));
    relDate.input.min = date.input.min;
    relDate.input.max = date.input.max;
    date.input.value = String(localDay(t));
    date.out.textContent = new Date(localDay(t) * DAY).toISOString().slice(0, 10);
    doy.input.value = String(Math.floor(localDayOfYear(t)));
    doy.out.textContent = String(Math.floor(localDayOfYear(t)));
    tod.input.value = String(localHours(t));
    const h = localHours(t);
    tod.out.textContent = `${String(Math.floor(h)).padStart(2, "0")}:${String(Math.floor((h % 1) * 60)).padStart(2, "0")}`;
    const directMode = model.get("sun_mode") === "direct";
    directBox.checked = directMode;
    const s = sun();
    az.input.value = String(s.azimuth);
    alt.input.value = String(s.altitude);
    az.out.textContent = `${s.azimuth.toFixed(1)}°`;
    alt.out.textContent = `${s.altitude.toFixed(1)}°`;
    az.input.disabled = alt.input.disabled = !directMode;
    cloud.input.value = String(model.get("cloud_cover"));
    cloud.out.textContent = `${model.get("cloud_cover").toFixed(0)}%`;
    viewSel.value = model.get("view");
    relightBox.checked = model.get("relight");
    correctedBox.checked = model.get("corrected");
    relDate.input.disabled = !model.get("relight");
    relDate.input.value = String(localDay(model.get("relight_time_ms")));
    relDate.out.textContent = new Date(localDay(model.get("relight_time_ms")) * DAY).toISOString().slice(0, 10);
    status.textContent = `t = ${tOf(t).toFixed(3)}  (${model.get("webgl") || "?"})`;
    if (!directMode && (Math.abs(model.get("sun_azimuth") - s.azimuth) > 1e-6 || Math.abs(model.get("sun_altitude") - s.altitude) > 1e-6)) {
      // Python sees the sun the shader used.
      model.set("sun_azimuth", s.azimuth);
      model.set("sun_altitude", s.altitude);
      saveSoon();
    }
  };
  const onInput = (f: () => void) => () => { f(); saveSoon(); };
  date.input.addEventListener("input", onInput(() => model.set("time_ms", fromLocal(Number(date.input.value), localHours(model.get("time_ms"))))));
  doy.input.addEventListener("input", onInput(() => {
    const t = model.get("time_ms");
    const year = new Date(t + offsetMs()).getUTCFullYear();
    const day = Math.floor(Date.UTC(year, 0, 1) / DAY) + Number(doy.input.value);
    model.set("time_ms", fromLocal(day, localHours(t)));
  }));
  tod.input.addEventListener("input", onInput(() => model.set("time_ms", fromLocal(localDay(model.get("time_ms")), Number(tod.input.value)))));
  az.input.addEventListener("input", onInput(() => model.set("sun_azimuth", Number(az.input.value))));
  alt.input.addEventListener("input", onInput(() => model.set("sun_altitude", Number(alt.input.value))));
  cloud.input.addEventListener("input", onInput(() => model.set("cloud_cover", Number(cloud.input.value))));
  directBox.addEventListener("change", onInput(() => model.set("sun_mode", directBox.checked ? "direct" : "time")));
  relightBox.addEventListener("change", onInput(() => model.set("relight", relightBox.checked)));
  correctedBox.addEventListener("change", onInput(() => model.set("corrected", correctedBox.checked)));
  relDate.input.addEventListener("input", onInput(() => model.set("relight_time_ms", fromLocal(Number(relDate.input.value), 12))));
  viewSel.addEventListener("change", onInput(() => model.set("view", viewSel.value)));

  const onState = (): void => { syncControls(); dirty = true; };
  const onView = (): void => { sizeCanvas(); onState(); };
  const onModel = (): void => { loadModel(); onState(); };
  let frameUrl: string | null = null;
  let nearUrl: string | null = null;
  const onFrame = (): void => {
    frameUrl = jpegUrl(model.get("frame_jpeg"), frameUrl);
    if (frameUrl) {
      fallbackImg.src = frameUrl;
      const zoom = model.get("zoom") || 1;
      const n = (VIEWS[model.get("view")] ?? [0]).length;
      const [h, w] = model.get("spec").out_size;
      fallbackImg.style.width = `${n * w * zoom}px`;
      fallbackImg.style.height = `${h * zoom}px`;
      fallbackImg.dataset.frames = String(Number(fallbackImg.dataset.frames || 0) + 1);
      reconCap.textContent = `reconstruction (${model.get("view")}), rendered in Python (${model.get("webgl")})`;
    }
  };
  const onNearest = (): void => {
    nearUrl = jpegUrl(model.get("nearest_jpeg"), nearUrl);
    nearImg.style.display = nearUrl ? "" : "none";
    if (nearUrl) nearImg.src = nearUrl;
    const info = model.get("nearest_info") || {};
    nearCap.textContent = info.caption ? String(info.caption) : "";
  };
  const stateKeys = ["time_ms", "sun_mode", "sun_azimuth", "sun_altitude", "cloud_cover", "relight", "relight_time_ms", "time_range", "location", "corrected"];
  const unlistenView = listen(model, {
    ...Object.fromEntries(stateKeys.map((k) => [k, onState])),
    view: onView,
    zoom: onView,
    reflectance: onModel,
    shading: onModel,
    spec: onModel,
    frame_jpeg: onFrame,
    nearest_jpeg: onNearest,
    nearest_info: onNearest,
    residuals: () => { loadResiduals(); onState(); },
    residual_spec: () => { loadResiduals(); onState(); },
  });

  // -- the selection's step list and the player ---------------------------------------------------------
  const frames = new FrameClient(model as never);
  let steps: Step[] = [];
  let current = -1; // index into steps
  const sessionOf = new Map<number, number>();
  const sessionInfo = new Map<number, Step>();
  const loadTables = (): void => {
    const im = decodeColumns(model.get("images") ?? {});
    const ids = im.get("image_id"), ses = im.get("session");
    sessionOf.clear();
    if (ids?.kind === "num" && ses?.kind === "num") ids.values.forEach((id, i) => sessionOf.set(id, ses.values[i]));
    const st = decodeColumns(model.get("sessions") ?? {});
    const s = st.get("session"), t = st.get("time"), c = st.get("cloud_cover"), p = st.get("has_panorama");
    sessionInfo.clear();
    if (s?.kind === "num") {
      s.values.forEach((session, i) => sessionInfo.set(session, {
        session, time: t?.kind === "num" ? t.values[i] : NaN, cloud: c?.kind === "num" ? c.values[i] : NaN,
        hasPanorama: p?.kind === "cat" ? p.categories[p.codes[i]] === "True" : false, ids: [] }));
    }
  };
  const stepSessions = (): number[] => steps.map((st) => st.session);
  const computeSteps = (): void => {
    const sel = decodeIds(model.get("selected_ids"));
    const by = new Map<number, number[]>();
    for (const id of sel) {
      const session = sessionOf.get(id);
      if (session === undefined) continue;
      const list = by.get(session);
      if (list) list.push(id); else by.set(session, [id]);
    }
    const before = current >= 0 ? steps[current]?.session : undefined;
    steps = [...by.entries()].map(([session, ids]) => ({ ...(sessionInfo.get(session) ?? {
      session, time: NaN, cloud: NaN, hasPanorama: false }), ids: ids.sort((a, b) => a - b) }))
      .sort((a, b) => a.time - b.time || a.session - b.session);
    const keep = steps.findIndex((st) => st.session === before);
    current = steps.length ? Math.max(0, keep) : -1;
    const shown = sel.length - steps.reduce((n, st) => n + st.ids.length, 0);
    selInfo.textContent = sel.length
      ? `selection: ${sel.length} photo${sel.length === 1 ? "" : "s"} in ${steps.length} session${steps.length === 1 ? "" : "s"}` +
        (shown > 0 ? ` (${shown} unknown here)` : "")
      : "selection: none (select photos in another view to play them)";
    root.dataset.selected = String(sel.length);
    root.dataset.steps = String(steps.length);
    stepsEl.dataset.ids = steps.flatMap((st) => st.ids).sort((a, b) => a - b).join(",");
    drawSteps();
    cursor.max = String(Math.max(0, steps.length - 1));
    playSel.disabled = prevStep.disabled = nextStep.disabled = cursor.disabled = steps.length === 0;
    nearFig.style.display = steps.length ? "none" : "";
    playerFig.style.display = steps.length ? "" : "none";
    if (!steps.length) playSelection(null, true);
    showStep(false);
  };
  const drawSteps = (): void => {
    const day = (ms: number) => (Number.isFinite(ms) ? new Date(ms + offsetMs()).toISOString().slice(0, 16).replace("T", " ") : "?");
    stepsEl.replaceChildren(...steps.map((st, k) => {
      const x = h("button", { type: "button", class: "ptl-step-remove", title: `drop session ${st.session} from the selection` }, "×");
      x.addEventListener("click", (e) => {
        e.stopPropagation();
        const gone = new Set(st.ids);
        const keep = [...decodeIds(model.get("selected_ids"))].filter((id) => !gone.has(id));
                model.set("selected_ids", encodeIds(keep));
        model.save_changes();
        computeSteps();
      });
      const chip = h("span", { class: `ptl-step${k === current ? " ptl-current" : ""}`, "data-session": String(st.session),
        "data-ids": st.ids.join(","), title: `session ${st.session}: images ${st.ids.join(", ")}` },
        `${day(st.time)} · ${st.ids.length}`, x);
      chip.addEventListener("click", () => { current = k; showStep(true); });
      return chip;
    }));
  };
  let shownKey = "";
  const showStep = (moveModel: boolean): void => {
    [...stepsEl.children].forEach((c, k) => c.classList.toggle("ptl-current", k === current));
    const st = steps[current];
    if (!st) {
      playerImg.removeAttribute("src");
      playerCap.textContent = "";
      return;
    }
    cursor.value = String(current);
    root.dataset.cursor = String(st.session);
    if (moveModel || model.get("cursor_session") !== st.session) {
      model.set("cursor_session", st.session);
      if (hasModel && Number.isFinite(st.time)) {
        model.set("time_ms", st.time);
        if (Number.isFinite(st.cloud)) model.set("cloud_cover", st.cloud);
      }
      saveSoon();
    }
    const smooth = Number(smoothSel.value);
    const key = `${smooth}|${st.session}|${current}`;
    if (key === shownKey) return;
    const sessions = stepSessions(), index = current;
    frames.get(sessions, smooth, index).then((url) => {
      if (steps[current]?.session !== st.session || Number(smoothSel.value) !== smooth) return;
      shownKey = key;
      if (url) {
        playerImg.onload = () => { playerImg.dataset.loaded = String(st.session); };
        playerImg.src = url;
        playerImg.style.display = "";
      } else playerImg.style.display = "none";
      playerImg.dataset.session = String(st.session);
      const when = Number.isFinite(st.time) ? new Date(st.time + offsetMs()).toISOString().slice(0, 16).replace("T", " ") : "";
      playerCap.textContent = url
        ? `real panorama: session ${st.session}, ${when}${smooth > 0 ? ` (smoothed over ${smooth} step${smooth === 1 ? "" : "s"})` : ""}`
        : `session ${st.session}: ${frames.error || "no panorama yet (run ptl stitch)"}`;
      // fetch the next frames while this one shows
      for (let k = 1; k <= 2 && index + k < sessions.length; k++) void frames.get(sessions, smooth, index + k);
    });
  };
  let playTimer = 0;
  const playSelection = (on: boolean | null, stop = false): void => {
    const play = stop ? false : on ?? !playTimer;
    if (playTimer) window.clearInterval(playTimer);
    playTimer = 0;
    if (play && steps.length) {
      playTimer = window.setInterval(() => {
        current = (current + 1) % steps.length;
        showStep(true);
      }, 1000 / Math.max(0.5, model.get("fps") || 4));
    }
    playSel.textContent = playTimer ? "❚❚ pause" : "▶ play selection";
    root.dataset.playing = playTimer ? "1" : "0";
  };
  playSel.addEventListener("click", () => playSelection(null));
  prevStep.addEventListener("click", () => { if (steps.length) { current = (current - 1 + steps.length) % steps.length; showStep(true); } });
  nextStep.addEventListener("click", () => { if (steps.length) { current = (current + 1) % steps.length; showStep(true); } });
  cursor.addEventListener("input", () => { current = Number(cursor.value); showStep(true); });
  smoothSel.addEventListener("change", () => {
    model.set("smooth", Number(smoothSel.value));
    model.save_changes();
    shownKey = "";
    showStep(false);
  });
  const onSmooth = (): void => {
    smoothSel.value = String(model.get("smooth") || 0);
    shownKey = "";
    showStep(false);
  };
  const onSelection = (): void => computeSteps();
  const onTables = (): void => { loadTables(); computeSteps(); };
  const onCursor = (): void => {
    const k = steps.findIndex((st) => st.session === model.get("cursor_session"));
    if (k >= 0 && k !== current) { current = k; showStep(false); }
  };
  const onModelStatus = (): void => {
    modelStatus.textContent = model.get("model_status") || "";
    modelStatus.style.display = model.get("model_status") ? "" : "none";
  };
  const unlistenPlayer = listen(model, {
    selected_ids: onSelection,
    images: onTables,
    sessions: onTables,
    cursor_session: onCursor,
    smooth: onSmooth,
    model_status: onModelStatus,
  });
  onModelStatus();
  smoothSel.value = String(model.get("smooth") || 0);
  loadTables();
  computeSteps();

  // Hooks for tests and benchmarks: read pixels, render n frames across a day and time them.
  (canvas as unknown as Record<string, unknown>).ptlScrubber = {
    renderer,
    readPixels: () => (renderer ? Array.from(renderer.readPixels()) : []),
    bench: (n: number): number[] => {
      const times: number[] = [];
      const t = model.get("time_ms");
      for (let i = 0; i < n; i++) {
        model.set("time_ms", fromLocal(localDay(t), 6 + (12 * i) / Math.max(1, n - 1)));
        times.push(draw());
      }
      model.set("time_ms", t);
      dirty = true;
      return times;
    },
  };

  loadModel();
  loadResiduals();
  syncControls();
  onFrame();
  onNearest();
  rafId = requestAnimationFrame(frame);
  root.dataset.rendered = "1";
  return () => {
    cancelAnimationFrame(rafId);
    playSelection(null, true);
    frames.dispose();
    unlistenPlayer();
    unlistenView();
    if (frameUrl) URL.revokeObjectURL(frameUrl);
    if (nearUrl) URL.revokeObjectURL(nearUrl);
  };
}

export default { render };
