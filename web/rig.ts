/**
 * The rig format in the browser: a mirror of training/onerig/rigs/__init__.py.
 *
 * Same validation rules, checked in the same order, with the same one-line error messages
 * ("WHERE: problem", thrown as RigError), and the same names in camelCase. No DOM here, so
 * this module runs in Node (tests, vite.config.ts) as well as in the page.
 *
 * Rest local rotations are identity, so at rest every joint frame is aligned with the world
 * axes (Y up, character facing +Z, character's left is +X) and rest offsets simply add up.
 *
 * Differences from the Python parser, all on inputs no valid rig contains: JSON cannot tell
 * 1 from 1.0, so a parent written 1.0 passes here; the "limits inverted" message prints
 * limits as floats ("min 30.0"), as Python does for the files it writes; an offset over
 * MAX_METRES is refused; and values quoted in messages are cut short (pyRepr).
 */

export const FORMAT = 'onerig.rig';
export const VERSION = 1;
export const BUILTIN = ['R1', 'R2', 'R3', 'R4', 'R5'] as const;

export const SIDES = ['left', 'right'] as const;
/** Single-joint roles per side; "shoulder" (clavicle) and "toe" are optional. */
export const SIDE_ROLES = [
  'shoulder', 'upper_arm', 'forearm', 'hand', 'thigh', 'shin', 'foot', 'toe',
] as const;
export const OPTIONAL_ROLES: ReadonlySet<string> = new Set([
  'neck', 'left_shoulder', 'right_shoulder', 'left_toe', 'right_toe',
]);
export const CENTRE_ROLES = ['hips', 'chest', 'neck', 'head'] as const;
export const ROLE_NAMES: readonly string[] = [
  ...CENTRE_ROLES,
  ...SIDES.flatMap((s) => SIDE_ROLES.map((r) => `${s}_${r}`)),
];
/** Order of the K = 4 key joints in every feature block (hands, then feet). */
export const KEY_ROLES = ['left_hand', 'right_hand', 'left_foot', 'right_foot'] as const;
/** Feature selection: the key joints, then chest and head. */
export const SELECTED_ROLES = [...KEY_ROLES, 'chest', 'head'] as const;
/** Chains that must have non-zero length: [ancestor role, descendant role]. */
export const CHAINS: readonly (readonly [string, string])[] = [
  ['hips', 'head'],
  ...SIDES.flatMap((s) => [
    [`${s}_upper_arm`, `${s}_hand`] as const,
    [`${s}_thigh`, `${s}_foot`] as const,
  ]),
];
export const ROT_AXES = ['x', 'y', 'z'] as const;
export const TRANS_AXES = ['tx', 'ty', 'tz'] as const;

export type RotAxis = (typeof ROT_AXES)[number];
export type TransAxis = (typeof TRANS_AXES)[number];
export type Axis = RotAxis | TransAxis;
const AXES: readonly string[] = [...ROT_AXES, ...TRANS_AXES];

/**
 * The largest coordinate or length (m) a rig offset, a manifest vector or a target may have:
 * far beyond any character (in metres or even millimetres), and small enough that sums and
 * products of a few of them stay finite, so no rig, pose or target can overflow to Infinity.
 */
export const MAX_METRES = 1e4;

/** A rig file is malformed; the message is one line naming the file and the problem. */
export class RigError extends Error {
  constructor(message: string) {
    super(message);
    this.name = 'RigError';
  }
}

export class Dof {
  constructor(
    readonly joint: number,
    /** "x" | "y" | "z" (rotation, radians) | "tx" | "ty" | "tz" (root translation, m) */
    readonly axis: Axis,
    readonly lo: number,
    readonly hi: number,
  ) {}

  get isRotation(): boolean {
    return (ROT_AXES as readonly string[]).includes(this.axis);
  }
}

/** role -> joint name; "spine" -> list of joint names (hips to chest). */
export interface Roles {
  spine: string[];
  [role: string]: string | string[];
}

export class Rig {
  constructor(
    readonly name: string,
    readonly jointNames: string[],
    /** [J] parent index, -1 for the root, parent index < own index */
    readonly parents: Int32Array,
    /** [J*3] rest offset in the parent's frame (m), row-major */
    readonly offsets: Float64Array,
    /** every DOF of the rig, in joint order, then in per-joint order */
    readonly dofs: Dof[],
    public roles: Roles,
    readonly description: string = '',
    readonly source: Record<string, unknown> = {},
  ) {}

