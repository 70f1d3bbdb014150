// WebGL2 renderer of the time-splatting model (ptl_core/splat/model.py), conditioned on labels in the shader.
//
// Each Gaussian is one instanced quad over its 3-sigma box. The vertex shader evaluates the label weight
//   w_i(l) = exp(-0.5 dl^T P_i dl),  dl = wrap(l - mu_i)   (P_i the label precision, exported by Python)
// and the moving mean mu_img + B_i dl; the fragment shader evaluates the image-space Gaussian with the same
// q <= 9 cut as ptl_core.splat.raster and adds amp * w * g into a float framebuffer (additive, no sort).
// Pass 1 accumulates reflectance (RGB), pass 2 log-shading; a final pass forms
//   I = R * exp(clamp(log S, -8, 4)) * L_wb(l_S) * L_exp
// and writes sRGB. Label changes only change uniforms: no buffer upload, no kernel round trip.

import { compileProgram, GLSL_HEAD } from "./webgl";

export const MAX_LABELS = 6;
const TEX_WIDTH = 2048;

/** One Gaussian set as exported by ptl_widgets/scrubber.py: `texels` RGBA float texels per Gaussian. */
export interface SplatSet {
  records: Float32Array; // count * texels * 4
  count: number;
  texels: number;
  labels: number; // k
  periodic: boolean[];
}

const SPLAT_VS = `${GLSL_HEAD}
precision highp sampler2D;
layout(location=0) in vec2 a_corner;
uniform sampler2D u_data;
uniform int u_texels;
uniform int u_k;
uniform float u_labels[${MAX_LABELS}];
uniform float u_periodic[${MAX_LABELS}];
uniform float u_scale;       // output px per canvas px
uniform vec2 u_size;         // output width, height
uniform float u_minWeight;
out vec2 v_mean;
out vec3 v_conic;
out vec3 v_amp;

vec4 texel(int i) { return texelFetch(u_data, ivec2(i % ${TEX_WIDTH}, i / ${TEX_WIDTH}), 0); }
float value(int base, int j) { vec4 t = texel(base + j / 4); return t[j % 4]; }

void main() {
  int base = gl_InstanceID * u_texels;
  vec4 t0 = texel(base), t1 = texel(base + 1), t2 = texel(base + 2);
  vec2 mean = t0.xy;
  vec3 conic = vec3(t0.zw, t1.x);
  float half_width = t1.y;
  vec3 amp = vec3(t1.zw, t2.x);
  // label block from texel base + 3: mu (k), upper-triangular precision (k(k+1)/2), shift rows (2k)
  float dl[${MAX_LABELS}];
  for (int r = 0; r < ${MAX_LABELS}; r++) {
    if (r >= u_k) break;
    float d = u_labels[r] - value(base + 3, r);
    dl[r] = u_periodic[r] > 0.5 ? d - floor(d + 0.5) : d;
  }
  float q = 0.0;
  int p = u_k;
  for (int r = 0; r < ${MAX_LABELS}; r++) {
    if (r >= u_k) break;
    for (int c = 0; c < ${MAX_LABELS}; c++) {
      if (c >= u_k) break;
      if (c < r) continue;
      float v = value(base + 3, p);
      q += (c == r ? 1.0 : 2.0) * v * dl[r] * dl[c];
      p++;
    }
  }
  for (int r = 0; r < ${MAX_LABELS}; r++) {
    if (r >= u_k) break;
    mean.x += value(base + 3, p + r) * dl[r];
    mean.y += value(base + 3, p + u_k + r) * dl[r];
  }
  float w = exp(-0.5 * q);
  amp *= w;
  if (max(max(abs(amp.x), abs(amp.y)), abs(amp.z)) < u_minWeight) {
    gl_Position = vec4(2.0, 2.0, 2.0, 1.0);  // culled: outside the clip volume
    return;
  }
  // canvas px -> output px with pixel centres at integers in both: x' = (x + 0.5) s - 0.5
  vec2 m = (mean + 0.5) * u_scale - 0.5;
  float r = half_width * u_scale + 1.0;
  vec2 px = m + (a_corner * 2.0 - 1.0) * r;
  // pixel centre x lies at window coordinate x + 0.5; image row y is framebuffer row y (flipped on display)
  gl_Position = vec4((px + 0.5) / u_size * 2.0 - 1.0, 0.0, 1.0);
  v_mean = m;
  v_conic = conic / (u_scale * u_scale);
  v_amp = amp;
}`;

