/**
 * fast-check arbitraries that damage real files: a JSON value (a shipped rig, the shipped
 * manifest) with a few of its nodes replaced, deleted, duplicated or swapped, and the text of
 * such a value truncated, spliced or with garbage inserted. Every choice is an integer drawn by
 * fast-check (a node's index in the file, a position in the text), so failures shrink to a
 * small edit of the real file.
 */
import fc from 'fast-check';

type Json = unknown;
type Path = (string | number)[];
type Container = Record<string, unknown> | unknown[];

const isContainer = (v: unknown): v is Container => typeof v === 'object' && v !== null;

/** Every node's path in `root` (root excluded), containers first-class: what a mutation may hit. */
export function paths(root: Json): { all: Path[]; containers: Path[] } {
  const all: Path[] = [], containers: Path[] = [];
  const stack: [unknown, Path][] = [[root, []]];
  while (stack.length) {
    const [v, p] = stack.pop()!;
    if (!isContainer(v)) continue;
    for (const [k, x] of Array.isArray(v) ? v.entries() : Object.entries(v)) {
      const q = [...p, k];
      all.push(q);
      if (isContainer(x)) {
        containers.push(q);
        stack.push([x, q]);
      }
    }
  }
  return { all, containers };
}

/** [parent, key] of `path` in `root`, or null where an earlier edit removed it. */
function locate(root: Json, path: Path): [Container, string | number] | null {
  let v: unknown = root;
  for (let i = 0; i < path.length - 1; i++) {
    if (!isContainer(v)) return null;
    v = (v as Record<string | number, unknown>)[path[i]];
  }
  const k = path[path.length - 1];
  return isContainer(v) && Object.hasOwn(v, k) ? [v, k] : null;
}

/** Nested arrays `depth` deep, built without recursion (structuredClone and JSON.stringify recurse). */
export function nested(depth: number): unknown[] {
  let v: unknown[] = [];
  for (let i = 0; i < depth; i++) v = [v];
  return v;
}

/** Stands for nested(depth) until the value is handed over (decoded) or written out (text). */
class Deep {
  constructor(readonly depth: number) {}
}

/**
 * Values a careless or hostile writer puts where a number, string or list belongs. In JSON
 * text, HUGE becomes the literal 1e999 (Infinity once parsed); NaN and the infinities only
 * reach the loaders that take already-decoded data.
 */
export const HUGE = '\u0000huge\u0000';
export const nasty = (decoded: boolean): fc.Arbitrary<unknown> => fc.oneof(
  fc.constantFrom<unknown>(0, -0, -1, 1, 0.5, 1e308, -1e308, 2 ** 31, 2 ** 53 + 2, 1e-320, Number.MAX_SAFE_INTEGER,
    '', 'x', 'NaN', '1', null, true, false, [], {}, [[]], { format: 'onerig.rig' }, HUGE, -1e300, 4e9),
  fc.constantFrom<unknown>(...(decoded ? [NaN, Infinity, -Infinity] : [HUGE])),
  fc.double(),
  fc.integer(),
  fc.string({ maxLength: 8 }),
  fc.constantFrom(1e3, 1e5).map((n) => 'a'.repeat(n)),
  fc.constantFrom(64, 5000, 100_000).map((d) => new Deep(d)),
  fc.array(fc.double(), { maxLength: 40 }),
  fc.jsonValue({ maxDepth: 3 }),
);

type Edit =
  | { kind: 'set'; at: number; container: boolean; value: unknown }
  | { kind: 'delete'; at: number; container: boolean }
  | { kind: 'duplicate'; at: number; container: boolean }
  | { kind: 'swap'; at: number; other: number }
  | { kind: 'cycle'; at: number }; // decoded data only: a node that contains its own parent

const edit = (decoded: boolean): fc.Arbitrary<Edit> => {
  const at = fc.nat(), container = fc.boolean();
  const kinds: fc.Arbitrary<Edit>[] = [
    fc.record({ kind: fc.constant('set' as const), at, container, value: nasty(decoded) }),
    fc.record({ kind: fc.constant('delete' as const), at, container }),
    fc.record({ kind: fc.constant('duplicate' as const), at, container }),
    fc.record({ kind: fc.constant('swap' as const), at, other: fc.nat() }),
  ];
  if (decoded) kinds.push(fc.record({ kind: fc.constant('cycle' as const), at }));
  return fc.oneof(...kinds);
};

/** Does `v` hold `target` anywhere inside (by identity)? */
function holds(v: unknown, target: unknown): boolean {
  const seen = new Set<unknown>(), stack = [v];
  while (stack.length) {
    const x = stack.pop();
    if (x === target) return true;
    if (!isContainer(x) || seen.has(x)) continue;
    seen.add(x);
    stack.push(...Object.values(x));
  }
  return false;
}

