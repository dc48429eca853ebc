/**
 * public/models/manifest.json: types and a pure parse (no fetching here).
 *
 * Written by `python -m onerig export`; schemas/manifest.schema.json is the full contract and
 * `npm test` validates the shipped file against it. parseManifest checks what the runtime
 * relies on and turns each rig's file into a Rig (web/rig.ts), so the app never reads a
 * field the manifest does not carry. Errors are one line: "WHERE: problem".
 */
import { brief, fileSource, MAX_METRES, parseRig, type Rig } from '../rig';
import { BLOCKS, blockWidth, COST_BLOCKS, INPUTS, inputLayout, K, TARGET_BLOCKS } from './features';

export const MANIFEST_FORMAT = 'onerig.manifest';
export const MANIFEST_VERSION = 1;

export class ManifestError extends Error {
  constructor(message: string) {
    super(message);
    this.name = 'ManifestError';
  }
}

export type Slice = [number, number];
/** The manifest's form of a layout: graph input -> block name -> [start, stop] inside that input. */
export interface LayoutSlices { phase: Record<string, Slice>; pose: Record<string, Slice>; control: Record<string, Slice> }

/** A feature block's columns [start, stop) inside its graph input. */
export interface Block { readonly start: number; readonly stop: number }
type Input = keyof LayoutSlices;

/**
 * Where each feature block of a model sits inside its step-graph input (the manifest's
 * `layout`, checked), and the inputs' widths: what every reader of a phase, pose or control
 * row takes its offsets from. Block names are the camelCase of those in BLOCKS.
 */
export interface Layout {
  readonly joints: number;
  readonly phase: { readonly width: number; readonly phase: Block };
  readonly pose: { readonly width: number; readonly pos: Block; readonly rot: Block; readonly vel: Block };
  readonly control: {
    readonly width: number; readonly targetPos: Block; readonly targetRot: Block; readonly costPos: Block; readonly costRot: Block;
  };
  /** each input's blocks in the data's order (BLOCKS), and the target and cost blocks (TARGET_BLOCKS, COST_BLOCKS) */
  readonly order: { readonly [I in Input]: readonly Block[] } & { readonly targets: readonly Block[]; readonly costs: readonly Block[] };
}

/** Values in some blocks (e.g. home.targets is the target blocks, packed). */
export const span = (blocks: readonly Block[]) => blocks.reduce((n, b) => n + b.stop - b.start, 0);

export interface TensorSpec { name: string; shape: (number | 'batch')[] }

export interface RigEntry {
  rig: unknown;
  joints: number;
  key: number[];
  selected: number[];
  hips: [number, number];
  home: { hand_pos: number[][]; hand_rot: number[][]; shoulder: number[][]; targets: number[] };
  reach: {
    centre: [number, number, number]; radii: number[]; height: [number, number]; levels: number;
    points_per_level: number; contact_radius: number; reach_time: [number, number];
  };
  start: { phase: number[]; pose: number[] };
  fps: number;
  /** the rig's own skinned mesh (a .glb in the models folder; its rig file's source maps it): web/render/skinned.ts */
  mesh?: MeshFile;
}

export interface MeshFile { file: string; bytes: number; sha256: string }

export type Start = 'reference' | 'cold' | 'warm-frozen' | 'warm-tuned';
export type Technique = 'fe' | 'fc-in' | 'fc-cat' | 'fs';

export interface ModelEntry {
  id: string;
  rig: string;
  technique: Technique;
  cluster: 'rbf' | 'vae' | 'dec' | null;
  mogen: 'moe' | 'lstm';
  start: Start;
  experiment: 'E1' | 'E2' | 'E3' | 'E4';
  file: string;
  bytes: number;
  sha256: string;
  inputs: TensorSpec[];
  outputs: TensorSpec[];
  layout: LayoutSlices;
  state: { layers: number; hidden: number } | null;
  experts: number;
  phase_blend: number;
  /** velocity-integrated position blend inside the step graph (0 off); informational */
  position_blend?: number;
  /** the hands aim past their targets inside the step graph (the network sees their error times this; 1 off); informational */
  aim_gain?: number;
  /** the aim's extra offset is at most this many metres long (0: no limit); informational */
  aim_limit?: number;
  /** the hands' aim integral of the loop (web/core/aim.ts): a hand settled short of its target: its push grows by this share of its error a frame (0 or absent: off) */
  aim_integral?: number;
  fps: number;
  training: { run: string; commit: string; profile: string; epochs: number; seed: number; core_from: string | null };
  metrics: Record<string, number | null> | null;
}

