// Small WebGL2 and binary-trait helpers shared by the graph view and the splat scrubber.

/** Compile and link a WebGL2 program; throws with the driver's log so a shader typo is visible. */
export function compileProgram(gl: WebGL2RenderingContext, vertex: string, fragment: string): WebGLProgram {
  const make = (type: number, src: string): WebGLShader => {
    const sh = gl.createShader(type)!;
    gl.shaderSource(sh, src);
    gl.compileShader(sh);
    if (!gl.getShaderParameter(sh, gl.COMPILE_STATUS)) {
      throw new Error(`shader compile failed: ${gl.getShaderInfoLog(sh)}`);
    }
    return sh;
  };
  const prog = gl.createProgram()!;
  gl.attachShader(prog, make(gl.VERTEX_SHADER, vertex));
  gl.attachShader(prog, make(gl.FRAGMENT_SHADER, fragment));
  gl.linkProgram(prog);
  if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) {
    throw new Error(`program link failed: ${gl.getProgramInfoLog(prog)}`);
  }
  return prog;
}

type Typed = Float32Array | Float64Array | Int32Array | Uint32Array | Uint8Array;
type TypedCtor<T extends Typed> = { new (buffer: ArrayBuffer, byteOffset: number, length: number): T; BYTES_PER_ELEMENT: number };

/**
 * View a bytes trait (a DataView in anywidget, or undefined when empty) as a typed array.
 * Copies only when the bytes are not aligned for the element size.
 */
export function typedFrom<T extends Typed>(ctor: TypedCtor<T>, value: DataView | ArrayBuffer | null | undefined): T {
  if (value == null) return new ctor(new ArrayBuffer(0), 0, 0);
  const buf = value instanceof DataView ? value.buffer : value;
  const offset = value instanceof DataView ? value.byteOffset : 0;
  const bytes = value instanceof DataView ? value.byteLength : value.byteLength;
  const n = Math.floor(bytes / ctor.BYTES_PER_ELEMENT);
  if (offset % ctor.BYTES_PER_ELEMENT === 0) return new ctor(buf as ArrayBuffer, offset, n);
  const copy = new Uint8Array(bytes);
  copy.set(new Uint8Array(buf as ArrayBuffer, offset, bytes));
  return new ctor(copy.buffer, 0, n);
}

/** Viridis, 8 stops (matplotlib), as GLSL and as a JS function for the legend. */
export const VIRIDIS: [number, number, number][] = [
  [0.267, 0.005, 0.329], [0.275, 0.194, 0.497], [0.213, 0.359, 0.552], [0.153, 0.498, 0.558],
  [0.122, 0.633, 0.531], [0.29, 0.758, 0.428], [0.626, 0.855, 0.223], [0.993, 0.906, 0.144],
];

export const VIRIDIS_GLSL = `
vec3 viridis(float t) {
  const vec3 c[8] = vec3[8](${VIRIDIS.map((c) => `vec3(${c.map((v) => v.toFixed(3)).join(",")})`).join(",")});
  float x = clamp(t, 0.0, 1.0) * 7.0;
  int i = int(min(floor(x), 6.0));
  return mix(c[i], c[i + 1], x - float(i));
}`;

export function viridisCss(t: number): string {
  const x = Math.min(Math.max(t, 0), 1) * 7;
  const i = Math.min(Math.floor(x), 6);
  const f = x - i;
  const c = VIRIDIS[i].map((v, k) => Math.round(255 * (v + (VIRIDIS[i + 1][k] - v) * f)));
  return `rgb(${c[0]},${c[1]},${c[2]})`;
}
