/**
 * A small ONNX interpreter in plain TypeScript for the step graphs: it runs a character's first
 * frames while onnxruntime-web's wasm is still starting (its 15 MB fetched, compiled and
 * instantiated, its threads started: 1-2 s on a busy 2-core machine, against 0.1 s for this
 * file to parse a model), then the worker hands the character to onnxruntime (worker.ts).
 *
 * Why by hand: no kept library runs ONNX in JavaScript without wasm (onnxruntime-web's JS
 * backends are gone), and the step graphs use a small, fixed set of operators on [batch, width]
 * tensors. What it reads is the file onnxruntime runs, so there is no second model definition:
 * tests/graph.test.ts holds it to the PyTorch fixtures with the same tolerances as onnxruntime.
 *
 * - `parseGraph(bytes, file)`: decodes the protobuf (ModelProto -> GraphProto: nodes,
 *   initializers, inputs, outputs; raw_data tensors of float, float16, double, int8/16/32/64,
 *   uint8, bool), checks every operator is one it runs (else GraphError: the caller waits for
 *   onnxruntime), and folds every node whose inputs are all constant (the int8 weights
 *   dequantised, transposed and reshaped once, the shape arithmetic of the exporter).
 * - `graphRunner(graph, model)`: the rollout's RunStep over it.
 *
 * Tensors: floats in Float32Array (every op rounds to float32 as onnxruntime's do), integers
 * in Float64Array (int64 values exact to 2^53, enough for shapes, axes and indices; the
 * exporter's INT64_MAX "to the end" bounds are clamped anyway). Opset 13-17 semantics.
 * It allocates per run; it runs only until the model's onnxruntime session is made.
 */
import type { ModelEntry } from '../core/manifest';
import type { RunStep, StepInputs, StepOutputs } from '../core/rollout';

export class GraphError extends Error {
  constructor(message: string) {
    super(message);
    this.name = 'GraphError';
  }
}

interface Tensor {
  float: boolean; // Float32Array data, else integers in a Float64Array
  data: Float32Array | Float64Array;
  dims: number[];
}

interface Attr {
  f?: number;
  i?: number;
  s?: string;
  t?: Tensor;
  floats?: number[];
  ints?: number[];
}

interface Node {
  op: string;
  inputs: string[];
  outputs: string[];
  attrs: Map<string, Attr>;
}

export interface Graph {
  file: string;
  inputs: string[];
  outputs: string[];
  /** values known before any run: initializers and folded nodes */
  constants: Map<string, Tensor>;
  /** the nodes left to run, in order (an ONNX graph's nodes are topologically sorted) */
  nodes: Node[];
}

// --- protobuf wire format (only what ModelProto needs) ---

class Reader {
  p: number;
  constructor(readonly b: Uint8Array, readonly file: string, start = 0, readonly end = b.length) {
    this.p = start;
  }
  fail(what: string): never {
    throw new GraphError(`${this.file}: not an ONNX model (${what} at byte ${this.p})`);
  }
  varint(): number {
    const b = this.b, start = this.p;
    let x = 0, mul = 1, n = 0, byte: number;
    do {
      if (this.p >= this.end || n >= 10) this.fail('bad varint');
      byte = b[this.p++];
      x += (byte & 0x7f) * mul;
      mul *= 128;
      n++;
    } while (byte & 0x80);
    if (n <= 7) return x;
    let v = 0n; // a negative int64 is 10 bytes of two's complement
    for (let i = n - 1; i >= 0; i--) v = (v << 7n) | BigInt(b[start + i] & 0x7f);
    return Number(BigInt.asIntN(64, v));
  }
  bytes(): [number, number] {
    const n = this.varint();
    if (n < 0 || this.p + n > this.end) this.fail('field past the end');
    const s = this.p;
    this.p += n;
    return [s, this.p];
  }
  sub(): Reader {
    const [s, e] = this.bytes();
    return new Reader(this.b, this.file, s, e);
  }
  string(): string {
    const [s, e] = this.bytes();
    return new TextDecoder().decode(this.b.subarray(s, e));
  }
  f32(): number {
    if (this.p + 4 > this.end) this.fail('float past the end');
    const v = new DataView(this.b.buffer, this.b.byteOffset + this.p, 4).getFloat32(0, true);
    this.p += 4;
    return v;
  }
  skip(wire: number): void {
    if (wire === 0) this.varint();
    else if (wire === 1) this.p += 8;
    else if (wire === 2) this.bytes();
    else if (wire === 5) this.p += 4;
    else this.fail(`wire type ${wire}`);
    if (this.p > this.end) this.fail('field past the end');
  }
  /** each field: its number and wire type, the reader positioned at its value */
  *fields(): Generator<[number, number]> {
    while (this.p < this.end) {
      const key = this.varint();
      yield [Math.floor(key / 8), key & 7];
    }
  }
  /** a repeated scalar field, packed (wire 2) or not */
  repeated(wire: number, one: () => number, out: number[]): void {
    if (wire !== 2) {
      out.push(one());
      return;
    }
    const [s, e] = this.bytes();
    const end = this.p;
    this.p = s;
    while (this.p < e) out.push(one());
    this.p = end;
  }
}