export interface Manifest {
  format: string;
  version: number;
  opset: number;
  default_view: string[];
  tolerances: Record<string, number>;
  rigs: Record<string, RigEntry>;
  models: ModelEntry[];
}

/** A manifest with its rigs parsed and each model's layout checked. */
export interface Catalog {
  manifest: Manifest;
  rigs: Map<string, { entry: RigEntry; rig: Rig }>;
  models: Map<string, ModelEntry>;
  /** model id -> its layout */
  layouts: Map<string, Layout>;
}

function need(cond: unknown, where: string, problem: string): asserts cond {
  if (!cond) throw new ManifestError(`${where}: ${problem}`);
}

/** A name from the file (an object key) in a message: one line, cut at 40 characters. */
const cut = (s: string) => brief(s, 40);

/** A value quoted in a message: JSON, cut at 80 characters (NaN and Infinity as such; cycles and deep nesting named). */
function fmt(v: unknown): string {
  let s: string | undefined;
  try {
    s = typeof v === 'number' ? String(v) : JSON.stringify(v);
  } catch {
    s = 'a cyclic or too deeply nested value';
  }
  return brief(s ?? String(v), 80);
}

/**
 * Check a layout against the rig's joint count, K key joints and the inputs' widths (every
 * block present and as wide as BLOCKS says, inside its input, no overlaps, nothing left over)
 * and build the Layout. `where` names the model in errors.
 */
export function parseLayout(slices: unknown, joints: number, widths: { readonly [I in Input]: number }, where: string): Layout {
  need(slices && typeof slices === 'object', where, 'no "layout" object');
  const given = slices as Record<string, Record<string, unknown> | undefined>;
  const groups: Record<string, Record<string, Block>> = { phase: {}, pose: {}, control: {} };
  const order = { phase: [] as Block[], pose: [] as Block[], control: [] as Block[], targets: [] as Block[], costs: [] as Block[] };
  for (const input of Object.keys(groups) as Input[]) {
    const g = given[input];
    need(g && typeof g === 'object', where, `layout has no "${input}" object`);
    const names = BLOCKS.filter((b) => INPUTS[b[1]] === input).map((b) => b[0] as string);
    for (const n of Object.keys(g)) need(names.includes(n), where, `layout.${input}.${cut(n)} is not a block of ${input} (${names.join(', ')})`);
  }
  for (const b of BLOCKS) {
    const [name] = b, input = INPUTS[b[1]], at = `layout.${input}.${name}`, s = given[input]![name];
    need(s !== undefined, where, `${at} is missing`);
    need(Array.isArray(s) && s.length === 2 && s.every(Number.isInteger) && 0 <= s[0] && s[0] < s[1], where,
      `${at} must be [start, stop] with 0 <= start < stop, not ${fmt(s)}`);
    const [start, stop] = s as Slice, want = blockWidth(b, joints);
    need(stop - start === want, where,
      `${at} ${fmt(s)} is ${stop - start} wide, expected ${b[2]} x ${b[3] === 'joint' ? `${joints} joints` : `${K} key joints`} = ${want}`);
    need(stop <= widths[input], where, `${at} ${fmt(s)} runs past the ${input} input's ${widths[input]} columns`);
    for (const [other, o] of Object.entries(groups[input])) {
      need(stop <= o.start || o.stop <= start, where, `${at} ${fmt(s)} overlaps ${input}.${other} ${fmt([o.start, o.stop])}`);
    }
    const block = { start, stop };
    groups[input][name] = block;
    order[input].push(block);
    if ((TARGET_BLOCKS as readonly string[]).includes(name)) order.targets.push(block);
    if ((COST_BLOCKS as readonly string[]).includes(name)) order.costs.push(block);
  }
  for (const input of Object.keys(groups) as Input[]) {
    const used = span(order[input]);
    need(used === widths[input], where, `layout.${input} fills ${used} of the ${input} input's ${widths[input]} columns`);
  }
  const { phase: p, pose: s, control: c } = groups;
  return {
    joints, order,
    phase: { width: widths.phase, phase: p.phase },
    pose: { width: widths.pose, pos: s.pos, rot: s.rot, vel: s.vel },
    control: { width: widths.control, targetPos: c.target_pos, targetRot: c.target_rot, costPos: c.cost_pos, costRot: c.cost_rot },
  };
}

/** The data's layout for J joints (inputLayout): the order of a rig's vectors and of the fixtures. */
export function dataLayout(joints: number): Layout {
  const slices = inputLayout(joints);
  const width = (i: Input) => Math.max(...Object.values(slices[i]).map((s) => s[1]));
  return parseLayout(slices, joints, { phase: width('phase'), pose: width('pose'), control: width('control') }, 'inputLayout');
}