const show = (v: unknown): string => {
  if (v instanceof Deep) return `[...${v.depth} nested lists...]`;
  if (typeof v === 'number') return Object.is(v, -0) ? '-0' : String(v);
  if (v === HUGE) return '1e999';
  const s = JSON.stringify(v) ?? String(v);
  return s.length > 60 ? `${s.slice(0, 57)}...` : s;
};

/** Apply one edit in place; returns what it did (for the failure report), or null if it missed. */
function apply(root: Json, index: ReturnType<typeof paths>, e: Edit, decoded: boolean): string | null {
  const path = (n: number, container = false) => {
    const list = container && index.containers.length ? index.containers : index.all;
    return list.length ? list[n % list.length] : null;
  };
  const where = path(e.at, 'container' in e && e.container);
  const hit = where && locate(root, where);
  if (!hit) return null;
  const [parent, key] = hit;
  const at = parent as Record<string | number, unknown>;
  const name = `/${where.join('/')}`;
  switch (e.kind) {
    case 'set':
      if (e.value instanceof Deep) at[key] = decoded ? nested(e.value.depth) : e.value;
      else at[key] = structuredClone(e.value); // the arbitrary's constants stay untouched
      return `${name} = ${show(e.value)}`;
    case 'delete':
      if (Array.isArray(parent)) parent.splice(key as number, 1);
      else delete at[key];
      return `delete ${name}`;
    case 'duplicate': // a list grows by one item twice; an object member is also under a new name
      if (Array.isArray(parent)) parent.splice(key as number, 0, parent[key as number]);
      else at[`${key}_`] = at[key];
      return `duplicate ${name}`;
    case 'swap': { // two nodes trade places, unless one holds the other (that would be a cycle)
      const to = path(e.other);
      const other = to && locate(root, to);
      if (!other) return null;
      const [p2, k2] = other, b = p2 as Record<string | number, unknown>;
      if (holds(at[key], p2) || holds(b[k2], parent)) return null;
      const t = at[key];
      at[key] = b[k2];
      b[k2] = t;
      return `swap ${name} and /${to.join('/')}`;
    }
    case 'cycle':
      at[key] = parent; // JSON cannot say this, a caller handing over objects can
      return `${name} = its own parent (a cycle)`;
  }
}

/** A damaged input and what was done to it: fast-check prints the edits, not the whole file. */
export interface Damaged<T> { value: T; edits: string[] }
const damaged = <T>(value: T, edits: string[]): Damaged<T> =>
  Object.assign({ value, edits }, { [fc.toStringMethod]: () => `damaged(${edits.join('; ') || 'none'})` });

/** A copy of `base` (JSON-decoded) with 1..4 edits; `decoded` allows NaN, Infinity and cycles. */
export function mutated(base: Json, decoded: boolean, maxEdits = 4): fc.Arbitrary<Damaged<Json>> {
  const index = paths(base);
  return fc.array(edit(decoded), { minLength: 1, maxLength: maxEdits }).map((edits) => {
    const root = structuredClone(base);
    const done = edits.map((e) => apply(root, index, e, decoded)).filter((d): d is string => d !== null);
    return damaged(root, done);
  });
}

const DEEP = (d: number) => `\u0000deep ${d}\u0000`;

/** JSON text of a value, with HUGE written as a number too large for a double and Deep spelled out. */
export function toText(v: Json, indent: boolean): string {
  const depths = new Set<number>();
  const text = JSON.stringify(v, (_, x) => {
    if (!(x instanceof Deep)) return x;
    depths.add(x.depth);
    return DEEP(x.depth);
  }, indent ? 1 : undefined) ?? 'null';
  let out = text.replaceAll(JSON.stringify(HUGE), '1e999');
  for (const d of depths) out = out.replaceAll(JSON.stringify(DEEP(d)), '['.repeat(d) + ']'.repeat(d));
  return out;
}

/** Garbage for text: broken syntax, control characters, deep nesting, big and odd numbers. */
const SNIPPETS = ['', '"', ',', ':', '{', '}', '[', ']', 'null', '-', '1e999', '-1e999', 'NaN', 'Infinity', '\u0000',
  '\ud800', '\n', '0x10', '1.', '{"a":', '[1,]', '\\', '"\\u12"', '[' .repeat(100_000), '{"a":'.repeat(10_000)];

