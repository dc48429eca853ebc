/**
 * The hands' aim integral (web/core/aim.ts, onerig.eval.aim): no push while a hand may only be
 * pausing, a push along the error once it has settled off its target, and a pushed target kept
 * in the reach volume (a target outside it keeps its push). The parity rollouts compare the
 * pushes with Python's step by step; these are the same rules on a hand that does not move.
 */
import { describe, expect, it } from 'vitest';
import { AimIntegral, LIMIT, SETTLE } from '../web/core/aim';
import { clampToReach } from '../web/core/autoplay';
import type { RigEntry } from '../web/core/manifest';

const FPS = 60, HALF = (SETTLE * FPS) / 2;
const reach: RigEntry['reach'] = { centre: [0, 1, 0], radii: [0.4, 0.6], height: [0.7, 1.3], levels: 3,
  points_per_level: 8, contact_radius: 0.1, reach_time: [0.4, 0.6] };

function still(aim: AimIntegral, goal: number[], hand: number[], frames: number): number[][] {
  const out: number[][] = [];
  for (let t = 0; t < frames; t++) {
    for (let k = 0; k < 2; k++) aim.update(0, k, goal, 3 * k, hand, 3 * k);
    out.push(Array.from(aim.push));
  }
  return out;
}

describe('AimIntegral', () => {
  it('pushes a still hand off its target only once it has settled, along its error, up to LIMIT', () => {
    const goal = [0.3, 1.0, 0.4, -0.3, 1.0, 0.4], hand = [0.3, 1.0, 0.2, -0.3, 1.0, 0.4];
    const p = still(new AimIntegral(1, 0.05, FPS), goal, hand, 300);
    for (let t = 0; t < HALF; t++) expect(Math.max(...p[t].map(Math.abs))).toBe(0);
    expect(p[2 * HALF][2]).toBeGreaterThan(0);
    expect(Math.abs(p[2 * HALF][0]) + Math.abs(p[2 * HALF][1])).toBe(0); // along the error (z)
    expect(Math.hypot(p[299][0], p[299][1], p[299][2])).toBeCloseTo(LIMIT, 9);
    expect(Math.max(...p[299].slice(3).map(Math.abs))).toBe(0); // the right hand is on its target
  });

  it('keeps a pushed target in the reach volume; a target outside it keeps its push', () => {
    // left: on the rim straight ahead, the hand 0.2 m short and 0.1 m below; right: below the volume
    const goal = [0, 1.2, 0.6, -0.3, 0.5, 0.2], hand = [0, 1.1, 0.4, -0.3, 0.5, 0.0];
    const p = still(new AimIntegral(1, 0.05, FPS, reach), goal, hand, 300)[299];
    const q = [goal[0] + p[0], goal[1] + p[1], goal[2] + p[2]], c = [0, 0, 0];
    clampToReach(reach, q, c);
    for (let a = 0; a < 3; a++) expect(c[a]).toBeCloseTo(q[a], 9);
    expect(Math.abs(p[2])).toBeLessThan(1e-9);
    expect(q[1]).toBeCloseTo(1.3, 9); // pushed up to the top, not out past the rim
    expect(Math.hypot(p[3], p[4], p[5])).toBeCloseTo(LIMIT, 9);
  });
});
