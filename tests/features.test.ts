/**
 * web/core feature functions against the Python reference (tests/fixtures/features-<rig>.json,
 * written by `python -m onerig export` from onerig.kinematics / onerig.data.features), for
 * every rig in the manifest. Tolerance 1e-5: the fixtures are rounded to 7 decimals and the
 * TypeScript runs in float64.
 */
import { readFileSync } from 'node:fs';
import { join } from 'node:path';
import { fileURLToPath } from 'node:url';
import { describe, expect, it } from 'vitest';
import { costsFromPose, controlFor, targetRotation } from '../web/core/features';
import {
  CLAVICLE_CAP, forwardKinematics, fromRootSpace, LIMB_ROLES, localFromGlobal, matrixTo6d, matrixToQuat, quatToMatrix, rootFrame,
  rotationBetween, sixdToMatrix, toRootSpace,
} from '../web/core/kinematics';
import { dataLayout, parseManifest, type Block } from '../web/core/manifest';
import { PoseToBones } from '../web/core/pose';

const ROOT = fileURLToPath(new URL('..', import.meta.url));
const readJson = (path: string) => JSON.parse(readFileSync(path, 'utf8'));
const catalog = parseManifest(readJson(join(ROOT, 'public', 'models', 'manifest.json')));
const TOL = 1e-5;

const flat = (a: number[] | number[][]) => (a as number[]).flat(2) as number[];
/** The values of some blocks of a row, packed. */
const pick = (blocks: readonly Block[], row: ArrayLike<number>) => blocks.flatMap((b) => Array.from(row).slice(b.start, b.stop));
function close(got: ArrayLike<number>, want: number[] | number[][], what: string, tol = TOL) {
  const w = flat(want);
  expect(got.length, what).toBe(w.length);
  let m = 0;
  for (let i = 0; i < w.length; i++) m = Math.max(m, Math.abs(got[i] - w[i]));
  expect(Number.isNaN(m) ? Infinity : m, `${what}: max abs diff`).toBeLessThanOrEqual(tol);
}