type TextEdit = { kind: 'truncate'; at: number } | { kind: 'cut'; at: number; length: number }
  | { kind: 'insert'; at: number; text: string } | { kind: 'byte'; at: number; code: number };

const textEdit: fc.Arbitrary<TextEdit> = fc.oneof(
  fc.record({ kind: fc.constant('truncate' as const), at: fc.nat() }),
  fc.record({ kind: fc.constant('cut' as const), at: fc.nat(), length: fc.integer({ min: 1, max: 400 }) }),
  fc.record({ kind: fc.constant('insert' as const), at: fc.nat(), text: fc.oneof(fc.constantFrom(...SNIPPETS), fc.string({ maxLength: 6 })) }),
  fc.record({ kind: fc.constant('byte' as const), at: fc.nat(), code: fc.integer({ min: 0, max: 0xffff }) }),
);

function applyText(s: string, e: TextEdit): string {
  const at = s.length ? e.at % (s.length + 1) : 0;
  switch (e.kind) {
    case 'truncate': return s.slice(0, at);
    case 'cut': return s.slice(0, at) + s.slice(at + e.length);
    case 'insert': return s.slice(0, at) + e.text + s.slice(at);
    case 'byte': return s.slice(0, at) + String.fromCharCode(e.code) + s.slice(at + 1);
  }
}

const showText = (e: TextEdit, at: number): string => {
  switch (e.kind) {
    case 'truncate': return `truncate at ${at}`;
    case 'cut': return `cut ${e.length} at ${at}`;
    case 'insert': return `insert ${show(e.text)} at ${at}`;
    case 'byte': return `char ${e.code} at ${at}`;
  }
};

/**
 * Text of a damaged file: the real text, or a value-level mutation of it written out (most
 * inputs, so most get past JSON.parse and reach the checks), then 0..3 text edits.
 */
export function damagedText(base: Json): fc.Arbitrary<Damaged<string>> {
  const value = fc.oneof({ weight: 1, arbitrary: fc.constant(damaged(base, [])) }, { weight: 4, arbitrary: mutated(base, false) });
  return fc.tuple(value, fc.array(textEdit, { maxLength: 3 }), fc.boolean()).map(([v, edits, indent]) => {
    let s = toText(v.value, indent);
    const done = [...v.edits];
    for (const e of edits) {
      done.push(showText(e, s.length ? e.at % (s.length + 1) : 0));
      s = applyText(s, e);
    }
    return damaged(s, done);
  });
}

/**
 * A copy of a binary file (a model's protobuf) with 1 to 6 edits: bytes set to a random value or
 * to 0x00/0x7f/0x80/0xff (varint and length edges), runs of bytes deleted or repeated, 8 bytes
 * set to the int64 -1 (a field length or dimension gone wild), and a truncation anywhere.
 */
export function damagedBytes(base: Uint8Array, maxEdits = 6): fc.Arbitrary<Damaged<Uint8Array>> {
  const at = fc.nat(base.length - 1);
  const edit = fc.oneof(
    fc.tuple(fc.constant('set'), at, fc.oneof(fc.integer({ min: 0, max: 255 }), fc.constantFrom(0, 0x7f, 0x80, 0xff))),
    fc.tuple(fc.constant('delete'), at, fc.integer({ min: 1, max: 64 })),
    fc.tuple(fc.constant('repeat'), at, fc.integer({ min: 1, max: 64 })),
    fc.tuple(fc.constant('minus-one'), at, fc.constant(8)),
    fc.tuple(fc.constant('cut'), at, fc.constant(0)),
  );
  const cat = (x: Uint8Array, y: Uint8Array) => {
    const out = new Uint8Array(x.length + y.length);
    out.set(x);
    out.set(y, x.length);
    return out;
  };
  return fc.array(edit, { minLength: 1, maxLength: maxEdits }).map((edits) => {
    let b = base.slice();
    for (const [kind, i, n] of edits) {
      if (i >= b.length) continue;
      if (kind === 'set') b[i] = n;
      else if (kind === 'delete') b = cat(b.subarray(0, i), b.subarray(Math.min(b.length, i + n)));
      else if (kind === 'repeat') b = cat(b.subarray(0, Math.min(b.length, i + n)), b.subarray(i));
      else if (kind === 'minus-one') { // ff x 9, 01: a 10-byte varint of -1
        b.fill(0xff, i, Math.min(b.length, i + 9));
        b[Math.min(b.length - 1, i + 9)] = 0x01;
      } else b = b.slice(0, i);
    }
    return damaged(b, edits.map(([kind, i, n]) => `${kind}@${i}${kind === 'set' || kind === 'delete' || kind === 'repeat' ? `:${n}` : ''}`));
  });
}