/** the largest tensor it makes (elements): a corrupt shape is an error, not an out-of-memory */
const MAX_ELEMENTS = 1 << 26;

const FLOAT = 1, UINT8 = 2, INT8 = 3, UINT16 = 4, INT16 = 5, INT32 = 6, INT64 = 7, BOOL = 9, FLOAT16 = 10, DOUBLE = 11, UINT32 = 12, BFLOAT16 = 16;

function half(h: number): number {
  const e = (h >> 10) & 0x1f, m = h & 0x3ff, s = h & 0x8000 ? -1 : 1;
  if (e === 0) return s * m * 2 ** -24;
  if (e === 31) return m ? NaN : s * Infinity;
  return s * (1 + m / 1024) * 2 ** (e - 15);
}

function tensorOf(r: Reader): Tensor {
  const dims: number[] = [];
  let type = 0, raw: [number, number] | null = null;
  const floats: number[] = [], ints: number[] = [];
  for (const [f, w] of r.fields()) {
    if (f === 1) r.repeated(w, () => r.varint(), dims);
    else if (f === 2) type = r.varint();
    else if (f === 4) r.repeated(w, () => r.f32(), floats);
    else if (f === 5 || f === 7) r.repeated(w, () => r.varint(), ints);
    else if (f === 9) raw = r.bytes();
    else if (f === 13) r.fail('external tensor data');
    else if (f === 14) {
      if (r.varint() === 1) r.fail('external tensor data');
    } else r.skip(w);
  }
  let n = 1;
  for (const d of dims) {
    if (!Number.isSafeInteger(d) || d < 0) r.fail(`tensor dimension ${d}`);
    n *= d;
  }
  if (n > MAX_ELEMENTS) r.fail(`tensor of ${n} elements`);
  const float = type === FLOAT || type === FLOAT16 || type === DOUBLE || type === BFLOAT16;
  const data = float ? new Float32Array(n) : new Float64Array(n);
  if (raw) {
    const size = ({ [FLOAT]: 4, [UINT8]: 1, [INT8]: 1, [UINT16]: 2, [INT16]: 2, [INT32]: 4, [INT64]: 8, [BOOL]: 1, [FLOAT16]: 2, [DOUBLE]: 8, [UINT32]: 4, [BFLOAT16]: 2 } as Record<number, number>)[type];
    if (!size) r.fail(`tensor type ${type}`);
    if (raw[1] - raw[0] !== n * size) r.fail(`tensor of ${n} x ${size} bytes with ${raw[1] - raw[0]} bytes of data`);
    const off = r.b.byteOffset + raw[0], v = new DataView(r.b.buffer, off, raw[1] - raw[0]);
    if (type === INT8) data.set(new Int8Array(r.b.buffer, off, n)); // the weights: views, not a loop
    else if (type === UINT8 || type === BOOL) data.set(new Uint8Array(r.b.buffer, off, n));
    else if (type === FLOAT && off % 4 === 0) data.set(new Float32Array(r.b.buffer, off, n));
    else for (let i = 0; i < n; i++) {
      switch (type) {
        case FLOAT: data[i] = v.getFloat32(4 * i, true); break;
        case FLOAT16: data[i] = half(v.getUint16(2 * i, true)); break;
        case BFLOAT16: data[i] = new Float32Array(new Uint32Array([v.getUint16(2 * i, true) << 16]).buffer)[0]; break;
        case DOUBLE: data[i] = v.getFloat64(8 * i, true); break;
        case UINT8: case BOOL: data[i] = v.getUint8(i); break;
        case INT8: data[i] = v.getInt8(i); break;
        case UINT16: data[i] = v.getUint16(2 * i, true); break;
        case INT16: data[i] = v.getInt16(2 * i, true); break;
        case INT32: data[i] = v.getInt32(4 * i, true); break;
        case UINT32: data[i] = v.getUint32(4 * i, true); break;
        case INT64: data[i] = Number(v.getBigInt64(8 * i, true)); break;
      }
    }
  } else {
    const src = type === FLOAT ? floats : ints;
    if (type === FLOAT16 || type === BFLOAT16 || type === DOUBLE) r.fail(`tensor type ${type} without raw data`);
    if (src.length !== n) r.fail(`tensor of ${n} elements with ${src.length} values`);
    data.set(src);
  }
  return { float, data, dims };
}