describe.each([...catalog.rigs.keys()])('features of %s', (rigName) => {
  const fx = readJson(join(ROOT, 'tests', 'fixtures', `features-${rigName}.json`));
  const { rig, entry } = catalog.rigs.get(rigName)!;
  const j = fx.joints as number;
  const data = dataLayout(j); // the fixtures' order
  const pose = Float64Array.from(fx.pose);
  const mats = new Float64Array(9 * j);
  for (let i = 0; i < j; i++) sixdToMatrix(pose, data.pose.rot.start + 6 * i, mats, 9 * i);

  it('6D -> matrix -> quaternion -> matrix -> 6D', () => {
    close(mats, fx.sixd_to_matrix, 'sixdToMatrix');
    const q = new Float64Array(4 * j), back = new Float64Array(9 * j), six = new Float64Array(6 * j);
    for (let i = 0; i < j; i++) {
      matrixToQuat(mats, 9 * i, q, 4 * i);
      quatToMatrix(q, 4 * i, back, 9 * i);
      matrixTo6d(mats, 9 * i, six, 6 * i);
    }
    close(q, fx.matrix_to_quat, 'matrixToQuat');
    close(back, fx.quat_to_matrix, 'quatToMatrix');
    close(six, fx.matrix_to_6d, 'matrixTo6d');
  });

  it('local rotations and forward kinematics with the rig offsets', () => {
    const local = new Float64Array(9 * j);
    localFromGlobal(rig.parents, mats, local);
    close(local, fx.local_from_global, 'localFromGlobal');
    const pos = new Float64Array(3 * j), rot = new Float64Array(9 * j);
    forwardKinematics(rig.parents, rig.offsets, local, pose, 0, pos, rot);
    close(pos, fx.forward_kinematics.pos, 'FK positions');
    close(rot, fx.forward_kinematics.rot, 'FK rotations');
    // the renderer's path gives the same bones
    const p2 = new Float64Array(3 * j), r2 = new Float64Array(9 * j);
    new PoseToBones(rig, data.pose, false).run(pose, 0, p2, r2);
    close(p2, fx.forward_kinematics.pos, 'PoseToBones positions');
  });

  it('the drawn pose bends the limbs to the pose\'s hands and feet (two-bone IK, Limbs in Python)', () => {
    const moved = Float64Array.from(fx.limbs.pose);
    const p = new Float64Array(3 * j), r = new Float64Array(9 * j);
    const bones = new PoseToBones(rig, data.pose);
    bones.run(moved, 0, p, r);
    close(p, fx.limbs.pos, 'drawn positions');
    close(r, fx.limbs.rot, 'drawn rotations');
    // each end is met where the limb can reach it; otherwise the limb is straight, pointing at it
    const dist = (a: ArrayLike<number>, i: number, b: ArrayLike<number>, k: number) =>
      Math.hypot(a[3 * i] - b[3 * k], a[3 * i + 1] - b[3 * k + 1], a[3 * i + 2] - b[3 * k + 2]);
    let unreachable = 0;
    for (const limb of LIMB_ROLES) {
      const [a, b, c] = limb.map((role) => rig.role(role));
      const span = dist(p, a, p, b) + dist(p, b, p, c), want = dist(moved, c, p, a);
      if (want < 0.999 * span) {
        expect(dist(p, c, moved, c), `${limb[2]} reaches its point`).toBeLessThan(1e-6);
      } else {
        unreachable++;
        expect(dist(p, a, p, c), `${limb[2]}: limb straight`).toBeCloseTo(span, 5);
        expect(dist(p, c, moved, c), `${limb[2]}: on the line to its point`).toBeCloseTo(want - span, 5);
      }
    }
    expect(unreachable, 'the fixture\'s right hand is out of reach').toBeGreaterThanOrEqual(1);
    // both hands are beyond the arm's reach from the shoulder that plain FK draws; where the rig
    // has clavicles (left_shoulder / right_shoulder roles) they swing, by at most CLAVICLE_CAP,
    // and the left hand (1.5 cm beyond) is then met; R4 has none and its left hand stays short
    const fk = flat(fx.forward_kinematics.pos), decoded = flat(fx.sixd_to_matrix);
    for (const [k, side] of (['left', 'right'] as const).entries()) {
      const [a, b, c] = LIMB_ROLES[2 * k].map((role) => rig.role(role));
      expect(dist(moved, c, fk, a), `${side} hand beyond the arm's reach`).toBeGreaterThan(dist(fk, a, fk, b) + dist(fk, b, fk, c));
      if (!rig.hasRole(`${side}_shoulder`)) continue;
      const i = rig.role(`${side}_shoulder`);
      let trace = 0; // of R_drawn R_decoded^T
      for (let m = 0; m < 9; m++) trace += r[9 * i + m] * decoded[9 * i + m];
      const turn = Math.acos(Math.min(1, (trace - 1) / 2));
      expect(turn, `${side} clavicle turned`).toBeGreaterThan(0.01);
      expect(turn, `${side} clavicle within its cap`).toBeLessThanOrEqual(CLAVICLE_CAP + 1e-5);
    }
    const hand = rig.role('left_hand'), short = dist(p, hand, moved, hand);
    if (rig.hasRole('left_shoulder')) expect(short, 'left hand met after the swing').toBeLessThan(1e-6);
    else expect(short, 'left hand short by 1.5 cm').toBeCloseTo(0.015, 5);
    for (let i = 1; i < j; i++) {
      const l = Math.hypot(rig.offsets[3 * i], rig.offsets[3 * i + 1], rig.offsets[3 * i + 2]);
      expect(Math.abs(dist(p, i, p, rig.parents[i]) - l), `bone ${i}`).toBeLessThan(1e-6);
    }
    // the same pose on a second call, through the same scratch buffers
    const p3 = new Float64Array(3 * j);
    bones.run(moved, 0, p3, r);
    expect(Array.from(p3), 'drawn positions, second call').toEqual(Array.from(p));
    // asked for the hands alone (DrawnHands): the same hands, the same numbers, from a third of the work
    const hands = [rig.role('left_hand'), rig.role('right_hand')];
    const p4 = new Float64Array(3 * j).fill(NaN), r4 = new Float64Array(9 * j).fill(NaN);
    new PoseToBones(rig, data.pose, true, hands).run(moved, 0, p4, r4);
    for (const h of hands) {
      expect(Array.from(p4.subarray(3 * h, 3 * h + 3)), `joint ${h}`).toEqual(Array.from(p.subarray(3 * h, 3 * h + 3)));
      expect(Array.from(r4.subarray(9 * h, 9 * h + 9)), `joint ${h}`).toEqual(Array.from(r.subarray(9 * h, 9 * h + 9)));
    }
    const feet = [rig.role('left_foot'), rig.role('right_foot')];
    expect(feet.every((f) => Number.isNaN(p4[3 * f])), 'the feet were not computed').toBe(true);
  });

  it('root frame and world <-> root space', () => {
    const rs = fx.root_space;
    const wp = Float64Array.from(flat(rs.world_pos)), wr = Float64Array.from(flat(rs.world_rot));
    const rp = new Float64Array(3), rr = new Float64Array(9);
    rootFrame(wp, 3 * fx.hips[0], wp, 3 * fx.hips[1], rp, rr);
    close(rp, rs.root_pos, 'rootFrame position');
    close(rr, rs.root_rot, 'rootFrame rotation');
    const p = new Float64Array(3 * j), r = new Float64Array(9 * j);
    toRootSpace(wp, wr, j, rp, rr, p, r);
    close(p, rs.pos, 'toRootSpace positions');
    close(r, rs.rot, 'toRootSpace rotations');
    const p2 = new Float64Array(3 * j), r2 = new Float64Array(9 * j);
    fromRootSpace(p, r, j, rp, rr, p2, r2);
    close(p2, rs.world_pos, 'fromRootSpace positions');
    close(r2, rs.world_rot, 'fromRootSpace rotations');
  });

  it('costs from the pose and the targets; control_for', () => {
    const control = Float64Array.from(fx.control);
    const { targets, costs } = data.order;
    const row = new Float64Array(data.control.width);
    costsFromPose(pose, 0, control, 0, data, fx.key, row);
    close(pick(costs, row), fx.costs_from_pose, 'costsFromPose');
    expect(pick(targets, row).every((v) => v === 0), 'costsFromPose writes only the costs').toBe(true);
    const out = new Float64Array(data.control.width);
    controlFor(pose, 0, control, 0, data, fx.key, out);
    close(pick(targets, out), pick(targets, control), 'controlFor targets');
    close(pick(costs, out), fx.costs_from_pose, 'controlFor costs');
  });

  it('target orientation follows the training data rule', () => {
    const out = new Float64Array(18);
    const t = flat(fx.target_rotation.targets);
    for (let h = 0; h < 2; h++) {
      targetRotation(t, 3 * h, entry.home.shoulder[h], 0, entry.home.hand_pos[h], 0, entry.home.hand_rot[h], 0, out, 9 * h);
    }
    close(out, fx.target_rotation.rot, 'targetRotation', 1e-5);
  });
});

describe('rotationBetween', () => {
  it('maps a onto b, including the antiparallel case', () => {
    const m = new Float64Array(9), v = new Float64Array(3);
    for (const [a, b] of [[[1, 0, 0], [0, 1, 0]], [[0, 0, 1], [0, 0, -1]], [[1, 2, 3], [-1, 0.5, 2]]]) {
      rotationBetween(a, 0, b, 0, m);
      const n = Math.hypot(...a), nb = Math.hypot(...b);
      for (let r = 0; r < 3; r++) v[r] = (m[3 * r] * a[0] + m[3 * r + 1] * a[1] + m[3 * r + 2] * a[2]) / n;
      close(v, b.map((x) => x / nb), `R a = b for ${a} -> ${b}`, 1e-12);
    }
  });
});