  // ---- derived, read-only views -------------------------------------------------------
  get numJoints(): number {
    return this.jointNames.length;
  }

  get numDof(): number {
    return this.dofs.length;
  }

  index(jointName: string): number {
    const i = this.jointNames.indexOf(jointName);
    if (i < 0) throw new Error(`${this.name}: no joint named ${pyRepr(jointName)}`);
    return i;
  }

  /** Joint index of a single-joint role (throws if the rig lacks it). */
  role(role: string): number {
    const jn = this.roles[role];
    if (typeof jn !== 'string') throw new Error(`${this.name}: no single-joint role ${pyRepr(role)}`);
    return this.index(jn);
  }

  hasRole(role: string): boolean {
    return Object.hasOwn(this.roles, role);
  }

  get spine(): number[] {
    return this.roles.spine.map((n) => this.index(n));
  }

  get keyJoints(): number[] {
    return KEY_ROLES.map((r) => this.role(r));
  }

  get selectedJoints(): number[] {
    return SELECTED_ROLES.map((r) => this.role(r));
  }

  /** [J-1] length of every non-root joint's offset (m), in joint order. */
  get boneLengths(): Float64Array {
    const out: number[] = [];
    for (let j = 0; j < this.numJoints; j++) {
      if (this.parents[j] >= 0) out.push(norm3(this.offsets, j));
    }
    return Float64Array.from(out);
  }

  get avgBoneLength(): number {
    const b = this.boneLengths;
    let s = 0;
    for (const v of b) s += v;
    return s / b.length;
  }

  /** [J*3] world positions at rest (rest rotations are identity, so offsets add up). */
  restPositions(): Float64Array {
    const pos = new Float64Array(this.numJoints * 3);
    for (let j = 0; j < this.numJoints; j++) {
      const p = this.parents[j];
      for (let c = 0; c < 3; c++) {
        pos[3 * j + c] = this.offsets[3 * j + c] + (p >= 0 ? pos[3 * p + c] : 0);
      }
    }
    return pos;
  }

  get height(): number {
    const pos = this.restPositions();
    let h = -Infinity;
    for (let j = 0; j < this.numJoints; j++) h = Math.max(h, pos[3 * j + 1]);
    return h;
  }

  /** True if joint a is b or an ancestor of b. */
  isAncestor(a: number, b: number): boolean {
    while (b >= 0) {
      if (b === a) return true;
      b = this.parents[b];
    }
    return false;
  }
}

function norm3(v: Float64Array, j: number): number {
  const x = v[3 * j], y = v[3 * j + 1], z = v[3 * j + 2];
  return Math.sqrt(x * x + y * y + z * z);
}

function fail(where: string, problem: string): RigError {
  return new RigError(`${where}: ${problem}`);
}

type Obj = Record<string, unknown>;

function isObject(v: unknown): v is Obj {
  return typeof v === 'object' && v !== null && !Array.isArray(v);
}

function isFiniteNumber(v: unknown): v is number {
  return typeof v === 'number' && Number.isFinite(v);
}

/** Longest value quoted in a message; nesting deeper than REPR_DEPTH prints as Python prints a cycle. */
const REPR_LENGTH = 120, REPR_DEPTH = 8;

/**
 * Python's repr() for JSON values, so messages read exactly like the Python parser's. A value
 * whose repr is longer than REPR_LENGTH is cut there ("..."), and lists or objects nested
 * deeper than REPR_DEPTH, or holding themselves, print as "[...]" / "{...}": a message stays
 * one short line whatever the file holds.
 */
export function pyRepr(v: unknown): string {
  const s = repr(v, 0, new Set());
  return s.length > REPR_LENGTH ? `${s.slice(0, REPR_LENGTH - 3)}...` : s;
}

