/**
 * public/models/manifest.json: types and a pure parse (no fetching here).
 *
 * Written by `python -m onerig export`; schemas/manifest.schema.json is the full contract and
 * `npm test` validates the shipped file against it. parseManifest checks what the runtime
 * relies on and turns each rig's file into a Rig (web/rig.ts), so the app never reads a
 * field the manifest does not carry. Errors are one line: "WHERE: problem".
 */
import { parseRig, type Rig } from '../rig';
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
}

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

const fmt = (s: unknown) => JSON.stringify(s);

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
    for (const n of Object.keys(g)) need(names.includes(n), where, `layout.${input}.${n} is not a block of ${input} (${names.join(', ')})`);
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

/** Parse and check a manifest (already JSON-decoded); `where` names it in errors. */
export function parseManifest(data: unknown, where = 'manifest.json'): Catalog {
  need(data && typeof data === 'object' && !Array.isArray(data), where, 'not a JSON object');
  const m = data as Manifest;
  need(m.format === MANIFEST_FORMAT, where, `format is ${JSON.stringify(m.format)}, expected "${MANIFEST_FORMAT}"`);
  need(m.version === MANIFEST_VERSION, where, `version ${m.version} is not supported (expected ${MANIFEST_VERSION})`);
  need(m.rigs && typeof m.rigs === 'object', where, 'no "rigs" object');
  need(Array.isArray(m.models) && m.models.length > 0, where, 'no "models"');
  const rigs = new Map<string, { entry: RigEntry; rig: Rig }>();
  for (const [name, entry] of Object.entries(m.rigs)) {
    const w = `${where}: rigs.${name}`;
    const rig = parseRig(entry.rig, w);
    need(entry.joints === rig.numJoints, w, `joints ${entry.joints} but the rig file has ${rig.numJoints}`);
    need(Array.isArray(entry.key) && entry.key.length === K, w, `key must list ${K} joints`);
    const data = dataLayout(rig.numJoints);
    for (const [at, got, want] of [['start.phase', entry.start?.phase, data.phase.width], ['start.pose', entry.start?.pose, data.pose.width],
      ['home.targets', entry.home?.targets, span(data.order.targets)]] as const) {
      need(got?.length === want, w, `${at} must have ${want} values`);
    }
    rigs.set(name, { entry, rig });
  }
  const models = new Map<string, ModelEntry>();
  const layouts = new Map<string, Layout>();
  for (const [i, model] of m.models.entries()) {
    const w = `${where}: models[${i}]${model?.id ? ` (${model.id})` : ''}`;
    need(typeof model.id === 'string' && !models.has(model.id), w, 'missing or duplicate id');
    need(rigs.has(model.rig), w, `rig ${JSON.stringify(model.rig)} is not in "rigs"`);
    need(typeof model.file === 'string' && model.file.endsWith('.onnx'), w, 'file must be an .onnx name');
    const ins = model.inputs?.map((t) => t.name) ?? [];
    const outs = model.outputs?.map((t) => t.name) ?? [];
    for (const n of STEP_INPUTS) need(ins.includes(n), w, `no input "${n}"`);
    for (const n of STEP_OUTPUTS) need(outs.includes(n), w, `no output "${n}"`);
    if (model.state) need(ins.includes('h') && ins.includes('c'), w, 'a stateful model needs inputs "h" and "c"');
    layouts.set(model.id, modelLayout(model, rigs.get(model.rig)!.rig.numJoints, w));
    models.set(model.id, model);
  }
  for (const id of m.default_view ?? []) need(models.has(id), where, `default_view names unknown model ${id}`);
  return { manifest: m, rigs, models, layouts };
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
    else rigs[name] = entry;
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
