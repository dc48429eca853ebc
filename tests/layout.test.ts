/**
 * The manifest's per-model layout is what the runtime reads and writes by: a model whose
 * layout has its blocks in another order runs exactly like the shipped one with every block
 * moved accordingly (costs, targets, hand positions, the drawn bones), and layouts the runtime
 * cannot follow are refused with one line naming the file, the model and the problem.
 */
import { describe, expect, it } from 'vitest';
import { dataLayout, ManifestError, parseManifest, type LayoutSlices, type Manifest } from '../web/core/manifest';
import { PoseToBones } from '../web/core/pose';
import { Rollout } from '../web/core/rollout';
import { convert, PERMUTATION, permutedManifest, readManifest, toyRunner } from './permuted';

const ID = 'R1-fe-moe-E1';
const plain = parseManifest(readManifest(), 'manifest.json');
const permuted = parseManifest(permutedManifest(ID), 'manifest.json');
const model = plain.models.get(ID)!;
const { entry, rig } = plain.rigs.get(model.rig)!;
const A: LayoutSlices = plain.models.get(ID)!.layout, B: LayoutSlices = permuted.models.get(ID)!.layout;

describe('a permuted layout', () => {
  it('is read from the manifest', () => {
    const a = plain.layouts.get(ID)!, b = permuted.layouts.get(ID)!;
    const j = entry.joints;
    expect(a).toEqual(dataLayout(j));
    expect(b.pose.vel).toEqual({ start: 0, stop: 3 * j });
    expect(b.pose.pos).toEqual({ start: 3 * j, stop: 6 * j });
    expect(b.control.costRot).toEqual({ start: 0, stop: 12 });
    expect(b.control.costPos).toEqual({ start: 12, stop: 24 });
    expect(b.control.targetRot).toEqual({ start: 24, stop: 48 });
    expect(b.control.targetPos).toEqual({ start: 48, stop: 60 });
    // the data's order is kept for the rig's vectors, whatever the places
    expect(b.order.pose).toEqual([b.pose.pos, b.pose.rot, b.pose.vel]);
    expect(b.order.targets).toEqual([b.control.targetPos, b.control.targetRot]);
    expect(b.order.costs).toEqual([b.control.costPos, b.control.costRot]);
  });

  it('drives the rollout: every block lands at its permuted offset', async () => {
    const key = entry.key;
    const ra = new Rollout(model, plain.layouts.get(ID)!, entry, 2);
    const rb = new Rollout(model, permuted.layouts.get(ID)!, entry, 2);
    const runA = toyRunner(A, A, entry.joints, key), runB = toyRunner(A, B, entry.joints, key);
    const moved = entry.home.targets.map((v, i) => v + 0.01 * Math.sin(i)); // a clip frame, data order
    const same = (what: string) => {
      expect(convert(B, A, 'phase', rb.phase), `${what}: phase`).toEqual(ra.phase);
      expect(convert(B, A, 'pose', rb.pose), `${what}: pose`).toEqual(ra.pose);
      expect(convert(B, A, 'control', rb.control), `${what}: control`).toEqual(ra.control);
      const pa = new Float64Array(12), pb = new Float64Array(12);
      for (let i = 0; i < 2; i++) {
        for (let k = 0; k < 4; k++) {
          ra.keyPosition(i, k, pa, 3 * k);
          rb.keyPosition(i, k, pb, 3 * k);
        }
        expect(Array.from(pb), `${what}: key joints of ${i}`).toEqual(Array.from(pa));
        for (const h of [0, 1] as const) expect(rb.handDistance(i, h), `${what}: hand distance`).toBe(ra.handDistance(i, h));
      }
      expect(rb.cost).toEqual(ra.cost);
    };
    same('reset');
    for (const r of [ra, rb]) {
      r.setHandTarget(0, 0, [0.35, 1.15, 0.45]);
      r.setHandTarget(1, 1, [-0.25, 1.0, 0.5]);
    }
    same('targets set');
    const d0 = ra.handDistance(0, 0);
    for (let t = 0; t < 6; t++) {
      await ra.step(runA);
      await rb.step(runB);
      same(`step ${t}`);
    }
    expect(ra.handDistance(0, 0), 'the toy model reaches').toBeLessThan(0.5 * d0);
    for (const r of [ra, rb]) {
      r.homeHand(1, 1);
      r.setTargets(0, moved);
    }
    same('home and clip targets');
    await ra.step(runA);
    await rb.step(runB);
    same('after');
    // explicitly: the costs of the permuted rollout sit where its layout puts them, and the rows differ
    const a = ra.control.subarray(0, 60), b = rb.control.subarray(0, 60);
    expect(b.subarray(0, 12)).toEqual(a.subarray(48, 60)); // cost_rot
    expect(b.subarray(12, 24)).toEqual(a.subarray(36, 48)); // cost_pos
    expect(b.subarray(24, 48)).toEqual(a.subarray(12, 36)); // target_rot
    expect(b.subarray(48, 60)).toEqual(a.subarray(0, 12)); // target_pos
    expect(a.subarray(36, 60).some((v) => Math.abs(v) > 1e-3), 'costs are not all zero').toBe(true);
    expect(b).not.toEqual(a);
    // and the drawn bones
    const j = entry.joints, bones = (layout = plain.layouts.get(ID)!, pose = ra.pose) => {
      const pos = new Float32Array(3 * j), rot = new Float32Array(9 * j);
      new PoseToBones(rig, layout.pose).run(pose, ra.poseWidth, pos, rot);
      return [pos, rot];
    };
    expect(bones(permuted.layouts.get(ID)!, rb.pose)).toEqual(bones());
  });
});

