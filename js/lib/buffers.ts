// Decoding the binary buffers the Python side sends (bytes traits, ptl_widgets._util.pack_columns) and
// encoding id selections back (the `selected_ids` trait of every widget).  Columns arrive as DataViews
// inside a plain object (ipywidgets buffer paths), never as JSON number lists.

export type NumColumn = { kind: "num"; values: Float32Array | Float64Array; time?: boolean };
export type CatColumn = { kind: "cat"; codes: Int32Array; categories: string[] };
export type Column = NumColumn | CatColumn;

export type PackedColumn =
  | { kind: "num"; dtype: "float32" | "float64"; data: DataView; time?: boolean }
  | { kind: "cat"; codes: DataView; categories: string[] };

type Typed = Float32Array | Float64Array | Int32Array | Uint32Array | Int16Array | Uint8Array;
type TypedCtor<T extends Typed> = { new (buffer: ArrayBuffer, byteOffset: number, length: number): T; BYTES_PER_ELEMENT: number };

/**
 * View a bytes trait (a DataView in anywidget, or undefined when empty) as a typed array.
 * Copies only when the bytes are not aligned for the element size.
 */
export function typedFrom<T extends Typed>(ctor: TypedCtor<T>, value: DataView | ArrayBuffer | null | undefined): T {
  if (value == null) return new ctor(new ArrayBuffer(0), 0, 0);
  const buf = (value instanceof DataView ? value.buffer : value) as ArrayBuffer;
  const offset = value instanceof DataView ? value.byteOffset : 0;
  const n = Math.floor(value.byteLength / ctor.BYTES_PER_ELEMENT);
  if (offset % ctor.BYTES_PER_ELEMENT === 0) return new ctor(buf, offset, n);
  return new ctor(buf.slice(offset, offset + n * ctor.BYTES_PER_ELEMENT), 0, n);
}

export function decodeColumn(p: PackedColumn): Column {
  if (p.kind === "num") {
    const values = p.dtype === "float64" ? typedFrom(Float64Array, p.data) : typedFrom(Float32Array, p.data);
    return { kind: "num", values, time: !!p.time };
  }
  return { kind: "cat", codes: typedFrom(Int32Array, p.codes), categories: p.categories };
}

export function decodeColumns(packed: Record<string, PackedColumn>): Map<string, Column> {
  const out = new Map<string, Column>();
  for (const [name, p] of Object.entries(packed ?? {})) out.set(name, decodeColumn(p));
  return out;
}

export function columnLength(c: Column): number {
  return c.kind === "num" ? c.values.length : c.codes.length;
}

/** The value of row i as a display string. */
export function formatValue(c: Column, i: number): string {
  if (c.kind === "cat") {
    const code = c.codes[i];
    return code < 0 ? "" : c.categories[code];
  }
  const v = c.values[i];
  if (!Number.isFinite(v)) return "–";
  if (c.time) return new Date(v).toISOString().replace("T", " ").slice(0, 19) + "Z";
  if (Number.isInteger(v)) return String(v);
  return Math.abs(v) >= 100 ? v.toFixed(1) : v.toFixed(3);
}

/** int64 little-endian ids (a DataView from Python) as plain numbers (exact below 2**53). */
export function decodeIds(view: DataView | null | undefined): Float64Array {
  if (!view || view.byteLength === 0) return new Float64Array(0);
  const n = Math.floor(view.byteLength / 8);
  const out = new Float64Array(n);
  for (let i = 0; i < n; i++) out[i] = Number(view.getBigInt64(i * 8, true));
  return out;
}

/** Numbers as an int64 little-endian DataView for a bytes trait. */
export function encodeIds(ids: ArrayLike<number>): DataView {
  const arr = new BigInt64Array(ids.length);
  for (let i = 0; i < ids.length; i++) arr[i] = BigInt(ids[i]);
  return new DataView(arr.buffer);
}

/** CSR-encoded tag lists: offsets (int32, n+1) into codes (int32) naming entries of `vocab`. */
export type PackedTags = { vocab: string[]; offsets: DataView; codes: DataView };

export function decodeTags(p: PackedTags | null | undefined): { vocab: string[]; offsets: Int32Array; codes: Int32Array } {
  if (!p) return { vocab: [], offsets: new Int32Array(1), codes: new Int32Array(0) };
  return { vocab: p.vocab, offsets: typedFrom(Int32Array, p.offsets), codes: typedFrom(Int32Array, p.codes) };
}
