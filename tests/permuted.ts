/**
 * Test helpers: the shipped manifest with one model's layout permuted, plain conversions
 * between a layout's rows and the data's order (written from the raw slices, independently of
 * web/core), and a toy step function in the data's order that any layout can be run through.
 */
import { readFileSync } from 'node:fs';
import { join } from 'node:path';
import { fileURLToPath } from 'node:url';
import type { LayoutSlices, Manifest, Slice } from '../web/core/manifest';
import type { RunStep, StepOutputs } from '../web/core/rollout';

const ROOT = fileURLToPath(new URL('..', import.meta.url));
export const readManifest = (): Manifest => JSON.parse(readFileSync(join(ROOT, 'public', 'models', 'manifest.json'), 'utf8'));

type Input = keyof LayoutSlices;

/** The same blocks, each input's blocks packed in a new order. */
export function permute(slices: LayoutSlices, order: { [I in Input]?: string[] }): LayoutSlices {
  const out = structuredClone(slices);
  for (const [input, names] of Object.entries(order) as [Input, string[]][]) {
    let at = 0;
    out[input] = {};
    for (const n of names) {
      const [a, b] = slices[input][n];
      out[input][n] = [at, at + b - a];
      at += b - a;
    }
  }
  return out;
}

/** Every pose and control block somewhere else: vel | pos | rot and cost_rot | cost_pos | target_rot | target_pos. */
export const PERMUTATION = {
  pose: ['vel', 'pos', 'rot'],
  control: ['cost_rot', 'cost_pos', 'target_rot', 'target_pos'],
};

/** The shipped manifest with model `id`'s layout permuted. */
export function permutedManifest(id: string, order: { [I in Input]?: string[] } = PERMUTATION): Manifest {
  const m = readManifest();
  const model = m.models.find((x) => x.id === id)!;
  model.layout = permute(model.layout, order);
  return m;
}

/** Rows of `input` in layout `from` -> the same rows in layout `to` (same blocks, other places). */
export function convert(from: LayoutSlices, to: LayoutSlices, input: Input, rows: ArrayLike<number>): Float32Array {
  const width = (s: Record<string, Slice>) => Math.max(...Object.values(s).map((x) => x[1]));
  const wf = width(from[input]), wt = width(to[input]), n = rows.length / wf;
  const out = new Float32Array(n * wt);
  for (let r = 0; r < n; r++) {
    for (const [name, [a, b]] of Object.entries(from[input])) {
      const t = to[input][name][0];
      for (let i = 0; i < b - a; i++) out[r * wt + t + i] = rows[r * wf + a + i];
    }
  }
  return out;
}

/**
 * A toy model in the data's layout `data` (J joints, key joints `key`): the key joints move a
 * fifth of the way along cost_pos, every joint drifts by its velocity, the key joints'
 * velocities become their cost_rot, the phase mixes in cost_rot. Every block matters.
 */
export function toyModel(data: LayoutSlices, joints: number, key: number[]) {
  const P = data.pose, C = data.control;
  const wPose = P.vel[1], wControl = C.cost_rot[1], wPhase = data.phase.phase[1];
  const wCost = C.cost_rot[1] - C.cost_pos[0], wCostRot = C.cost_rot[1] - C.cost_rot[0];
  return (phase: Float32Array, pose: Float32Array, control: Float32Array, batch: number) => {
    const next_phase = new Float32Array(phase.length), next_pose = Float32Array.from(pose);
    const next_cost = new Float32Array(batch * wCost);
    for (let i = 0; i < batch; i++) {
      const p = i * wPose, c = i * wControl;
      for (let j = 0; j < joints; j++) {
        for (let a = 0; a < 3; a++) next_pose[p + P.pos[0] + 3 * j + a] += 0.001 * pose[p + P.vel[0] + 3 * j + a];
      }
      key.forEach((j, k) => {
        for (let a = 0; a < 3; a++) {
          next_pose[p + P.pos[0] + 3 * j + a] += 0.2 * control[c + C.cost_pos[0] + 3 * k + a];
          next_pose[p + P.vel[0] + 3 * j + a] = control[c + C.cost_rot[0] + 3 * k + a];
        }
      });
      for (let q = 0; q < wPhase; q++) {
        next_phase[i * wPhase + q] = 0.9 * phase[i * wPhase + q] + 0.1 * control[c + C.cost_rot[0] + (q % wCostRot)];
      }
      next_cost.set(control.subarray(c + C.cost_pos[0], c + C.cost_rot[1]), i * wCost);
    }
    return { next_phase, next_pose, next_cost, gating: new Float32Array(batch * 4).fill(0.25) };
  };
}

/** The toy model run on rows in layout `model` (it computes in `data`, the layout it "was trained" on). */
export function toyRunner(data: LayoutSlices, model: LayoutSlices, joints: number, key: number[]): RunStep {
  const toy = toyModel(data, joints, key);
  return async (x): Promise<StepOutputs> => {
    const y = toy(convert(model, data, 'phase', x.phase), convert(model, data, 'pose', x.pose),
      convert(model, data, 'control', x.control), x.batch);
    return { ...y, next_phase: convert(data, model, 'phase', y.next_phase), next_pose: convert(data, model, 'pose', y.next_pose) };
  };
}
