// WebGL2 renderer of a large node-link graph: instanced quads for edges (so width can follow path usage;
// WebGL ignores lineWidth > 1) and point sprites for nodes. World -> screen is a uniform pan/zoom, so
// panning never re-uploads buffers; only selection/path changes touch the small per-node state buffer.

import { VIRIDIS_GLSL } from "./colors";
import { compileProgram, GLSL_HEAD } from "./webgl";

export const NODE_REGISTERED = 1;
export const NODE_ROOT = 2;
export const NODE_MINOR_COMPONENT = 4;
export const STATE_SELECTED = 1;
export const STATE_ON_PATH = 2;
export const STATE_CLICKED = 4;

// World -> screen pixels -> clip space, shared by the edge and node shaders (uniform pan/zoom).
const VIEW_GLSL = `uniform vec2 u_center;
uniform float u_scale;
uniform vec2 u_view;
vec2 toPx(vec2 w) { return (w - u_center) * u_scale + 0.5 * u_view; }
vec4 toClip(vec2 px) { return vec4(px.x / u_view.x * 2.0 - 1.0, 1.0 - px.y / u_view.y * 2.0, 0.0, 1.0); }`;

const EDGE_VS = `${GLSL_HEAD}
layout(location=0) in vec2 a_corner;
layout(location=1) in vec2 a_a;
layout(location=2) in vec2 a_b;
layout(location=3) in float a_width;
${VIEW_GLSL}
void main() {
  vec2 pa = toPx(a_a), pb = toPx(a_b);
  vec2 d = pb - pa;
  float len = length(d);
  vec2 dir = len > 1e-6 ? d / len : vec2(1.0, 0.0);
  vec2 normal = vec2(-dir.y, dir.x);
  gl_Position = toClip(mix(pa, pb, a_corner.x) + normal * a_corner.y * 0.5 * a_width);
}`;

const EDGE_FS = `${GLSL_HEAD}
uniform vec4 u_color;
out vec4 color;
void main() { color = u_color; }`;

const NODE_VS = `${GLSL_HEAD}
${VIEW_GLSL}
layout(location=0) in vec2 a_pos;
layout(location=1) in float a_value;
layout(location=2) in float a_flags;
layout(location=3) in float a_state;
uniform float u_size;
uniform vec2 u_range;
uniform vec3 u_fg;
out vec3 v_fill;
out float v_ring;
out vec3 v_ringColor;
out float v_hollow;
${VIRIDIS_GLSL}
void main() {
  gl_Position = toClip(toPx(a_pos));
  int flags = int(a_flags + 0.5);
  int state = int(a_state + 0.5);
  bool registered = (flags & 1) != 0;
  bool root = (flags & 2) != 0;
  float size = u_size * (root ? 2.4 : 1.0);
  bool known = a_value == a_value && abs(a_value) < 1e30;  // NaN or sentinel -> unknown label
  float t = (a_value - u_range.x) / max(u_range.y - u_range.x, 1e-12);
  v_fill = known ? viridis(t) : vec3(0.62);
  v_hollow = registered ? 0.0 : 1.0;
  v_ring = root ? 0.28 : (registered ? 0.16 : 0.34);  // unregistered: a thick red ring, clearly apart
  v_ringColor = registered ? mix(u_fg, vec3(0.5), 0.2) : vec3(0.85, 0.1, 0.1);
  if (root) v_ringColor = u_fg;
  if ((state & 2) != 0) { v_ringColor = vec3(1.0, 0.35, 0.05); v_ring = 0.3; size *= 1.3; }
  if ((state & 1) != 0) { v_ringColor = vec3(1.0, 0.0, 0.85); v_ring = 0.34; size *= 1.45; }
  if ((state & 4) != 0) { v_ringColor = vec3(1.0, 0.85, 0.0); v_ring = 0.4; size *= 1.9; }
  gl_PointSize = size;
}`;