function nodeOf(r: Reader): Node {
  const node: Node = { op: '', inputs: [], outputs: [], attrs: new Map() };
  let domain = '';
  for (const [f, w] of r.fields()) {
    if (f === 1) node.inputs.push(r.string());
    else if (f === 2) node.outputs.push(r.string());
    else if (f === 4) node.op = r.string();
    else if (f === 7) domain = r.string();
    else if (f === 5) {
      const a = r.sub();
      const attr: Attr = {};
      let name = '';
      for (const [g, v] of a.fields()) {
        if (g === 1) name = a.string();
        else if (g === 2) attr.f = a.f32();
        else if (g === 3) attr.i = a.varint();
        else if (g === 4) attr.s = a.string();
        else if (g === 5) attr.t = tensorOf(a.sub());
        else if (g === 7) a.repeated(v, () => a.f32(), (attr.floats ??= []));
        else if (g === 8) a.repeated(v, () => a.varint(), (attr.ints ??= []));
        else a.skip(v);
      }
      node.attrs.set(name, attr);
    } else r.skip(w);
  }
  if (domain && domain !== 'ai.onnx') r.fail(`operator domain "${domain}"`);
  return node;
}

function valueName(r: Reader): string {
  let name = '';
  for (const [f, w] of r.fields()) {
    if (f === 1) name = r.string();
    else r.skip(w);
  }
  return name;
}

// --- shapes and broadcasting ---

const size = (dims: number[]) => dims.reduce((a, b) => a * b, 1);
const strides = (dims: number[]) => {
  const s = new Array<number>(dims.length);
  for (let i = dims.length - 1, k = 1; i >= 0; i--) {
    s[i] = k;
    k *= dims[i];
  }
  return s;
};
const axis = (a: number, rank: number, file: string) => {
  const x = a < 0 ? a + rank : a;
  if (!(x >= 0 && x < rank)) throw new GraphError(`${file}: axis ${a} of a rank-${rank} tensor`);
  return x;
};
const ints = (t: Tensor) => Array.from(t.data, (x) => Math.trunc(x));
const make = (float: boolean, dims: number[]): Tensor => {
  const n = size(dims);
  if (!(Number.isSafeInteger(n) && n >= 0 && n <= MAX_ELEMENTS)) throw new GraphError(`a tensor of shape [${dims}]`);
  return { float, dims, data: float ? new Float32Array(n) : new Float64Array(n) };
};

/** numpy broadcasting of several tensors: the output dims and each input's strides over them */
function broadcast(ts: Tensor[], file: string): { dims: number[]; st: number[][] } {
  const rank = Math.max(...ts.map((t) => t.dims.length));
  const dims = new Array<number>(rank).fill(1);
  for (const t of ts) {
    for (let i = 0; i < t.dims.length; i++) {
      const j = rank - t.dims.length + i, d = t.dims[i];
      if (d !== 1) {
        if (dims[j] !== 1 && dims[j] !== d) throw new GraphError(`${file}: shapes [${ts.map((x) => x.dims).join('] [')}] do not broadcast`);
        dims[j] = d;
      }
    }
  }
  const st = ts.map((t) => {
    const own = strides(t.dims), s = new Array<number>(rank).fill(0);
    for (let i = 0; i < t.dims.length; i++) if (t.dims[i] !== 1) s[rank - t.dims.length + i] = own[i];
    return s;
  });
  return { dims, st };
}

/** out[i] = f(a[ia], b[ib]) over the broadcast of a and b */
function binary(a: Tensor, b: Tensor, float: boolean, f: (x: number, y: number) => number, file: string): Tensor {
  const { dims, st } = broadcast([a, b], file);
  const out = make(float, dims), o = out.data, x = a.data, y = b.data, n = o.length;
  if (a.dims.length === b.dims.length && size(a.dims) === n && size(b.dims) === n) {
    for (let i = 0; i < n; i++) o[i] = f(x[i], y[i]);
    return out;
  }
  const rank = dims.length, idx = new Array<number>(rank).fill(0), sa = st[0], sb = st[1];
  let ia = 0, ib = 0;
  for (let i = 0; i < n; i++) {
    o[i] = f(x[ia], y[ib]);
    for (let d = rank - 1; d >= 0; d--) { // odometer: no division per element
      if (++idx[d] < dims[d]) {
        ia += sa[d];
        ib += sb[d];
        break;
      }
      idx[d] = 0;
      ia -= sa[d] * (dims[d] - 1);
      ib -= sb[d] * (dims[d] - 1);
    }
  }
  return out;
}

function unary(a: Tensor, f: (x: number) => number): Tensor {
  const out = make(a.float, [...a.dims]), o = out.data, x = a.data;
  for (let i = 0; i < x.length; i++) o[i] = f(x[i]);
  return out;
}