function repr(v: unknown, depth: number, open: Set<unknown>): string {
  if (v === null || v === undefined) return 'None';
  if (v === true) return 'True';
  if (v === false) return 'False';
  if (typeof v === 'number') return Number.isInteger(v) ? String(v) : pyFloat(v); // int or float
  if (typeof v === 'string') {
    const q = v.includes("'") && !v.includes('"') ? '"' : "'";
    const body = v
      .slice(0, 4 * REPR_LENGTH)
      .replace(/\\/g, '\\\\')
      .replace(/\n/g, '\\n')
      .replace(/\r/g, '\\r')
      .replace(/\t/g, '\\t')
      .replace(/[\x00-\x1f\x7f-\x9f]/g, (c) => `\\x${c.charCodeAt(0).toString(16).padStart(2, '0')}`)
      .replace(/[\u2028\u2029]/g, (c) => `\\u${c.charCodeAt(0).toString(16)}`)
      .replaceAll(q, `\\${q}`);
    return q + body + (v.length > 4 * REPR_LENGTH ? '...' : q);
  }
  if (Array.isArray(v) || isObject(v)) {
    const [a, b] = Array.isArray(v) ? ['[', ']'] : ['{', '}'];
    if (depth >= REPR_DEPTH || open.has(v)) return `${a}...${b}`;
    open.add(v);
    const items: string[] = [];
    let length = 0; // stop once the line is long enough to be cut anyway
    for (const [k, x] of Array.isArray(v) ? v.entries() : Object.entries(v)) {
      if (length > REPR_LENGTH) break;
      const item = Array.isArray(v) ? repr(x, depth + 1, open) : `${repr(k, depth + 1, open)}: ${repr(x, depth + 1, open)}`;
      items.push(item);
      length += item.length + 2;
    }
    open.delete(v);
    return `${a}${items.join(', ')}${length > REPR_LENGTH ? ', ...' : ''}${b}`;
  }
  return String(v);
}

/**
 * Python's repr() of a float. Rig files are written by Python's json module, where limits are
 * always floats ("min": 30.0), so whole numbers print as "30.0" exactly as Python prints them.
 */
export function pyFloat(x: number): string {
  if (Number.isNaN(x)) return 'nan';
  if (!Number.isFinite(x)) return x > 0 ? 'inf' : '-inf';
  if (Object.is(x, -0)) return '-0.0';
  const [mant, e] = x.toExponential().split('e'); // shortest round-trip digits, like Python
  const exp = Number(e);
  if (exp < -4 || exp >= 16) return `${mant}e${exp < 0 ? '-' : '+'}${String(Math.abs(exp)).padStart(2, '0')}`;
  const s = String(x); // JS prints fixed notation throughout Python's fixed range
  return s.includes('.') ? s : `${s}.0`;
}

/** A name as Python's str() prints it, kept to one short line: line breaks escaped, cut at REPR_LENGTH. */
export function brief(name: string, length = REPR_LENGTH): string {
  const s = name.replace(/[\n\r\u2028\u2029]/g, (c) => LINE_BREAKS[c]);
  return s.length > length ? `${s.slice(0, length - 3)}...` : s;
}
const LINE_BREAKS: Record<string, string> = { '\n': '\\n', '\r': '\\r', '\u2028': '\\u2028', '\u2029': '\\u2029' };

/** Python's str(): strings as they are, everything else as repr(). */
function pyStr(v: unknown): string {
  return typeof v === 'string' ? v : pyRepr(v);
}

const DEG = Math.PI / 180; // CPython's math.radians multiplies by pi / 180