const NODE_FS = `${GLSL_HEAD}
in vec3 v_fill;
in float v_ring;
in vec3 v_ringColor;
in float v_hollow;
uniform vec3 u_bg;
out vec4 color;
void main() {
  vec2 q = gl_PointCoord * 2.0 - 1.0;
  float r = length(q);
  if (r > 1.0) discard;
  float edge = clamp((1.0 - r) / max(fwidth(r), 1e-4), 0.0, 1.0);  // one-pixel soft rim
  vec3 c = r > 1.0 - v_ring ? v_ringColor : (v_hollow > 0.5 ? u_bg : v_fill);
  color = vec4(c, edge);
}`;

export interface GraphData {
  xy: Float32Array; // 2N world positions
  value: Float32Array; // N label values (NaN unknown)
  flags: Uint8Array; // N NODE_* bits
  edges: Uint32Array; // 2E node indices
  usage: Float32Array; // E path usage
  inTree: Uint8Array; // E 1 when on the shortest-path tree
}

interface EdgeSet {
  vao: WebGLVertexArrayObject;
  buffer: WebGLBuffer;
  count: number;
}

export class GraphRenderer {
  readonly gl: WebGL2RenderingContext;
  private edgeProg: WebGLProgram;
  private nodeProg: WebGLProgram;
  private corner: WebGLBuffer;
  private nodeVao: WebGLVertexArrayObject;
  private nodeBuffers: WebGLBuffer[] = [];
  private stateBuffer: WebGLBuffer;
  private treeEdges: EdgeSet | null = null;
  private otherEdges: EdgeSet | null = null;
  private pathEdges: EdgeSet | null = null;
  private nNodes = 0;
  center: [number, number] = [0, 0];
  scale = 1;
  nodeSize = 7;
  range: [number, number] = [0, 1];
  treeOnly = false;
  /** While panning/zooming a big graph, skip the (many) non-tree edges; the next still frame draws all. */
  interacting = false;
  /** Background and foreground (0-1 RGB) of the theme in force; `dark` lightens the edges. */
  bg: [number, number, number] = [1, 1, 1];
  fg: [number, number, number] = [0, 0, 0];
  dark = false;
  static readonly LOD_EDGES = 20000;

  constructor(readonly canvas: HTMLCanvasElement) {
    // preserveDrawingBuffer: tests and screenshots read the pixels back after the frame.
    // No MSAA: software WebGL (SwiftShader) pays for every sample; node rims are smoothed in the shader.
    const gl = canvas.getContext("webgl2", { antialias: false, preserveDrawingBuffer: true });
    if (!gl) throw new Error("WebGL2 is not available in this browser");
    this.gl = gl;
    this.edgeProg = compileProgram(gl, EDGE_VS, EDGE_FS);
    this.nodeProg = compileProgram(gl, NODE_VS, NODE_FS);
    this.corner = gl.createBuffer()!;
    gl.bindBuffer(gl.ARRAY_BUFFER, this.corner);
    gl.bufferData(gl.ARRAY_BUFFER, new Float32Array([0, -1, 1, -1, 1, 1, 0, -1, 1, 1, 0, 1]), gl.STATIC_DRAW);
    this.nodeVao = gl.createVertexArray()!;
    this.stateBuffer = gl.createBuffer()!;
  }