/** y[..., m, n] = sum_k a[..., m, k] b[..., k, n] (batch dims broadcast; 1-D operands as numpy) */
function matmul(a: Tensor, b: Tensor, file: string): Tensor {
  const ad = a.dims.length === 1 ? [1, a.dims[0]] : a.dims, bd = b.dims.length === 1 ? [b.dims[0], 1] : b.dims;
  const M = ad[ad.length - 2], K = ad[ad.length - 1], N = bd[bd.length - 1];
  if (bd[bd.length - 2] !== K) throw new GraphError(`${file}: MatMul of [${a.dims}] and [${b.dims}]`);
  const ab = { ...a, dims: ad.slice(0, -2) }, bb = { ...b, dims: bd.slice(0, -2) };
  const { dims: batch, st } = broadcast([ab, bb], file);
  const nb = size(batch), out = make(true, [...batch, M, N]), o = out.data, x = a.data, y = b.data;
  const acc = new Float64Array(N);
  for (let t = 0; t < nb; t++) {
    let oa = 0, ob = 0; // the batch element's offsets
    for (let d = 0, rem = t; d < batch.length; d++) {
      const s = size(batch.slice(d + 1)), i = Math.floor(rem / s);
      rem -= i * s;
      oa += i * st[0][d];
      ob += i * st[1][d];
    }
    oa *= M * K;
    ob *= K * N;
    for (let m = 0; m < M; m++) {
      acc.fill(0);
      for (let k = 0; k < K; k++) {
        const v = x[oa + m * K + k];
        if (v === 0) continue;
        const row = ob + k * N;
        for (let n = 0; n < N; n++) acc[n] += v * y[row + n];
      }
      o.set(acc, (t * M + m) * N);
    }
  }
  if (a.dims.length === 1 || b.dims.length === 1) {
    out.dims = [...batch, ...(a.dims.length === 1 ? [] : [M]), ...(b.dims.length === 1 ? [] : [N])];
  }
  return out;
}

/** Gemm: alpha * A' B' + beta * C, A' = A or its transpose, as B' */
function gemm(a: Tensor, b: Tensor, c: Tensor | undefined, at: Node['attrs'], file: string): Tensor {
  const ta = at.get('transA')?.i ?? 0, tb = at.get('transB')?.i ?? 0;
  const alpha = at.get('alpha')?.f ?? 1, beta = at.get('beta')?.f ?? 1;
  if (a.dims.length !== 2 || b.dims.length !== 2) throw new GraphError(`${file}: Gemm of [${a.dims}] and [${b.dims}]`);
  const M = ta ? a.dims[1] : a.dims[0], K = ta ? a.dims[0] : a.dims[1], N = tb ? b.dims[0] : b.dims[1];
  if ((tb ? b.dims[1] : b.dims[0]) !== K) throw new GraphError(`${file}: Gemm of [${a.dims}] and [${b.dims}]`);
  const out = make(true, [M, N]), o = out.data, x = a.data, y = b.data;
  // strides of A'[m, k] and B'[k, n] in the stored layouts
  const am = ta ? 1 : K, ak = ta ? M : 1, bk = tb ? 1 : N, bn = tb ? K : 1;
  for (let m = 0; m < M; m++) {
    for (let n = 0; n < N; n++) {
      let s = 0;
      for (let k = 0, i = m * am, j = n * bn; k < K; k++, i += ak, j += bk) s += x[i] * y[j];
      o[m * N + n] = alpha * s;
    }
  }
  if (c && beta !== 0) {
    const cc = binary(out, c, true, (p, q) => p + beta * q, file);
    if (cc.dims.join() !== out.dims.join()) throw new GraphError(`${file}: Gemm's C [${c.dims}] does not broadcast to [${out.dims}]`);
    return cc;
  }
  return out;
}

function transpose(a: Tensor, perm: number[] | undefined): Tensor {
  const r = a.dims.length, p = perm ?? [...Array(r).keys()].reverse();
  const dims = p.map((i) => a.dims[i]), out = make(a.float, dims), o = out.data, x = a.data;
  const sa = strides(a.dims), s = p.map((i) => sa[i]), idx = new Array<number>(r).fill(0);
  let j = 0;
  for (let i = 0; i < o.length; i++) {
    o[i] = x[j];
    for (let d = r - 1; d >= 0; d--) {
      if (++idx[d] < dims[d]) {
        j += s[d];
        break;
      }
      idx[d] = 0;
      j -= s[d] * (dims[d] - 1);
    }
  }
  return out;
}

