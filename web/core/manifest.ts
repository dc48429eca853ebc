/**
 * public/models/manifest.json: types and a pure parse (no fetching here).
 *
 * Written by `python -m onerig export`; schemas/manifest.schema.json is the full contract and
 * `npm test` validates the shipped file against it. parseManifest checks what the runtime
 * relies on and turns each rig's file into a Rig (web/rig.ts), so the app never reads a
 * field the manifest does not carry. Errors are one line: "WHERE: problem".
 */
import { parseRig, type Rig } from '../rig';

export const MANIFEST_FORMAT = 'onerig.manifest';
export const MANIFEST_VERSION = 1;

export class ManifestError extends Error {
  constructor(message: string) {
    super(message);
    this.name = 'ManifestError';
  }
}

export type Slice = [number, number];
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
  layout: { phase: Record<string, Slice>; pose: Record<string, Slice>; control: Record<string, Slice> };
  state: { layers: number; hidden: number } | null;
  experts: number;
  phase_blend: number;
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

/** A manifest with its rigs parsed. */
export interface Catalog {
  manifest: Manifest;
  rigs: Map<string, { entry: RigEntry; rig: Rig }>;
  models: Map<string, ModelEntry>;
}

function need(cond: unknown, where: string, problem: string): asserts cond {
  if (!cond) throw new ManifestError(`${where}: ${problem}`);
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
    need(Array.isArray(entry.key) && entry.key.length === 4, w, 'key must list 4 joints');
    need(entry.start?.pose?.length === 12 * rig.numJoints, w, `start.pose must have ${12 * rig.numJoints} values`);
    need(entry.home?.targets?.length === 36, w, 'home.targets must have 36 values');
    rigs.set(name, { entry, rig });
  }
  const models = new Map<string, ModelEntry>();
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
    models.set(model.id, model);
  }
  for (const id of m.default_view ?? []) need(models.has(id), where, `default_view names unknown model ${id}`);
  return { manifest: m, rigs, models };
}