  setData(d: GraphData): void {
    const gl = this.gl;
    this.nNodes = d.flags.length;
    for (const b of this.nodeBuffers) gl.deleteBuffer(b);
    this.nodeBuffers = [];
    gl.bindVertexArray(this.nodeVao);
    const attr = (loc: number, data: ArrayBufferView, size: number, type: number): void => {
      const b = gl.createBuffer()!;
      this.nodeBuffers.push(b);
      gl.bindBuffer(gl.ARRAY_BUFFER, b);
      gl.bufferData(gl.ARRAY_BUFFER, data, gl.STATIC_DRAW);
      gl.enableVertexAttribArray(loc);
      gl.vertexAttribPointer(loc, size, type, false, 0, 0);
    };
    attr(0, d.xy, 2, gl.FLOAT);
    attr(1, d.value, 1, gl.FLOAT);
    attr(2, d.flags, 1, gl.UNSIGNED_BYTE);
    gl.bindBuffer(gl.ARRAY_BUFFER, this.stateBuffer);
    gl.bufferData(gl.ARRAY_BUFFER, new Uint8Array(this.nNodes), gl.DYNAMIC_DRAW);
    gl.enableVertexAttribArray(3);
    gl.vertexAttribPointer(3, 1, gl.UNSIGNED_BYTE, false, 0, 0);
    gl.bindVertexArray(null);

    let maxUsage = 1;
    for (let i = 0; i < d.usage.length; i++) maxUsage = Math.max(maxUsage, d.usage[i]);
    const tree: number[] = [];
    const other: number[] = [];
    for (let e = 0; e < d.inTree.length; e++) (d.inTree[e] ? tree : other).push(e);
    // Width proportional to path usage (paper Fig. 1), at least 1 px so leaf edges stay visible.
    const treeW = (e: number): number => 1 + 11 * (d.usage[e] / maxUsage);
    this.treeEdges = this.replaceEdges(this.treeEdges, d, tree, treeW);
    this.otherEdges = this.replaceEdges(this.otherEdges, d, other, () => 1.5);
  }

  /** Replace the label values (colour) without touching positions or edges. */
  setValues(values: Float32Array): void {
    const gl = this.gl;
    gl.bindBuffer(gl.ARRAY_BUFFER, this.nodeBuffers[1]);
    gl.bufferData(gl.ARRAY_BUFFER, values, gl.STATIC_DRAW);
  }

  /** Highlighted path as a list of node indices (consecutive pairs are drawn as edges). */
  setPath(d: GraphData, path: number[]): void {
    const pairs: number[] = [];
    for (let k = 0; k + 1 < path.length; k++) pairs.push(path[k], path[k + 1]);
    const sub: GraphData = { ...d, edges: new Uint32Array(pairs) };
    const ids = Array.from({ length: pairs.length / 2 }, (_, i) => i);
    this.pathEdges = this.replaceEdges(this.pathEdges, sub, ids, () => 4.5);
  }

  setState(state: Uint8Array): void {
    const gl = this.gl;
    gl.bindBuffer(gl.ARRAY_BUFFER, this.stateBuffer);
    gl.bufferSubData(gl.ARRAY_BUFFER, 0, state);
  }

  private replaceEdges(old: EdgeSet | null, d: GraphData, ids: number[], width: (e: number) => number): EdgeSet {
    const gl = this.gl;
    if (old) {
      gl.deleteBuffer(old.buffer);
      gl.deleteVertexArray(old.vao);
    }
    const inst = new Float32Array(ids.length * 5);
    ids.forEach((e, k) => {
      const a = d.edges[2 * e], b = d.edges[2 * e + 1];
      inst.set([d.xy[2 * a], d.xy[2 * a + 1], d.xy[2 * b], d.xy[2 * b + 1], width(e)], 5 * k);
    });
    const vao = gl.createVertexArray()!;
    gl.bindVertexArray(vao);
    gl.bindBuffer(gl.ARRAY_BUFFER, this.corner);
    gl.enableVertexAttribArray(0);
    gl.vertexAttribPointer(0, 2, gl.FLOAT, false, 0, 0);
    const buffer = gl.createBuffer()!;
    gl.bindBuffer(gl.ARRAY_BUFFER, buffer);
    gl.bufferData(gl.ARRAY_BUFFER, inst, gl.STATIC_DRAW);
    const stride = 20;
    [[1, 2, 0], [2, 2, 8], [3, 1, 16]].forEach(([loc, size, off]) => {
      gl.enableVertexAttribArray(loc);
      gl.vertexAttribPointer(loc, size, gl.FLOAT, false, stride, off);
      gl.vertexAttribDivisor(loc, 1);
    });
    gl.bindVertexArray(null);
    return { vao, buffer, count: ids.length };
  }

