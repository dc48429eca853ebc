/**
 * Targets out of reach: clampToReach (onerig.data.reaching.clamp_to_reach) brings a target into
 * the rig's reach volume, and Rollout gives the model that point while the target as set stays
 * what is drawn and measured. Without it a model given a target two to four radii away wanders
 * off and may not bring its hands home (docs/hardening.md, "Soak").
 */
import { readFileSync } from 'node:fs';
import { join } from 'node:path';
import { fileURLToPath } from 'node:url';
import fc from 'fast-check';
import { describe, expect, it } from 'vitest';
import { clampToReach, spawnPoint } from '../web/core/autoplay';
import { parseManifest } from '../web/core/manifest';
import { Rollout, type StepInputs, type StepOutputs } from '../web/core/rollout';

const ROOT = fileURLToPath(new URL('..', import.meta.url));
const catalog = parseManifest(JSON.parse(readFileSync(join(ROOT, 'public', 'models', 'manifest.json'), 'utf8')));

describe('clampToReach', () => {
  const reach = catalog.rigs.get('R2')!.entry.reach;
  const c = reach.centre, rMax = Math.max(...reach.radii), [y0, y1] = reach.height;
  const coord = fc.double({ min: -10, max: 10, noNaN: true });

  it('keeps a point inside as it is; turns one behind to its side, pulls one beyond the radius onto the rim', () => {
    fc.assert(fc.property(fc.tuple(coord, coord, coord), (p) => {
      const q = [0, 0, 0];
      clampToReach(reach, p, q);
      const dx = p[0] - c[0], dz = p[2] - c[2], dIn = Math.hypot(dx, dz), qx = q[0] - c[0], qz = q[2] - c[2];
      expect(Math.hypot(qx, qz)).toBeLessThanOrEqual(rMax + 1e-9);
      expect(qz).toBeGreaterThanOrEqual(-1e-9);
      expect(q[1]).toBe(Math.min(Math.max(p[1], y0), y1));
      if (dz >= -1e-9 && dIn <= rMax + 1e-9) {
        expect([q[0], q[2]]).toEqual([p[0], p[2]]);
      } else if (dz >= -1e-9) {
        expect(Math.hypot(qx, qz)).toBeCloseTo(rMax, 9);
        expect(qx * dx + qz * dz).toBeCloseTo(dIn * rMax, 6);
      } else {
        expect(qz).toBe(0);
        expect(qx).toBeCloseTo((dx >= 0 ? 1 : -1) * Math.min(dIn, rMax), 12);
      }
    }), { numRuns: 500, seed: 2021 });
  });

  it('leaves every autoplay and off-grid target of every rig as it is', () => {
    for (const [name, { entry }] of catalog.rigs) {
      const r = entry.reach, q = [0, 0, 0], p = [0, 0, 0], lo = Math.min(...r.radii), hi = Math.max(...r.radii);
      for (let k = 0; k < r.levels * r.points_per_level; k++) { // the grid's frontal points, as Autoplay picks them
        if (Math.cos((2 * Math.PI * (k % r.points_per_level)) / r.points_per_level) < -1e-9) continue;
        for (const radius of r.radii) {
          spawnPoint(r, k, radius, p);
          clampToReach(r, p, q);
          expect(q, `${name} spawn point ${k}`).toEqual(p);
        }
      }
      for (const rad of [lo, hi]) {
        for (const phi of [-Math.PI / 2, -0.5, 0, 1, Math.PI / 2]) { // offgridPoint's ends and middle
          for (const y of r.height) {
            const o = [r.centre[0] + rad * Math.sin(phi), y, r.centre[2] + rad * Math.cos(phi)];
            clampToReach(r, o, q);
            expect(q, name).toEqual(o);
          }
        }
      }
    }
  });
});

describe('Rollout with a target out of reach', () => {
  const id = 'R2-fe-moe-E4', model = catalog.models.get(id)!, layout = catalog.layouts.get(id)!;
  const entry = catalog.rigs.get(model.rig)!.entry, c = layout.control;
  const hand = (row: Float32Array, h: number) => Array.from(row.slice(c.targetPos.start + 3 * h, c.targetPos.start + 3 * h + 3));
  const rot = (row: Float32Array, h: number) => Array.from(row.slice(c.targetRot.start + 6 * h, c.targetRot.start + 6 * h + 6));

  it('gives the model the target within reach, keeps the one set for drawing and contacts', async () => {
    const r = new Rollout(model, layout, entry, 1);
    const far = [entry.reach.centre[0] + 3, entry.reach.height[1] + 2, entry.reach.centre[2] + 2.5];
    const near = [entry.reach.centre[0] - 0.2, entry.reach.height[0], entry.reach.centre[2] + 0.3];
    r.setHandTarget(0, 0, far);
    r.setHandTarget(0, 1, near);
    const within = [0, 0, 0];
    clampToReach(entry.reach, far, within);
    hand(r.control, 0).forEach((v, a) => expect(v).toBeCloseTo(far[a], 5));
    hand(r.modelControl, 0).forEach((v, a) => expect(v).toBeCloseTo(within[a], 5));
    expect(rot(r.modelControl, 0)).not.toEqual(rot(r.control, 0)); // the data's orientation rule, of the point given
    expect(hand(r.modelControl, 1)).toEqual(hand(r.control, 1));
    expect(rot(r.modelControl, 1)).toEqual(rot(r.control, 1));
    let fed: Float32Array | null = null;
    await r.step(async (inputs: StepInputs): Promise<StepOutputs> => {
      fed = Float32Array.from(inputs.control);
      return { next_phase: r.phase, next_pose: r.pose, next_cost: r.cost, gating: r.gating };
    });
    expect(hand(fed!, 0)).toEqual(hand(r.modelControl, 0));
    // the costs that drove the step are the model's, in both rows
    const costs = (row: Float32Array) => [c.costPos, c.costRot].flatMap((b) => Array.from(row.slice(b.start, b.stop)));
    expect(costs(r.control)).toEqual(costs(fed!));
    expect(Math.max(...costs(fed!).map(Math.abs))).toBeGreaterThan(0);
    r.homeHand(0, 0);
    expect(hand(r.modelControl, 0)).toEqual(hand(r.control, 0));
  });
});