/** the elements of `a` at the given index ranges per axis (start, step, count) */
function gatherRanges(a: Tensor, start: number[], step: number[], count: number[]): Tensor {
  const r = a.dims.length, out = make(a.float, count), o = out.data, x = a.data, sa = strides(a.dims);
  if (o.length === 0) return out;
  const idx = new Array<number>(r).fill(0);
  let j = 0;
  for (let d = 0; d < r; d++) j += start[d] * sa[d];
  for (let i = 0; i < o.length; i++) {
    o[i] = x[j];
    for (let d = r - 1; d >= 0; d--) {
      if (++idx[d] < count[d]) {
        j += step[d] * sa[d];
        break;
      }
      idx[d] = 0;
      j -= step[d] * sa[d] * (count[d] - 1);
    }
  }
  return out;
}

function slice(a: Tensor, starts: number[], ends: number[], axes: number[] | undefined, steps: number[] | undefined, file: string): Tensor {
  const r = a.dims.length, start = new Array<number>(r).fill(0), step = new Array<number>(r).fill(1), count = [...a.dims];
  starts.forEach((s0, k) => {
    const d = axis(axes ? axes[k] : k, r, file), n = a.dims[d], st = steps ? steps[k] : 1;
    if (st === 0) throw new GraphError(`${file}: Slice step 0`);
    let s = s0 < 0 ? s0 + n : s0, e = ends[k] < 0 ? ends[k] + n : ends[k];
    if (st > 0) {
      s = Math.min(Math.max(s, 0), n);
      e = Math.min(Math.max(e, 0), n);
      count[d] = Math.max(0, Math.ceil((e - s) / st));
    } else {
      s = Math.min(Math.max(s, -1), n - 1);
      e = Math.min(Math.max(e, -1), n - 1);
      count[d] = Math.max(0, Math.ceil((s - e) / -st));
    }
    start[d] = s;
    step[d] = st;
  });
  return gatherRanges(a, start, step, count);
}

function reduce(a: Tensor, axesIn: number[] | undefined, keep: boolean, noopEmpty: boolean, init: number,
  add: (acc: number, x: number) => number, fin: (acc: number) => number, file: string): Tensor {
  const r = a.dims.length;
  if (axesIn && axesIn.length === 0 && noopEmpty) return a;
  const axes = new Set((axesIn && axesIn.length ? axesIn : [...Array(r).keys()]).map((x) => axis(x, r, file)));
  const kept = a.dims.map((d, i) => (axes.has(i) ? 1 : d));
  const out = make(a.float, kept), acc = new Float64Array(out.data.length).fill(init), x = a.data;
  const so = strides(kept), idx = new Array<number>(r).fill(0);
  let j = 0;
  for (let i = 0; i < x.length; i++) {
    acc[j] = add(acc[j], x[i]);
    for (let d = r - 1; d >= 0; d--) {
      if (++idx[d] < a.dims[d]) {
        if (!axes.has(d)) j += so[d];
        break;
      }
      idx[d] = 0;
      if (!axes.has(d)) j -= so[d] * (a.dims[d] - 1);
    }
  }
  for (let i = 0; i < acc.length; i++) out.data[i] = fin(acc[i]);
  if (!keep) out.dims = a.dims.filter((_, i) => !axes.has(i));
  return out;
}

function concat(ts: Tensor[], ax: number, file: string): Tensor {
  const r = ts[0].dims.length, d = axis(ax, r, file);
  for (const t of ts) {
    if (t.dims.length !== r || t.dims.some((x, i) => i !== d && x !== ts[0].dims[i])) {
      throw new GraphError(`${file}: Concat of [${ts.map((x) => x.dims).join('] [')}] on axis ${ax}`);
    }
  }
  const dims = [...ts[0].dims];
  dims[d] = ts.reduce((s, t) => s + t.dims[d], 0);
  const out = make(ts.every((t) => t.float), dims), o = out.data;
  const outer = size(dims.slice(0, d)), inner = size(dims.slice(d + 1)), row = dims[d] * inner;
  let off = 0;
  for (const t of ts) {
    const w = t.dims[d] * inner;
    for (let i = 0; i < outer; i++) o.set(t.data.subarray(i * w, (i + 1) * w), i * row + off);
    off += w;
  }
  return out;
}

function reshape(a: Tensor, shape: number[], allowZero: boolean, file: string): Tensor {
  const dims = shape.map((s, i) => (s === 0 && !allowZero ? a.dims[i] : s));
  const free = dims.indexOf(-1);
  if (free >= 0) {
    const known = size(dims.filter((_, i) => i !== free));
    dims[free] = known ? size(a.dims) / known : 0;
  }
  if (dims.some((x) => !Number.isInteger(x) || x < 0) || size(dims) !== size(a.dims)) {
    throw new GraphError(`${file}: Reshape of [${a.dims}] to [${shape}]`);
  }
  return { float: a.float, data: a.data, dims };
}

