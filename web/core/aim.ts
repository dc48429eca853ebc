/**
 * The hands' aim integral: the loop's push on a hand that has settled short of its target
 * (training/onerig/eval/aim.py, the same code and names; docs/hardening.md). Once a hand has
 * been stalled (slower than STALL_SPEED) for SETTLE / 2 seconds while off its target (further
 * than MIN_ERROR), the target the network is given moves on along the hand's error by `gain` of
 * it each frame, up to LIMIT metres and RATIO times the error now, and never out of the rig's
 * reach volume (the pushed target is clamped into it, the push is what is left; a target outside
 * the volume, such as a low home, keeps its push unclamped). The stall, the settling and the distance are ramps, so the
 * loop stays continuous. A new target starts the push and the settling from zero. The gain is
 * the model's (manifest `aim_integral`, 0 off). Allocates nothing per frame.
 */
import { clampToReach } from './autoplay';
import type { RigEntry } from './manifest';

export const STALL_SPEED = 0.1; // m/s: a hand slower than this is stalled (fully below half of it)
export const MIN_ERROR = 0.05; // m: a hand nearer its target than this gets no push (fully beyond twice it)
export const LIMIT = 0.3; // m: the push's largest length
export const RATIO = 2; // the push is at most this many times the hand's error now
export const SETTLE = 0.5; // s: stalled this long, a hand gets the whole push (half of it: none yet)
export const WITHIN = 1e-6; // m: a target this near the reach volume is in it (a float32 point on its rim)

const scratch = new Float64Array(3);
const scratchGoal = new Float64Array(3);

export class AimIntegral {
  /** [B, 2, 3] each hand's push, root space (m) */
  readonly push: Float64Array;
  private readonly goal: Float64Array; // [B, 2, 3] the target of the last update
  private readonly hand: Float64Array; // [B, 2, 3] the hand of the last update
  private readonly settled: Float64Array; // [B, 2] frames stalled (up while still, down while moving)
  private readonly started: Uint8Array; // [B, 2]
  private readonly step: number; // m a frame
  private readonly settleFrames: number;

  /** reach: the volume a pushed target stays in (null: none, the unit tests) */
  constructor(batch: number, readonly gain: number, fps: number, readonly reach: RigEntry['reach'] | null = null) {
    this.push = new Float64Array(batch * 6);
    this.goal = new Float64Array(batch * 6);
    this.hand = new Float64Array(batch * 6);
    this.settled = new Float64Array(batch * 2);
    this.started = new Uint8Array(batch * 2);
    this.step = STALL_SPEED / fps;
    this.settleFrames = SETTLE * fps;
  }

  /** Character i starts again: its hands' pushes from zero, their last positions forgotten. */
  reset(i: number): void {
    this.started[2 * i] = this.started[2 * i + 1] = 0;
    this.settled[2 * i] = this.settled[2 * i + 1] = 0;
    this.push.fill(0, 6 * i, 6 * i + 6);
  }

  /**
   * One step of hand k (0 left, 1 right) of character i: goal g[go..go+3] its target as the
   * network is given it, hand h[ho..ho+3] its position in the pose about to be fed. Returns the
   * offset into `push` of this hand's push (3 numbers) to add to the goal.
   */
  update(i: number, k: number, g: ArrayLike<number>, go: number, h: ArrayLike<number>, ho: number): number {
    const s = 2 * i + k, o = 3 * s, p = this.push, lg = this.goal, lh = this.hand;
    if (!this.started[s]) {
      this.started[s] = 1;
      this.settled[s] = 0;
      for (let a = 0; a < 3; a++) { p[o + a] = 0; lg[o + a] = g[go + a]; lh[o + a] = h[ho + a]; }
    }
    if (g[go] !== lg[o] || g[go + 1] !== lg[o + 1] || g[go + 2] !== lg[o + 2]) {
      p[o] = p[o + 1] = p[o + 2] = 0;
      this.settled[s] = 0;
    }
    const ex = g[go] - h[ho], ey = g[go + 1] - h[ho + 1], ez = g[go + 2] - h[ho + 2];
    const moved = Math.hypot(h[ho] - lh[o], h[ho + 1] - lh[o + 1], h[ho + 2] - lh[o + 2]);
    const stalled = clamp01(2 - (2 * moved) / this.step);
    this.settled[s] = Math.min(Math.max(this.settled[s] + 2 * stalled - 1, 0), this.settleFrames);
    const settled = clamp01((2 * this.settled[s]) / this.settleFrames - 1);
    const dist = Math.hypot(ex, ey, ez), off = clamp01((dist - MIN_ERROR) / MIN_ERROR);
    const w = this.gain * settled * off;
    let px = p[o] + w * ex, py = p[o + 1] + w * ey, pz = p[o + 2] + w * ez;
    // at most LIMIT and at most RATIO times the error now: no wind-up while the network does not
    // answer, and a push that fades as the hand comes onto its target
    const cap = Math.min(LIMIT, RATIO * dist);
    const scale = Math.min(1, cap / Math.max(Math.hypot(px, py, pz), 1e-12));
    px *= scale; py *= scale; pz *= scale;
    if (this.reach) {
      // the pushed target inside the volume, the push what is left of it (a goal outside keeps its push)
      for (let a = 0; a < 3; a++) scratchGoal[a] = g[go + a];
      clampToReach(this.reach, scratchGoal, scratch);
      if (Math.abs(scratch[0] - scratchGoal[0]) <= WITHIN && Math.abs(scratch[1] - scratchGoal[1]) <= WITHIN
        && Math.abs(scratch[2] - scratchGoal[2]) <= WITHIN) {
        scratch[0] = scratchGoal[0] + px; scratch[1] = scratchGoal[1] + py; scratch[2] = scratchGoal[2] + pz;
        clampToReach(this.reach, scratch, scratch);
        px = scratch[0] - scratchGoal[0]; py = scratch[1] - scratchGoal[1]; pz = scratch[2] - scratchGoal[2];
      }
    }
    p[o] = px; p[o + 1] = py; p[o + 2] = pz;
    for (let a = 0; a < 3; a++) { lg[o + a] = g[go + a]; lh[o + a] = h[ho + a]; }
    return o;
  }
}

function clamp01(v: number): number {
  return v < 0 ? 0 : v > 1 ? 1 : v;
}