const SPLAT_FS = `${GLSL_HEAD}
in vec2 v_mean;
in vec3 v_conic;
in vec3 v_amp;
out vec4 color;
void main() {
  vec2 d = gl_FragCoord.xy - 0.5 - v_mean;
  float q = v_conic.x * d.x * d.x + 2.0 * v_conic.y * d.x * d.y + v_conic.z * d.y * d.y;
  if (q > 9.0) discard;
  color = vec4(v_amp * exp(-0.5 * q), 0.0);
}`;

const FULL_VS = `${GLSL_HEAD}
void main() {
  vec2 p = vec2(float((gl_VertexID << 1) & 2), float(gl_VertexID & 2));
  gl_Position = vec4(p * 2.0 - 1.0, 0.0, 1.0);
}`;

const COMPOSE_FS = `${GLSL_HEAD}
uniform sampler2D u_refl;
uniform sampler2D u_shade;
uniform int u_view;        // 0 image, 1 reflectance, 2 shading
uniform vec3 u_gain;       // white balance * exposure
uniform vec2 u_origin;     // viewport origin in window px
uniform vec2 u_size;
uniform highp sampler2D u_corr;  // the residual correction's factor (lib/splat_correction.ts), any size
uniform int u_useCorr;
uniform float u_relight;  // the correction's relight_weight: the render is raised to it in offset light
out vec4 color;
vec3 srgb(vec3 x) {
  x = clamp(x, 0.0, 1.0);
  return mix(12.92 * x, 1.055 * pow(x, vec3(1.0 / 2.4)) - 0.055, step(vec3(0.0031308), x));
}
void main() {
  ivec2 p = ivec2(gl_FragCoord.xy - u_origin);
  ivec2 src = ivec2(p.x, int(u_size.y) - 1 - p.y);  // top row of the image at the top of the canvas
  vec3 R = texelFetch(u_refl, src, 0).rgb;
  // grey shading is packed into all three channels, RGB shading (shading_channels=3) one per channel
  vec3 S = exp(clamp(texelFetch(u_shade, src, 0).rgb, -8.0, 4.0));
  vec3 lin = u_view == 0 ? R * S * u_gain : (u_view == 1 ? R : S);
  if (u_view == 0 && u_useCorr == 1) {
    // sampled at the pixel's centre with bilinear filtering, as cv2.resize does it on the Python side
    vec3 f = texture(u_corr, (vec2(src) + 0.5) / u_size).rgb;
    // residual.EPS: the offset light the residuals are taken in (residual.apply_log_factor)
    lin = pow(max(lin, 0.0) + 1e-3, vec3(u_relight)) * f - 1e-3;
  }
  color = vec4(srgb(lin), 1.0);
}`;

interface Target {
  fb: WebGLFramebuffer;
  tex: WebGLTexture;
}

export class SplatRenderer {
  readonly gl: WebGL2RenderingContext;
  private splatProg: WebGLProgram;
  private composeProg: WebGLProgram;
  private corner: WebGLBuffer;
  private vao: WebGLVertexArrayObject;
  private data: (WebGLTexture | null)[] = [null, null];
  private sets: (SplatSet | null)[] = [null, null];
  private targets: Target[] = [];
  private corr: WebGLTexture | null = null;
  private corrSize: [number, number] = [0, 0];
  private useCorr = false;
  private relightWeight = 1;
  private floatFormat: number;
  width = 0;
  height = 0;
  scale = 1;
  minWeight = 1e-5;