const elu = (alpha: number) => (x: number) => (x >= 0 ? x : alpha * (Math.exp(x) - 1));

/** The operators the interpreter runs, those the shipped step graphs use: each from its inputs
 * (undefined for an omitted one). Any other operator is a GraphError at parse. */
const OPS: Record<string, (x: (Tensor | undefined)[], at: Node['attrs'], file: string) => Tensor[]> = {
  Constant: (_x, at, file) => {
    const a = at.get('value') ?? at.get('value_float') ?? at.get('value_floats') ?? at.get('value_int') ?? at.get('value_ints');
    if (a?.t) return [a.t];
    if (a?.f !== undefined) return [{ float: true, data: Float32Array.of(a.f), dims: [] }];
    if (a?.floats) return [{ float: true, data: Float32Array.from(a.floats), dims: [a.floats.length] }];
    if (a?.i !== undefined) return [{ float: false, data: Float64Array.of(a.i), dims: [] }];
    if (a?.ints) return [{ float: false, data: Float64Array.from(a.ints), dims: [a.ints.length] }];
    throw new GraphError(`${file}: Constant without a value`);
  },
  Cast: ([a], at, file) => {
    const to = at.get('to')?.i;
    if (to === FLOAT || to === DOUBLE) return [{ float: true, data: a!.float ? a!.data : Float32Array.from(a!.data), dims: a!.dims }];
    if (to === INT64 || to === INT32) return [{ float: false, data: a!.float ? Float64Array.from(a!.data, Math.trunc) : a!.data, dims: a!.dims }];
    if (to === BOOL) return [{ float: false, data: Float64Array.from(a!.data, (v) => (v !== 0 ? 1 : 0)), dims: a!.dims }];
    throw new GraphError(`${file}: Cast to type ${to}`);
  },
  Add: ([a, b], _at, file) => [binary(a!, b!, a!.float || b!.float, (p, q) => p + q, file)],
  Sub: ([a, b], _at, file) => [binary(a!, b!, a!.float || b!.float, (p, q) => p - q, file)],
  Mul: ([a, b], _at, file) => [binary(a!, b!, a!.float || b!.float, (p, q) => p * q, file)],
  Div: ([a, b], _at, file) => {
    const float = a!.float || b!.float;
    return [binary(a!, b!, float, float ? (p, q) => p / q : (p, q) => Math.trunc(p / q), file)];
  },
  Mod: ([a, b], at, file) => {
    const fmod = (at.get('fmod')?.i ?? 0) === 1, float = a!.float || b!.float;
    if (float && !fmod) throw new GraphError(`${file}: Mod of floats needs fmod=1`);
    return [binary(a!, b!, float, fmod ? (p, q) => p % q : (p, q) => p - Math.floor(p / q) * q, file)];
  },
  Pow: ([a, b], _at, file) => [binary(a!, b!, a!.float, (p, q) => p ** q, file)],
  Max: (xs, _at, file) => [xs.slice(1).reduce((m, t) => binary(m!, t!, m!.float || t!.float, Math.max, file), xs[0])!],
  Neg: ([a]) => [unary(a!, (v) => -v)],
  Exp: ([a]) => [unary(a!, Math.exp)],
  Sqrt: ([a]) => [unary(a!, Math.sqrt)],
  Reciprocal: ([a]) => [unary(a!, (v) => 1 / v)],
  Elu: ([a], at) => [unary(a!, elu(at.get('alpha')?.f ?? 1))],
  Clip: ([a, lo, hi]) => {
    const l = lo ? lo.data[0] : -Infinity, h = hi ? hi.data[0] : Infinity;
    return [unary(a!, (v) => (v < l ? l : v > h ? h : v))];
  },
  Softmax: ([a], at, file) => {
    const r = a!.dims.length, d = axis(at.get('axis')?.i ?? -1, r, file);
    const n = a!.dims[d], inner = size(a!.dims.slice(d + 1)), outer = size(a!.dims.slice(0, d));
    const out = make(true, [...a!.dims]), x = a!.data, o = out.data;
    for (let i = 0; i < outer; i++) {
      for (let j = 0; j < inner; j++) {
        const base = i * n * inner + j;
        let m = -Infinity, s = 0;
        for (let k = 0; k < n; k++) m = Math.max(m, x[base + k * inner]);
        for (let k = 0; k < n; k++) s += Math.exp(x[base + k * inner] - m);
        for (let k = 0; k < n; k++) o[base + k * inner] = Math.exp(x[base + k * inner] - m) / s;
      }
    }
    return [out];
  },
  Gemm: ([a, b, c], at, file) => [gemm(a!, b!, c, at, file)],
  MatMul: ([a, b], _at, file) => [matmul(a!, b!, file)],
  Transpose: ([a], at) => [transpose(a!, at.get('perm')?.ints)],
  Reshape: ([a, s], at, file) => [reshape(a!, ints(s!), (at.get('allowzero')?.i ?? 0) === 1, file)],
  Unsqueeze: ([a, ax], _at, file) => {
    const r = a!.dims.length + ax!.data.length, axes = new Set(ints(ax!).map((v) => axis(v, r, file)));
    const dims: number[] = [];
    for (let i = 0, j = 0; i < r; i++) dims.push(axes.has(i) ? 1 : a!.dims[j++]);
    return [{ ...a!, dims }];
  },
  Squeeze: ([a, ax], _at, file) => {
    const axes = new Set(ax ? ints(ax).map((v) => axis(v, a!.dims.length, file)) : a!.dims.flatMap((d, i) => (d === 1 ? [i] : [])));
    return [{ ...a!, dims: a!.dims.filter((_, i) => !axes.has(i)) }];
  },
  Concat: (xs, at, file) => [concat(xs as Tensor[], at.get('axis')?.i ?? 0, file)],
  Slice: ([a, s, e, ax, st], _at, file) => [slice(a!, ints(s!), ints(e!), ax && ints(ax), st && ints(st), file)],
  Split: ([a, sp], at, file) => {
    const r = a!.dims.length, d = axis(at.get('axis')?.i ?? 0, r, file);
    const parts = sp ? ints(sp) : null;
    if (!parts) throw new GraphError(`${file}: Split without sizes`);
    if (parts.reduce((p, q) => p + q, 0) !== a!.dims[d]) throw new GraphError(`${file}: Split of ${a!.dims[d]} into [${parts}]`);
    let off = 0;
    return parts.map((n) => {
      const start = new Array<number>(r).fill(0), step = new Array<number>(r).fill(1), count = [...a!.dims];
      start[d] = off;
      count[d] = n;
      off += n;
      return gatherRanges(a!, start, step, count);
    });
  },
  Gather: ([a, ix], at, file) => {
    const r = a!.dims.length, d = axis(at.get('axis')?.i ?? 0, r, file), n = a!.dims[d];
    const idx = ints(ix!).map((i) => {
      if (i < -n || i >= n) throw new GraphError(`${file}: Gather index ${i} of ${n}`);
      return i < 0 ? i + n : i;
    });
    const outer = size(a!.dims.slice(0, d)), inner = size(a!.dims.slice(d + 1));
    const out = make(a!.float, [...a!.dims.slice(0, d), ...ix!.dims, ...a!.dims.slice(d + 1)]), o = out.data, x = a!.data;
    for (let i = 0; i < outer; i++) {
      for (let k = 0; k < idx.length; k++) o.set(x.subarray((i * n + idx[k]) * inner, (i * n + idx[k] + 1) * inner), (i * idx.length + k) * inner);
    }
    return [out];
  },
  Shape: ([a], at) => {
    const r = a!.dims.length, clampAx = (v: number) => Math.min(Math.max(v < 0 ? v + r : v, 0), r);
    const s = clampAx(at.get('start')?.i ?? 0), e = clampAx(at.get('end')?.i ?? r);
    return [{ float: false, data: Float64Array.from(a!.dims.slice(s, e)), dims: [Math.max(0, e - s)] }];
  },
  ConstantOfShape: ([s], at) => {
    const v = at.get('value')?.t ?? { float: true, data: Float32Array.of(0), dims: [1] };
    const out = make(v.float, ints(s!));
    out.data.fill(v.data[0]);
    return [out];
  },
  ReduceSum: ([a, ax], at, file) => [reduce(a!, ax && ints(ax), (at.get('keepdims')?.i ?? 1) === 1,
    (at.get('noop_with_empty_axes')?.i ?? 0) === 1, 0, (p, q) => p + q, (p) => p, file)],
  ReduceL2: ([a], at, file) => [reduce(a!, at.get('axes')?.ints, (at.get('keepdims')?.i ?? 1) === 1, false, 0,
    (p, q) => p + q * q, Math.sqrt, file)],
};