/** Pure parse + validation of rig JSON data; throws RigError naming `where`. */
export function parseRig(data: unknown, where = '<rig>'): Rig {
  if (!isObject(data)) throw fail(where, 'not a JSON object');
  if (data.format !== FORMAT) throw fail(where, `"format" must be "${FORMAT}"`);
  if (data.version !== VERSION) {
    throw fail(where, `unsupported version ${pyRepr(data.version)} (expected ${VERSION})`);
  }
  const name = data.name;
  if (typeof name !== 'string' || !name) throw fail(where, '"name" must be a non-empty string');
  const joints = data.joints;
  if (!Array.isArray(joints) || joints.length === 0) {
    throw fail(where, '"joints" must be a non-empty list');
  }

  const names: string[] = [];
  const parents: number[] = [];
  const offsets: number[] = [];
  const dofs: Dof[] = [];
  for (let j = 0; j < joints.length; j++) {
    const jd: unknown = joints[j];
    if (!isObject(jd) || typeof jd.name !== 'string' || !jd.name) {
      throw fail(where, `joint ${j} has no name`);
    }
    const jn = jd.name;
    if (names.includes(jn)) throw fail(where, `duplicate joint name ${pyRepr(jn)}`);
    names.push(jn);
    const p = jd.parent;
    if (typeof p !== 'number' || !Number.isInteger(p) || p < -1 || p >= joints.length) {
      throw fail(where, `joint ${pyRepr(jn)} has invalid parent ${pyRepr(p)}`);
    }
    parents.push(p);
    const off = jd.offset;
    if (!Array.isArray(off) || off.length !== 3 || !off.every(isFiniteNumber)) {
      throw fail(where, `joint ${pyRepr(jn)} offset must be 3 finite numbers`);
    }
    if (!(off as number[]).every((v) => Math.abs(v) <= MAX_METRES)) {
      throw fail(where, `joint ${pyRepr(jn)} offset is more than ${MAX_METRES} m`);
    }
    offsets.push(...(off as number[]));
    const dofList = jd.dof === undefined ? [] : jd.dof;
    if (!Array.isArray(dofList)) throw fail(where, `joint ${pyRepr(jn)} "dof" must be a list`);
    const seen = new Set<string>();
    for (const dd of dofList as unknown[]) {
      const axis = isObject(dd) ? dd.axis : undefined;
      if (typeof axis !== 'string' || !AXES.includes(axis)) {
        throw fail(where, `joint ${pyRepr(jn)} has unknown DOF axis ${pyRepr(axis)}`);
      }
      if (seen.has(axis)) throw fail(where, `joint ${pyRepr(jn)} repeats DOF axis ${pyRepr(axis)}`);
      seen.add(axis);
      const { min: lo, max: hi } = dd as Obj;
      if (!isFiniteNumber(lo) || !isFiniteNumber(hi)) {
        throw fail(where, `joint ${pyRepr(jn)} DOF ${axis} limits must be finite numbers`);
      }
      if (lo > hi) {
        throw fail(where, `joint ${pyRepr(jn)} DOF ${axis} limits inverted (min ${pyFloat(lo)} > max ${pyFloat(hi)})`);
      }
      if ((TRANS_AXES as readonly string[]).includes(axis)) {
        if (p !== -1) {
          throw fail(where, `joint ${pyRepr(jn)}: translation DOF ${axis} only allowed on the root`);
        }
        dofs.push(new Dof(j, axis as Axis, lo, hi));
      } else {
        dofs.push(new Dof(j, axis as Axis, lo * DEG, hi * DEG));
      }
    }
  }

  const roots = names.filter((_, j) => parents[j] === -1);
  if (roots.length !== 1) throw fail(where, `expected exactly one root joint, found ${roots.length}`);
  for (let j = 0; j < parents.length; j++) { // cycle check by walking up at most J steps
    let k = j, steps = 0;
    while (k !== -1) {
      k = parents[k];
      steps += 1;
      if (steps > parents.length) throw fail(where, `parent cycle through joint ${pyRepr(names[j])}`);
    }
  }
  for (let j = 0; j < parents.length; j++) {
    const p = parents[j];
    if (p >= j) throw fail(where, `joint ${pyRepr(names[j])} listed before its parent ${pyRepr(names[p])}`);
  }

  const source = data.source === undefined ? {} : data.source;
  checkSource(source, names.length, where);
  const description = data.description === undefined ? '' : pyStr(data.description);
  const rig = new Rig(name, names, Int32Array.from(parents), Float64Array.from(offsets), dofs,
    { spine: [] }, description, { ...source });
  rig.roles = checkRoles(rig, data.roles, where);
  for (const [a, b] of CHAINS) {
    const ia = rig.role(a), ib = rig.role(b);
    if (!rig.isAncestor(ia, ib)) {
      throw fail(where, `role ${b} (${brief(names[ib])}) does not descend from ${a} (${brief(names[ia])})`);
    }
    let length = 0, k = ib;
    while (k !== ia) {
      length += norm3(rig.offsets, k);
      k = rig.parents[k];
    }
    if (length < 1e-4) throw fail(where, `zero-length chain from ${a} to ${b}`);
  }
  return rig;
}

/**
 * The importer's record of the file it read (rigs/importers.py, "source"): free-form, except
 * the fields the page drives a file's own mesh by (FileSource), checked as in Python.
 */