  constructor(readonly canvas: HTMLCanvasElement) {
    const gl = canvas.getContext("webgl2", { antialias: false, preserveDrawingBuffer: true, premultipliedAlpha: false });
    if (!gl) throw new Error("WebGL2 is not available");
    if (!gl.getExtension("EXT_color_buffer_float")) throw new Error("float render targets (EXT_color_buffer_float) unavailable");
    // 32-bit accumulation where float blending is supported; half floats otherwise (still blendable).
    this.floatFormat = gl.getExtension("EXT_float_blend") ? gl.RGBA32F : gl.RGBA16F;
    this.gl = gl;
    this.splatProg = compileProgram(gl, SPLAT_VS, SPLAT_FS);
    this.composeProg = compileProgram(gl, FULL_VS, COMPOSE_FS);
    this.corner = gl.createBuffer()!;
    gl.bindBuffer(gl.ARRAY_BUFFER, this.corner);
    gl.bufferData(gl.ARRAY_BUFFER, new Float32Array([0, 0, 1, 0, 1, 1, 0, 0, 1, 1, 0, 1]), gl.STATIC_DRAW);
    this.vao = gl.createVertexArray()!;
    gl.bindVertexArray(this.vao);
    gl.enableVertexAttribArray(0);
    gl.vertexAttribPointer(0, 2, gl.FLOAT, false, 0, 0);
    gl.bindVertexArray(null);
  }

  get precision(): string {
    return this.floatFormat === this.gl.RGBA32F ? "float32" : "float16";
  }

