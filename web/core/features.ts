/**
 * Feature functions of the rollout: the mirror of training/onerig/data/features.py
 * (costsFromPose), OMG.control_for (controlFor) and onerig.data.reaching.target_rotation
 * (targetRotation). Layout of one frame (root space, joint-major blocks):
 *   phase [2K] | pose = pos [3J] | rot [6J] | vel [3J] | control = target_pos [3K] |
 *   target_rot [6K] | cost_pos [3K] | cost_rot [3K]
 * with K = 4 key joints (left hand, right hand, left foot, right foot). The manifest carries
 * the same slices per model; `Layout` reads them from there.
 */
import { type Arr, matMul, rotationBetween, sixdToMatrix } from './kinematics';

export const K = 4;
export const N_PHASE = 2 * K;
export const N_CONTROL = 15 * K;
export const N_COST = 6 * K;
/** target_pos | target_rot: what the page sets; the costs follow from them and the pose. */
export const N_TARGETS = 9 * K;

const m1 = new Float64Array(9);
const m2 = new Float64Array(9);
const v1 = new Float64Array(3);

/**
 * Cost features from a (decoded) pose and the targets: pose [12J] at po, control [15K] at co
 * (its first 9K values: target_pos, target_rot) -> out [6K] at oo = cost_pos (target - joint,
 * 3K) | cost_rot (angles between matching right/up/forward axes / pi, 3K).
 */
export function costsFromPose(pose: ArrayLike<number>, po: number, control: ArrayLike<number>, co: number,
  joints: number, key: ArrayLike<number>, out: Arr, oo = 0): void {
  for (let k = 0; k < K; k++) {
    const j = key[k];
    for (let a = 0; a < 3; a++) out[oo + 3 * k + a] = control[co + 3 * k + a] - pose[po + 3 * j + a];
    sixdToMatrix(control, co + 3 * K + 6 * k, m1);
    sixdToMatrix(pose, po + 3 * joints + 6 * j, m2);
    for (let c = 0; c < 3; c++) {
      let dot = m1[c] * m2[c] + m1[3 + c] * m2[3 + c] + m1[6 + c] * m2[6 + c];  // column c
      dot = Math.min(Math.max(dot, -1 + 1e-6), 1 - 1e-6);
      out[oo + 3 * K + 3 * k + c] = Math.acos(dot) / Math.PI;
    }
  }
}

/**
 * The model's control input for a pose: targets [9K] at to, then the costs recomputed from
 * pose [12J] at po -> out [15K] at oo. This is how a moved target takes effect.
 */
export function controlFor(pose: ArrayLike<number>, po: number, targets: ArrayLike<number>, to: number,
  joints: number, key: ArrayLike<number>, out: Arr, oo = 0): void {
  for (let i = 0; i < N_TARGETS; i++) out[oo + i] = targets[to + i];
  costsFromPose(pose, po, out, oo, joints, key, out, oo + N_TARGETS);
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