/** The last (feature) dimension of a model's tensor, or NaN. */
function tensorWidth(specs: TensorSpec[] | undefined, name: string): number {
  const shape = specs?.find((t) => t.name === name)?.shape;
  const w = shape?.[shape.length - 1];
  return typeof w === 'number' && Number.isInteger(w) && w > 0 ? w : NaN;
}

/** A model's layout, checked against its rig and its graph's inputs and outputs. */
function modelLayout(model: ModelEntry, joints: number, where: string): Layout {
  const widths = { phase: 0, pose: 0, control: 0 };
  for (const input of Object.keys(widths) as Input[]) {
    widths[input] = tensorWidth(model.inputs, input);
    need(widths[input] > 0, where, `input "${input}" has no fixed width`);
  }
  const layout = parseLayout(model.layout, joints, widths, where);
  // the loop feeds next_phase and next_pose back as the next inputs: same width, same layout
  for (const [out, want] of [['next_phase', widths.phase], ['next_pose', widths.pose], ['next_cost', span(layout.order.costs)]] as const) {
    const got = tensorWidth(model.outputs, out);
    need(got === want, where, `output "${out}" is ${got} wide, expected ${want}`);
  }
  return layout;
}

export const STEP_INPUTS = ['phase', 'pose', 'control'] as const;
export const STEP_OUTPUTS = ['next_phase', 'next_pose', 'next_cost', 'gating'] as const;
const TECHNIQUES = ['fe', 'fc-in', 'fc-cat', 'fs'], MOGENS = ['moe', 'lstm'];
const STARTS = ['reference', 'cold', 'warm-frozen', 'warm-tuned'], EXPERIMENTS = ['E1', 'E2', 'E3', 'E4'];
/** Upper bounds on counts a manifest sets and the runtime allocates or loops by. */
const MAX_LEVELS = 1000, MAX_FPS = 1000, MAX_STATE = 1 << 20; // state: LSTM values per character

type Obj = Record<string, unknown>;
const isObj = (v: unknown): v is Obj => typeof v === 'object' && v !== null && !Array.isArray(v);
/** A number the runtime can compute with: finite and within MAX_METRES (positions, rotations, phases). */
const isValue = (v: unknown): v is number => typeof v === 'number' && Math.abs(v) <= MAX_METRES;
const values = (v: unknown, n?: number): v is number[] =>
  Array.isArray(v) && (n === undefined || v.length === n) && v.every(isValue);
const isCount = (v: unknown, max: number): v is number => Number.isInteger(v) && (v as number) >= 1 && (v as number) <= max;
const sameList = (a: unknown, b: readonly number[]) => Array.isArray(a) && a.length === b.length && a.every((x, i) => x === b[i]);

/**
 * The parts of a manifest's rig entry the runtime reads, checked against the parsed rig: the
 * index lists are the rig's own, the vectors have their widths and values within MAX_METRES,
 * the reach and timing settings are positive.
 */
