/**
 * Feature functions of the rollout: the mirror of training/onerig/data/features.py
 * (BLOCKS, inputLayout, costsFromPose), OMG.control_for (controlFor) and
 * onerig.data.reaching.target_rotation (targetRotation). The blocks of one frame (root space,
 * joint-major), with K = 4 key joints (left hand, right hand, left foot, right foot):
 *   phase: phase [2K] | pose: pos [3J], rot [6J], vel [3J] |
 *   control: target_pos [3K], target_rot [6K], cost_pos [3K], cost_rot [3K]
 * Where each block sits inside its graph input is the model's Layout (web/core/manifest.ts,
 * read from the manifest); everything here takes offsets from it. The vectors of a rig
 * (start.phase, start.pose, home.targets) and of the fixtures are in the data's order:
 * BLOCKS packed, as inputLayout() gives it.
 */
import { type Arr, matMul, rotationBetween, sixdToMatrix } from './kinematics';
import type { Block, Layout, LayoutSlices } from './manifest';

export const K = 4;
/** (name, group, values per joint, per "joint" (J of them) or "key" (K)), in the data's order. */
export const BLOCKS = [
  ['phase', 'P', 2, 'key'],
  ['pos', 'S', 3, 'joint'],
  ['rot', 'S', 6, 'joint'],
  ['vel', 'S', 3, 'joint'],
  ['target_pos', 'V', 3, 'key'],
  ['target_rot', 'V', 6, 'key'],
  ['cost_pos', 'V', 3, 'key'],
  ['cost_rot', 'V', 3, 'key'],
] as const;
/** feature group -> the step graph's input */
export const INPUTS = { P: 'phase', S: 'pose', V: 'control' } as const;
/** the part of the control the model predicts and the loop recomputes */
export const COST_BLOCKS = ['cost_pos', 'cost_rot'] as const;
/** the part of the control the page sets (home.targets is these, packed) */
export const TARGET_BLOCKS = ['target_pos', 'target_rot'] as const;

/** Width of a block for J joints. */
export function blockWidth(block: (typeof BLOCKS)[number], joints: number): number {
  return block[2] * (block[3] === 'joint' ? joints : K);
}

/** The data's blocks inside each step-graph input (offsets relative to the input), BLOCKS packed. */
export function inputLayout(joints: number): LayoutSlices {
  const out: LayoutSlices = { phase: {}, pose: {}, control: {} };
  const next = { phase: 0, pose: 0, control: 0 };
  for (const b of BLOCKS) {
    const input = INPUTS[b[1]], start = next[input];
    next[input] = start + blockWidth(b, joints);
    out[input][b[0]] = [start, next[input]];
  }
  return out;
}

/**
 * Blocks packed one after another (the data's order: start.pose, home.targets, a clip's
 * targets) at src[so..] -> the same blocks of a row of some layout at out[oo..].
 */
export function unpackBlocks(blocks: readonly Block[], src: ArrayLike<number>, so: number, out: Arr, oo: number): void {
  for (const b of blocks) {
    for (let i = b.start; i < b.stop; i++) out[oo + i] = src[so++];
  }
}

const m1 = new Float64Array(9);
const m2 = new Float64Array(9);
const v1 = new Float64Array(3);

/**
 * Cost features from a (decoded) pose row at po and the targets of a control row at co ->
 * cost_pos (target - joint) and cost_rot (angles between matching right/up/forward axes / pi)
 * into the control row `out` at oo (may be `control` itself), all at the layout's offsets.
 */
export function costsFromPose(pose: ArrayLike<number>, po: number, control: ArrayLike<number>, co: number,
  layout: Layout, key: ArrayLike<number>, out: Arr, oo = 0): void {
  const { pos, rot } = layout.pose, c = layout.control;
  for (let k = 0; k < K; k++) {
    const j = key[k];
    const tp = co + c.targetPos.start + 3 * k, jp = po + pos.start + 3 * j, cp = oo + c.costPos.start + 3 * k;
    for (let a = 0; a < 3; a++) out[cp + a] = control[tp + a] - pose[jp + a];
    sixdToMatrix(control, co + c.targetRot.start + 6 * k, m1);
    sixdToMatrix(pose, po + rot.start + 6 * j, m2);
    const cr = oo + c.costRot.start + 3 * k;
    for (let a = 0; a < 3; a++) {
      const dot = m1[a] * m2[a] + m1[3 + a] * m2[3 + a] + m1[6 + a] * m2[6 + a]; // column a
      out[cr + a] = Math.acos(Math.min(Math.max(dot, -1), 1)) / Math.PI; // the value: no guard (onerig rotation_cost)
    }
  }
}

/**
 * The model's control input for a pose: the targets of the control row at co, then the costs
 * recomputed from the pose row at po -> the control row `out` at oo. This is how a moved target
 * takes effect.
 */
export function controlFor(pose: ArrayLike<number>, po: number, control: ArrayLike<number>, co: number,
  layout: Layout, key: ArrayLike<number>, out: Arr, oo = 0): void {
  const { targetPos, targetRot } = layout.control;
  for (let i = targetPos.start; i < targetPos.stop; i++) out[oo + i] = control[co + i];
  for (let i = targetRot.start; i < targetRot.stop; i++) out[oo + i] = control[co + i];
  costsFromPose(pose, po, out, oo, layout, key, out, oo);
}

/**
 * A target's orientation: the home hand rotation turned by the minimal rotation taking
 * (home hand - shoulder) onto (target - shoulder). 3-vectors at offsets, homeRot [9] at ho ->
 * out [9] at oo.
 */
export function targetRotation(target: ArrayLike<number>, to: number, shoulder: ArrayLike<number>, so: number,
  home: ArrayLike<number>, hmo: number, homeRot: ArrayLike<number>, ho: number, out: Arr, oo = 0): void {
  const a = m1.subarray(0, 3);
  for (let i = 0; i < 3; i++) {
    a[i] = home[hmo + i] - shoulder[so + i];
    v1[i] = target[to + i] - shoulder[so + i];
  }
  rotationBetween(a, 0, v1, 0, m2);
  matMul(m2, 0, homeRot, ho, out, oo);
}