  /** Fit the view to the bounding box of the positions, with a margin. */
  fit(xy: Float32Array): void {
    let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
    for (let i = 0; i < xy.length; i += 2) {
      x0 = Math.min(x0, xy[i]); x1 = Math.max(x1, xy[i]);
      y0 = Math.min(y0, xy[i + 1]); y1 = Math.max(y1, xy[i + 1]);
    }
    if (!isFinite(x0)) { x0 = y0 = -1; x1 = y1 = 1; }
    this.center = [(x0 + x1) / 2, (y0 + y1) / 2];
    const w = Math.max(x1 - x0, 1e-6), h = Math.max(y1 - y0, 1e-6);
    this.scale = 0.92 * Math.min(this.canvas.width / w, this.canvas.height / h);
  }

  worldToScreen(x: number, y: number): [number, number] {
    return [(x - this.center[0]) * this.scale + this.canvas.width / 2,
      (y - this.center[1]) * this.scale + this.canvas.height / 2];
  }

  screenToWorld(px: number, py: number): [number, number] {
    return [(px - this.canvas.width / 2) / this.scale + this.center[0],
      (py - this.canvas.height / 2) / this.scale + this.center[1]];
  }

  draw(): void {
    const gl = this.gl;
    gl.viewport(0, 0, this.canvas.width, this.canvas.height);
    gl.clearColor(this.bg[0], this.bg[1], this.bg[2], 1);
    gl.clear(gl.COLOR_BUFFER_BIT);
    gl.enable(gl.BLEND);
    gl.blendFunc(gl.SRC_ALPHA, gl.ONE_MINUS_SRC_ALPHA);
    const common = (prog: WebGLProgram): void => {
      gl.useProgram(prog);
      gl.uniform2f(gl.getUniformLocation(prog, "u_center"), this.center[0], this.center[1]);
      gl.uniform1f(gl.getUniformLocation(prog, "u_scale"), this.scale);
      gl.uniform2f(gl.getUniformLocation(prog, "u_view"), this.canvas.width, this.canvas.height);
    };
    common(this.edgeProg);
    const color = gl.getUniformLocation(this.edgeProg, "u_color");
    const drawEdges = (set: EdgeSet | null, rgba: number[]): void => {
      if (!set || set.count === 0) return;
      gl.uniform4fv(color, rgba);
      gl.bindVertexArray(set.vao);
      gl.drawArraysInstanced(gl.TRIANGLES, 0, 6, set.count);
    };
    const skipOther = this.interacting && (this.otherEdges?.count ?? 0) > GraphRenderer.LOD_EDGES;
    if (!this.treeOnly && !skipOther) drawEdges(this.otherEdges, this.dark ? [0.55, 0.55, 0.6, 0.6] : [0.4, 0.4, 0.45, 0.7]);
    drawEdges(this.treeEdges, this.dark ? [0.45, 0.62, 0.9, 0.85] : [0.2, 0.33, 0.55, 0.8]);
    drawEdges(this.pathEdges, [1.0, 0.35, 0.05, 1.0]);
    common(this.nodeProg);
    gl.uniform1f(gl.getUniformLocation(this.nodeProg, "u_size"), this.nodeSize * (window.devicePixelRatio || 1));
    gl.uniform2f(gl.getUniformLocation(this.nodeProg, "u_range"), this.range[0], this.range[1]);
    gl.uniform3fv(gl.getUniformLocation(this.nodeProg, "u_fg"), this.fg);
    gl.uniform3fv(gl.getUniformLocation(this.nodeProg, "u_bg"), this.bg);
    gl.bindVertexArray(this.nodeVao);
    gl.drawArrays(gl.POINTS, 0, this.nNodes);
    gl.bindVertexArray(null);
  }

  /** Block until the GPU finished the frame (a 1-pixel read), for honest timings. */
  finish(): void {
    const px = new Uint8Array(4);
    this.gl.readPixels(0, 0, 1, 1, this.gl.RGBA, this.gl.UNSIGNED_BYTE, px);
  }
}