function checkRigEntry(e: Obj, rig: Rig, w: string): void {
  need(e.joints === rig.numJoints, w, `joints ${fmt(e.joints)} but the rig file has ${rig.numJoints}`);
  const hips = [rig.role('left_thigh'), rig.role('right_thigh')];
  for (const [at, want] of [['key', rig.keyJoints], ['selected', rig.selectedJoints], ['hips', hips]] as const) {
    need(sameList(e[at], want), w, `${at} must be the rig's ${at === 'hips' ? 'thigh' : at} joints ${fmt(want)}`);
  }
  const home = e.home as Obj | undefined, reach = e.reach as Obj | undefined, start = e.start as Obj | undefined;
  need(isObj(home) && isObj(reach) && isObj(start), w, 'needs "home", "reach" and "start" objects');
  const data = dataLayout(rig.numJoints);
  for (const [at, got, n] of [['start.phase', start.phase, data.phase.width], ['start.pose', start.pose, data.pose.width],
    ['home.targets', home.targets, span(data.order.targets)]] as const) {
    need(values(got, n), w, `${at} must have ${n} values of at most ${MAX_METRES}`);
  }
  for (const [at, n] of [['hand_pos', 3], ['hand_rot', 9], ['shoulder', 3]] as const) {
    const v = home[at];
    need(Array.isArray(v) && v.length === 2 && v.every((x) => values(x, n)), w, `home.${at} must be 2 lists of ${n} values of at most ${MAX_METRES}`);
  }
  const { centre, radii, height, levels, points_per_level: ppl, contact_radius: cr, reach_time: rt } = reach;
  need(values(centre, 3), w, 'reach.centre must be 3 values');
  need(values(radii) && radii.length > 0 && radii.every((r) => r > 0), w, 'reach.radii must be positive values');
  need(values(height, 2) && height[0] <= height[1], w, 'reach.height must be [low, high]');
  need(isCount(levels, MAX_LEVELS) && isCount(ppl, MAX_LEVELS), w, `reach.levels and reach.points_per_level must be integers in 1..${MAX_LEVELS}`);
  need(isValue(cr) && cr > 0, w, 'reach.contact_radius must be a positive value');
  need(values(rt, 2) && rt[0] >= 0 && rt[1] >= 0, w, 'reach.reach_time must be 2 values >= 0 (s)');
  need(isValue(e.fps) && e.fps > 0 && e.fps <= MAX_FPS, w, `fps must be in (0, ${MAX_FPS}]`);
  if (e.mesh === undefined) return;
  const mesh = e.mesh as Obj;
  // a plain name in the models folder, or in its user/ folder (adapted rigs: withUserManifest)
  need(isObj(mesh) && typeof mesh.file === 'string' && /^(user\/)?[A-Za-z0-9_.-]+\.glb$/.test(mesh.file), w, 'mesh.file must be a plain .glb file name');
  need(typeof mesh.sha256 === 'string' && /^[0-9a-f]{64}$/.test(mesh.sha256) && Number.isInteger(mesh.bytes) && (mesh.bytes as number) > 0, w,
    'mesh needs sha256 (64 lowercase hex digits) and bytes (a positive integer)');
  need(fileSource(rig) !== null, w, 'mesh given, but the rig file has no glTF node mapping (source.nodes)');
}

/** A tensor list: each {name: string, shape: list}. */
const tensors = (v: unknown): v is TensorSpec[] =>
  Array.isArray(v) && v.every((t) => isObj(t) && typeof t.name === 'string' && Array.isArray(t.shape));

/** The fields of a model entry the runtime and the page read (its layout is parseLayout's). */
function checkModel(model: Obj, w: string): void {
  // a plain name in the models folder, or in its user/ folder (adapted rigs: withUserManifest)
  need(typeof model.file === 'string' && /^(user\/)?[A-Za-z0-9_.-]+\.onnx$/.test(model.file), w, 'file must be a plain .onnx file name');
  need(typeof model.sha256 === 'string' && /^[0-9a-f]{64}$/.test(model.sha256), w, 'sha256 must be 64 lowercase hex digits');
  need(Number.isInteger(model.bytes) && (model.bytes as number) > 0, w, 'bytes must be a positive integer');
  for (const [at, known] of [['technique', TECHNIQUES], ['mogen', MOGENS], ['start', STARTS], ['experiment', EXPERIMENTS]] as const) {
    need(known.includes(model[at] as string), w, `${at} must be one of ${known.join(', ')}, not ${fmt(model[at])}`);
  }
  need(tensors(model.inputs) && tensors(model.outputs), w, '"inputs" and "outputs" must be lists of {name, shape}');
  const ins = model.inputs.map((t) => t.name), outs = model.outputs.map((t) => t.name);
  for (const n of STEP_INPUTS) need(ins.includes(n), w, `no input "${n}"`);
  for (const n of STEP_OUTPUTS) need(outs.includes(n), w, `no output "${n}"`);
  need(Number.isInteger(model.experts) && (model.experts as number) >= 0, w, 'experts must be an integer >= 0');
  const gating = tensorWidth(model.outputs, 'gating'), want = Math.max(1, model.experts as number);
  need(gating === want, w, `output "gating" is ${gating} wide, expected ${want} (experts ${model.experts})`);
  need(isValue(model.fps) && model.fps > 0 && model.fps <= MAX_FPS, w, `fps must be in (0, ${MAX_FPS}]`);
  const state = model.state;
  if (state === null) return;
  need(isObj(state) && isCount(state.layers, MAX_STATE) && isCount(state.hidden, MAX_STATE)
    && (state.layers as number) * (state.hidden as number) <= MAX_STATE, w,
  `state must be null or {layers, hidden} with at most ${MAX_STATE} values`);
  for (const n of ['h', 'c']) {
    const shape = model.inputs.find((t) => t.name === n)?.shape;
    need(shape && fmt(shape) === fmt([state.layers, 'batch', state.hidden]), w,
      `a stateful model needs input "${n}" of shape ${fmt([state.layers, 'batch', state.hidden])}`);
  }
}