describe('layouts the runtime cannot follow', () => {
  const bad = (edit: (m: Manifest['models'][number]) => void) => {
    const m = readManifest();
    edit(m.models.find((x) => x.id === ID)!);
    return () => parseManifest(m, 'm.json');
  };
  const where = `^m\\.json: models\\[\\d+\\] \\(${ID}\\): `;
  const cases: [string, (m: Manifest['models'][number]) => void, string][] = [
    ['overlap', (m) => { m.layout.control.cost_rot = [40, 52]; }, 'layout\\.control\\.cost_rot \\[40,52\\] overlaps control\\.cost_pos \\[36,48\\]'],
    ['a width', (m) => { m.layout.pose.rot = [93, 270]; }, 'layout\\.pose\\.rot \\[93,270\\] is 177 wide, expected 6 x 31 joints = 186'],
    ['outside', (m) => { m.layout.control.target_pos = [50, 62]; }, 'layout\\.control\\.target_pos \\[50,62\\] runs past the control input\'s 60 columns'],
    ['missing', (m) => { delete m.layout.control.cost_rot; }, 'layout\\.control\\.cost_rot is missing'],
    ['unknown', (m) => { m.layout.pose.acc = [372, 375]; }, 'layout\\.pose\\.acc is not a block of pose \\(pos, rot, vel\\)'],
    ['a gap', (m) => { m.inputs.find((t) => t.name === 'control')!.shape = ['batch', 64]; },
      'layout\\.control fills 60 of the control input\'s 64 columns'],
    ['no group', (m) => { delete (m.layout as Partial<LayoutSlices>).phase; }, 'layout has no "phase" object'],
    ['not a slice', (m) => { m.layout.phase.phase = [8, 0]; }, 'layout\\.phase\\.phase must be \\[start, stop\\] with 0 <= start < stop, not \\[8,0\\]'],
    ['an output', (m) => { m.outputs.find((t) => t.name === 'next_pose')!.shape = ['batch', 371]; },
      'output "next_pose" is 371 wide, expected 372'],
  ];
  it.each(cases)('refuses %s with one line', (_, edit, problem) => {
    const parse = bad(edit);
    expect(parse).toThrow(ManifestError);
    expect(parse).toThrow(new RegExp(`${where}${problem}$`));
  });

  it('accepts any order of the same blocks', () => {
    const orders = [
      { pose: ['rot', 'vel', 'pos'] }, { control: ['cost_pos', 'cost_rot', 'target_pos', 'target_rot'] },
      { ...PERMUTATION, control: ['target_rot', 'cost_pos', 'target_pos', 'cost_rot'] }, PERMUTATION,
    ];
    for (const o of orders) expect(() => parseManifest(permutedManifest(ID, o))).not.toThrow();
  });
});
