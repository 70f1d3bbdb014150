// The time-splatting render corrected by the training captures' residuals (ptl_core/splat/residual.py):
// per pixel, the inverse-distance-weighted mean log residual of the k captures nearest in the shading labels,
// over those that cover the pixel, exponentiated. The same arithmetic as ResidualCorrection.log_factor, on the
// int16 residuals the widget sends (ptl_widgets/scrubber.py: residual_payload).

export interface ResidualSpec {
  count: number;
  height: number;
  width: number;
  k: number;
  names: string[];
  periodic: boolean[];
  divisors: number[];
  labels: number[]; // count x names.length, normalised
  scale: number; // int16 steps per unit of log light
  uncovered: number; // the int16 value of a pixel its capture does not cover
  relight_weight?: number; // the render is raised to it before the factor (ResidualCorrection.relight_weight; 1 if absent)
}

/** Normalised query for the residuals' labels from raw values (degrees, percent, t), as normalise_labels. */
export function residualQuery(spec: ResidualSpec, raw: Record<string, number>): number[] {
  return spec.names.map((n, i) => {
    const v = (raw[n] ?? 0) / spec.divisors[i];
    return spec.periodic[i] ? v - Math.floor(v) : v;
  });
}

/** The captures nearest `query` (stable order) and their inverse-distance weights, as baselines.knn_weights. */
export function nearestCaptures(spec: ResidualSpec, query: number[]): { order: number[]; weights: number[] } {
  const n = spec.names.length;
  const dist = Array.from({ length: spec.count }, (_, j) => {
    let s = 0;
    for (let i = 0; i < n; i++) {
      let d = spec.labels[j * n + i] - query[i];
      if (spec.periodic[i]) d -= Math.round(d);
      s += d * d;
    }
    return Math.sqrt(s);
  });
  const k = Math.max(1, Math.min(spec.k, spec.count));
  const order = dist.map((_, j) => j).sort((a, b) => dist[a] - dist[b]).slice(0, k);
  const inv = order.map((j) => 1 / Math.max(dist[j], 1e-6));
  const total = inv.reduce((a, b) => a + b, 0);
  return { order, weights: inv.map((w) => w / total) };
}

/** The correction factor exp(mean residual) at `query`, RGBA float (alpha 1), top row first. */
export function correctionFactor(spec: ResidualSpec, residuals: Int16Array, query: number[], out?: Float32Array): Float32Array {
  const pixels = spec.height * spec.width;
  const res = out && out.length === pixels * 4 ? out : new Float32Array(pixels * 4);
  const acc = new Float64Array(pixels * 3);
  const den = new Float64Array(pixels);
  const { order, weights } = nearestCaptures(spec, query);
  order.forEach((j, c) => {
    const w = weights[c];
    const base = j * pixels * 3;
    for (let p = 0; p < pixels; p++) {
      const r = residuals[base + p * 3];
      if (r === spec.uncovered) continue;
      den[p] += w;
      acc[p * 3] += w * r;
      acc[p * 3 + 1] += w * residuals[base + p * 3 + 1];
      acc[p * 3 + 2] += w * residuals[base + p * 3 + 2];
    }
  });
  for (let p = 0; p < pixels; p++) {
    const d = Math.max(den[p], 1e-8) * spec.scale;
    res[p * 4] = Math.exp(acc[p * 3] / d);
    res[p * 4 + 1] = Math.exp(acc[p * 3 + 1] / d);
    res[p * 4 + 2] = Math.exp(acc[p * 3 + 2] / d);
    res[p * 4 + 3] = 1;
  }
  return res;
}