/** Parse and check a manifest (already JSON-decoded); `where` names it in errors. */
export function parseManifest(data: unknown, where = 'manifest.json'): Catalog {
  need(isObj(data), where, 'not a JSON object');
  const m = data as unknown as Manifest;
  need(m.format === MANIFEST_FORMAT, where, `format is ${fmt(m.format)}, expected "${MANIFEST_FORMAT}"`);
  need(m.version === MANIFEST_VERSION, where, `version ${fmt(m.version)} is not supported (expected ${MANIFEST_VERSION})`);
  need(isObj(m.rigs), where, 'no "rigs" object');
  need(Array.isArray(m.models) && m.models.length > 0, where, 'no "models"');
  const rigs = new Map<string, { entry: RigEntry; rig: Rig }>();
  for (const [name, entry] of Object.entries(m.rigs)) {
    const w = `${where}: rigs.${cut(name)}`;
    need(isObj(entry), w, 'not an object');
    const rig = parseRig(entry.rig, w);
    checkRigEntry(entry, rig, w);
    rigs.set(name, { entry, rig });
  }
  const models = new Map<string, ModelEntry>();
  const layouts = new Map<string, Layout>();
  for (const [i, model] of m.models.entries()) {
    const id = isObj(model) && typeof model.id === 'string' ? model.id : '';
    const w = `${where}: models[${i}]${id ? ` (${cut(id)})` : ''}`;
    need(isObj(model), w, 'not an object');
    need(id && !models.has(id), w, 'missing or duplicate id');
    need(typeof model.rig === 'string' && rigs.has(model.rig), w, `rig ${fmt(model.rig)} is not in "rigs"`);
    checkModel(model as unknown as Obj, w);
    layouts.set(id, modelLayout(model, rigs.get(model.rig)!.rig.numJoints, w));
    models.set(id, model);
  }
  need(Array.isArray(m.default_view) && m.default_view.every((id) => typeof id === 'string'), where, '"default_view" must be a list of model ids');
  for (const id of m.default_view) need(models.has(id), where, `default_view names unknown model ${fmt(id)}`);
  return { manifest: m, rigs, models, layouts };
}

/** Parse manifest JSON text (a fetched file's body); unreadable JSON is a ManifestError too. */
export function parseManifestText(text: string, where = 'manifest.json'): Catalog {
  let data: unknown;
  try {
    data = JSON.parse(text);
  } catch (e) {
    throw new ManifestError(`${where}: not readable JSON (${brief(e instanceof Error ? e.message.split('\n')[0] : String(e), 200)})`);
  }
  return parseManifest(data, where);
}

/** Where `python -m onerig adapt` writes adapted rigs, relative to the models folder. */
export const USER_DIR = 'user/';

/**
 * The bundled manifest with a user manifest's rigs and models added (public/models/user/,
 * written by `python -m onerig adapt`): the user's files resolve under USER_DIR and its default
 * view follows the bundled one, so the page lists adapted rigs next to the bundled ones. A user
 * rig or model whose name the bundled manifest already has is left out and named in `skipped`.
 * Throws ManifestError (naming user/manifest.json) when the user manifest itself is malformed.
 */
export function withUserManifest(bundled: Manifest, user: unknown): { manifest: Manifest; skipped: string[] } {
  const where = `${USER_DIR}manifest.json`;
  const u = parseManifest(user, where).manifest;
  const skipped: string[] = [];
  const rigs = { ...bundled.rigs };
  for (const [name, entry] of Object.entries(u.rigs)) {
    if (name in bundled.rigs) skipped.push(`rig ${name}`);
    else rigs[name] = entry.mesh ? { ...entry, mesh: { ...entry.mesh, file: USER_DIR + entry.mesh.file } } : entry;
  }
  const ids = new Set(bundled.models.map((m) => m.id));
  const models = [...bundled.models];
  for (const m of u.models) {
    if (ids.has(m.id) || !(m.rig in rigs) || m.rig in bundled.rigs) skipped.push(`model ${m.id}`);
    else models.push({ ...m, file: USER_DIR + m.file });
  }
  const added = new Set(models.slice(bundled.models.length).map((m) => m.id));
  const manifest = { ...bundled, rigs, models, default_view: [...bundled.default_view, ...u.default_view.filter((id) => added.has(id))] };
  parseManifest(manifest, `manifest.json + ${where}`); // the merged catalogue must hold together too
  return { manifest, skipped };
}