  /** Upload a Gaussian set: 0 reflectance, 1 shading. */
  setSet(which: 0 | 1, set: SplatSet): void {
    const gl = this.gl;
    if (set.labels > MAX_LABELS) throw new Error(`at most ${MAX_LABELS} labels per Gaussian set (got ${set.labels})`);
    if (this.data[which]) gl.deleteTexture(this.data[which]);
    const nTexels = set.count * set.texels;
    const rows = Math.max(1, Math.ceil(nTexels / TEX_WIDTH));
    const padded = new Float32Array(rows * TEX_WIDTH * 4);
    padded.set(set.records.subarray(0, nTexels * 4));
    const tex = gl.createTexture()!;
    gl.bindTexture(gl.TEXTURE_2D, tex);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA32F, TEX_WIDTH, rows, 0, gl.RGBA, gl.FLOAT, padded);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
    this.data[which] = tex;
    this.sets[which] = set;
  }

  /** Output size in pixels and the output-per-canvas pixel scale. */
  setSize(width: number, height: number, scale: number): void {
    const gl = this.gl;
    this.width = width;
    this.height = height;
    this.scale = scale;
    for (const t of this.targets) {
      gl.deleteFramebuffer(t.fb);
      gl.deleteTexture(t.tex);
    }
    this.targets = [0, 1].map(() => {
      const tex = gl.createTexture()!;
      gl.bindTexture(gl.TEXTURE_2D, tex);
      gl.texStorage2D(gl.TEXTURE_2D, 1, this.floatFormat, width, height);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
      const fb = gl.createFramebuffer()!;
      gl.bindFramebuffer(gl.FRAMEBUFFER, fb);
      gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, tex, 0);
      if (gl.checkFramebufferStatus(gl.FRAMEBUFFER) !== gl.FRAMEBUFFER_COMPLETE) {
        throw new Error("float framebuffer incomplete");
      }
      return { fb, tex };
    });
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  }

  /** The image view (raised to `relightWeight`, in the residuals' offset light) multiplied by `factor` (RGBA
   * float, `width` x `height`, top row first), or not (null). */
  setCorrection(factor: Float32Array | null, width = 0, height = 0, relightWeight = 1): void {
    const gl = this.gl;
    this.useCorr = factor !== null;
    this.relightWeight = relightWeight;
    if (!factor) return;
    if (!this.corr || this.corrSize[0] !== width || this.corrSize[1] !== height) {
      if (this.corr) gl.deleteTexture(this.corr);
      this.corr = gl.createTexture()!;
      gl.bindTexture(gl.TEXTURE_2D, this.corr);
      // half floats filter linearly in core WebGL2 (32-bit float textures would need an extension)
      gl.texStorage2D(gl.TEXTURE_2D, 1, gl.RGBA16F, width, height);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.LINEAR);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.LINEAR);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
      this.corrSize = [width, height];
    }
    gl.bindTexture(gl.TEXTURE_2D, this.corr);
    gl.texSubImage2D(gl.TEXTURE_2D, 0, 0, 0, width, height, gl.RGBA, gl.FLOAT, factor);
  }

  private accumulate(which: 0 | 1, labels: number[]): void {
    const gl = this.gl;
    const set = this.sets[which];
    gl.bindFramebuffer(gl.FRAMEBUFFER, this.targets[which].fb);
    gl.viewport(0, 0, this.width, this.height);
    gl.clearColor(0, 0, 0, 0);
    gl.clear(gl.COLOR_BUFFER_BIT);
    if (!set || set.count === 0) return;
    const prog = this.splatProg;
    gl.useProgram(prog);
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_2D, this.data[which]);
    const u = (n: string) => gl.getUniformLocation(prog, n);
    gl.uniform1i(u("u_data"), 0);
    gl.uniform1i(u("u_texels"), set.texels);
    gl.uniform1i(u("u_k"), set.labels);
    const lab = new Float32Array(MAX_LABELS);
    const per = new Float32Array(MAX_LABELS);
    for (let i = 0; i < set.labels; i++) {
      lab[i] = labels[i];
      per[i] = set.periodic[i] ? 1 : 0;
    }
    gl.uniform1fv(u("u_labels"), lab);
    gl.uniform1fv(u("u_periodic"), per);
    gl.uniform1f(u("u_scale"), this.scale);
    gl.uniform2f(u("u_size"), this.width, this.height);
    gl.uniform1f(u("u_minWeight"), this.minWeight);
    gl.enable(gl.BLEND);
    gl.blendEquation(gl.FUNC_ADD);
    gl.blendFunc(gl.ONE, gl.ONE);
    gl.bindVertexArray(this.vao);
    gl.drawArraysInstanced(gl.TRIANGLES, 0, 6, set.count);
    gl.bindVertexArray(null);
    gl.disable(gl.BLEND);
  }

  /**
   * Render both sets at their label vectors, then draw `views` side by side into the canvas
   * (0 image, 1 reflectance, 2 shading). The canvas must be views.length * width wide.
   */
  render(reflLabels: number[], shadeLabels: number[], gain: [number, number, number], views: number[]): void {
    const gl = this.gl;
    this.accumulate(0, reflLabels);
    this.accumulate(1, shadeLabels);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    const prog = this.composeProg;
    gl.useProgram(prog);
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_2D, this.targets[0].tex);
    gl.activeTexture(gl.TEXTURE1);
    gl.bindTexture(gl.TEXTURE_2D, this.targets[1].tex);
    const u = (n: string) => gl.getUniformLocation(prog, n);
    gl.uniform1i(u("u_refl"), 0);
    gl.uniform1i(u("u_shade"), 1);
    gl.activeTexture(gl.TEXTURE2);
    gl.bindTexture(gl.TEXTURE_2D, this.useCorr ? this.corr : null);
    gl.uniform1i(u("u_corr"), 2);
    gl.uniform1i(u("u_useCorr"), this.useCorr ? 1 : 0);
    gl.uniform1f(u("u_relight"), this.relightWeight);
    gl.uniform3f(u("u_gain"), gain[0], gain[1], gain[2]);
    gl.uniform2f(u("u_size"), this.width, this.height);
    gl.bindVertexArray(this.vao);
    views.forEach((view, k) => {
      gl.viewport(k * this.width, 0, this.width, this.height);
      gl.uniform1i(u("u_view"), view);
      gl.uniform2f(u("u_origin"), k * this.width, 0);
      gl.drawArrays(gl.TRIANGLES, 0, 3);
    });
    gl.bindVertexArray(null);
  }

  /** Wait for the frame (a 1-pixel read): honest frame times. */
  finish(): void {
    const px = new Uint8Array(4);
    this.gl.readPixels(0, 0, 1, 1, this.gl.RGBA, this.gl.UNSIGNED_BYTE, px);
  }

  /** RGBA pixels of the canvas, top row first (for tests). */
  readPixels(): Uint8Array {
    const gl = this.gl;
    const w = this.canvas.width, h = this.canvas.height;
    const raw = new Uint8Array(w * h * 4);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, raw);
    const out = new Uint8Array(raw.length);
    for (let y = 0; y < h; y++) out.set(raw.subarray((h - 1 - y) * w * 4, (h - y) * w * 4), y * w * 4);
    return out;
  }
}