function checkSource(source: unknown, joints: number, where: string): asserts source is Obj {
  if (!isObject(source)) throw fail(where, '"source" must be an object');
  const axes = source.axes;
  if (axes !== undefined && axes !== null) {
    if (!Array.isArray(axes) || axes.length !== 9 || !axes.every((v) => isFiniteNumber(v) && Math.abs(v) <= 1 + 1e-6)) {
      throw fail(where, 'source.axes must be 9 numbers (a row-major 3x3 rotation)');
    }
    const a = axes as number[];
    let ok = true;
    for (let r = 0; r < 3; r++) {
      for (let c = 0; c < 3; c++) {
        const dot = a[3 * r] * a[3 * c] + a[3 * r + 1] * a[3 * c + 1] + a[3 * r + 2] * a[3 * c + 2];
        if (Math.abs(dot - (r === c ? 1 : 0)) > 1e-5) ok = false;
      }
    }
    const det = a[0] * (a[4] * a[8] - a[5] * a[7]) - a[1] * (a[3] * a[8] - a[5] * a[6]) + a[2] * (a[3] * a[7] - a[4] * a[6]);
    if (!ok || det < 0) throw fail(where, 'source.axes is not a rotation (orthonormal, determinant 1)');
  }
  if (Object.hasOwn(source, 'lift') && !(isFiniteNumber(source.lift) && Math.abs(source.lift) <= 1e6)) {
    throw fail(where, 'source.lift must be a finite number of metres');
  }
  const nodes = source.nodes;
  if (nodes !== undefined && nodes !== null) {
    if (!Array.isArray(nodes) || nodes.length !== joints
      || !nodes.every((v) => v === null || (Number.isInteger(v) && v >= 0 && v <= 1e6))) {
      throw fail(where, `source.nodes must list a glTF node index (or null) for each of the ${joints} joints`);
    }
    const given = nodes.filter((v) => v !== null);
    if (new Set(given).size !== given.length) throw fail(where, 'source.nodes names a glTF node twice');
  }
}

/**
 * How a rig imported from a glTF maps back onto the file (FileSource), or null (a BVH, a rig
 * written by hand, an import that predates these fields): rig rest position = unit * axes @
 * file position + (0, lift, 0); nodes[j] is joint j's glTF node index (null: no node holds it).
 */
export interface FileSource {
  readonly file: string;
  /** [9] row-major rotation from the file's axes to the rig's */
  readonly axes: readonly number[];
  readonly unit: number;
  readonly lift: number;
  readonly nodes: readonly (number | null)[];
}

export function fileSource(rig: Rig): FileSource | null {
  const s = rig.source;
  if (s.format !== 'gltf' || !Array.isArray(s.nodes) || typeof s.file !== 'string') return null;
  const unit = typeof s.metres_per_unit === 'number' && s.metres_per_unit > 0 ? s.metres_per_unit : 1;
  return {
    file: s.file, unit, lift: typeof s.lift === 'number' ? s.lift : 0, nodes: s.nodes as (number | null)[],
    axes: Array.isArray(s.axes) ? (s.axes as number[]) : [1, 0, 0, 0, 1, 0, 0, 0, 1],
  };
}

function checkRoles(rig: Rig, roles: unknown, where: string): Roles {
  if (!isObject(roles)) throw fail(where, '"roles" must be an object');
  const spine = roles.spine;
  if (!Array.isArray(spine) || spine.length === 0 || !spine.every((s) => typeof s === 'string')) {
    throw fail(where, 'missing role "spine" (a list of joint names, hips to chest)');
  }
  for (const s of spine as string[]) {
    if (!rig.jointNames.includes(s)) throw fail(where, `role spine names unknown joint ${pyRepr(s)}`);
  }
  const out: Record<string, string | string[]> = { spine: [...(spine as string[])] };
  const given: Obj = { ...roles };
  if (!Object.hasOwn(given, 'chest')) given.chest = spine[spine.length - 1];
  const missing = ROLE_NAMES.filter((r) => !Object.hasOwn(given, r) && !OPTIONAL_ROLES.has(r));
  if (missing.length) {
    throw fail(where, `missing role${missing.length > 1 ? 's' : ''} ${missing.join(', ')}`);
  }
  for (const [r, jn] of Object.entries(given)) {
    if (r === 'spine') continue;
    if (!ROLE_NAMES.includes(r)) throw fail(where, `unknown role ${pyRepr(r)}`);
    if (typeof jn !== 'string' || !rig.jointNames.includes(jn)) {
      throw fail(where, `role ${r} names unknown joint ${pyRepr(jn)}`);
    }
    out[r] = jn;
  }
  // keep roles in canonical order for stable files
  const ordered: Roles = { spine: out.spine as string[] };
  for (const k of ROLE_NAMES) if (Object.hasOwn(out, k)) ordered[k] = out[k];
  return ordered;
}

/** Parse rig JSON text (a file's contents); unreadable JSON is a RigError too. */
export function parseRigText(text: string, where = '<rig>'): Rig {
  let data: unknown;
  try {
    data = JSON.parse(text);
  } catch (e) {
    // the engine quotes the text near the error, which may hold a carriage return: one line
    const msg = brief(e instanceof Error ? e.message.split('\n')[0] : String(e), 200);
    throw new RigError(`${where}: not readable JSON (${msg})`);
  }
  return parseRig(data, where);
}