function runNode(node: Node, get: (name: string) => Tensor | undefined, file: string): Tensor[] {
  const xs = node.inputs.map((n) => {
    if (n === '') return undefined;
    const t = get(n);
    if (!t) throw new GraphError(`${file}: ${node.op} reads "${n}", which nothing before it makes`);
    return t;
  });
  let out: Tensor[];
  try {
    out = OPS[node.op](xs, node.attrs, file);
  } catch (e) { // a shape the op cannot take (a corrupt file): the file's error, not a crash
    const msg = (e as Error).message;
    throw new GraphError(msg.startsWith(`${file}: `) ? msg : `${file}: ${node.op}: ${msg}`);
  }
  for (const t of out) {
    if (t.float) { // every float op rounds to float32, as onnxruntime's kernels do
      if (!(t.data instanceof Float32Array)) t.data = Float32Array.from(t.data);
    }
  }
  return out;
}

/** Decode an ONNX model and fold its constant part. GraphError if it is not one this runs. */
export function parseGraph(bytes: Uint8Array, file: string): Graph {
  const r = new Reader(bytes, file);
  let g: Reader | null = null, opset = 0;
  for (const [f, w] of r.fields()) {
    if (f === 7) g = r.sub();
    else if (f === 8) {
      const o = r.sub();
      let domain = '', version = 0;
      for (const [h, v] of o.fields()) {
        if (h === 1) domain = o.string();
        else if (h === 2) version = o.varint();
        else o.skip(v);
      }
      if (domain === '' || domain === 'ai.onnx') opset = version;
    } else r.skip(w);
  }
  if (!g) return r.fail('no graph');
  if (opset < 13 || opset > 17) throw new GraphError(`${file}: opset ${opset} (this runs 13-17)`);
  const graph: Graph = { file, inputs: [], outputs: [], constants: new Map(), nodes: [] };
  const all: Node[] = [];
  for (const [f, w] of g.fields()) {
    if (f === 1) all.push(nodeOf(g.sub()));
    else if (f === 5) {
      const t = g.sub();
      let name = '';
      const start = t.p;
      for (const [h, v] of t.fields()) { // the name first, then the tensor from the start
        if (h === 8) name = t.string();
        else t.skip(v);
      }
      t.p = start;
      graph.constants.set(name, tensorOf(t));
    } else if (f === 11) graph.inputs.push(valueName(g.sub()));
    else if (f === 12) graph.outputs.push(valueName(g.sub()));
    else g.skip(w);
  }
  const inputs = graph.inputs.filter((n) => !graph.constants.has(n));
  graph.inputs = inputs;
  for (const n of all) {
    if (!(n.op in OPS)) throw new GraphError(`${file}: operator ${n.op} is not one this runs`);
  }
  // fold: a node whose inputs are all known before any run is run now
  const known = (n: string) => n === '' || graph.constants.has(n);
  for (const n of all) {
    if (n.inputs.every(known)) {
      const out = runNode(n, (x) => graph.constants.get(x), file);
      n.outputs.forEach((name, i) => graph.constants.set(name, out[i]));
    } else graph.nodes.push(n);
  }
  // keep only the constants the remaining nodes and the outputs read
  const used = new Set([...graph.nodes.flatMap((n) => n.inputs), ...graph.outputs]);
  for (const name of [...graph.constants.keys()]) if (!used.has(name)) graph.constants.delete(name);
  return graph;
}

/** Run the graph on named inputs; returns the named outputs. */
export function runGraph(graph: Graph, feeds: Record<string, Tensor>): Record<string, Tensor> {
  const values = new Map<string, Tensor>();
  const get = (n: string) => values.get(n) ?? graph.constants.get(n) ?? feeds[n];
  for (const node of graph.nodes) {
    const out = runNode(node, get, graph.file);
    node.outputs.forEach((name, i) => values.set(name, out[i]));
  }
  const result: Record<string, Tensor> = {};
  for (const n of graph.outputs) {
    const t = get(n);
    if (!t) throw new GraphError(`${graph.file}: output "${n}" is never made`);
    result[n] = t;
  }
  return result;
}

/** The rollout's RunStep over a parsed step graph (a model without recurrent state). */
export function graphRunner(graph: Graph, model: ModelEntry): RunStep {
  if (model.state) throw new GraphError(`${model.file}: a recurrent model (its state) is not run here`);
  const width = (name: string) => {
    const spec = model.inputs.find((t) => t.name === name);
    return spec ? (spec.shape[spec.shape.length - 1] as number) : 0;
  };
  const wPhase = width('phase'), wPose = width('pose'), wControl = width('control');
  for (const n of ['phase', 'pose', 'control']) {
    if (!graph.inputs.includes(n)) throw new GraphError(`${model.file}: no input "${n}"`);
  }
  return async (x: StepInputs): Promise<StepOutputs> => {
    const f = (data: Float32Array, w: number): Tensor => ({ float: true, data, dims: [x.batch, w] });
    const r = runGraph(graph, { phase: f(x.phase, wPhase), pose: f(x.pose, wPose), control: f(x.control, wControl) });
    const out = (n: string) => {
      const t = r[n];
      if (!t) throw new GraphError(`${model.file}: output "${n}" missing`);
      return t.data as Float32Array;
    };
    return { next_phase: out('next_phase'), next_pose: out('next_pose'), next_cost: out('next_cost'), gating: out('gating') };
  };
}
