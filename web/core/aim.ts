/**
 * The hands' aim integral: the loop's push on a hand that has stalled short of its target
 * (training/onerig/eval/aim.py, the same code and names; docs/hardening.md). While a hand is
 * stalled (it moved less than STALL_SPEED) and off its target (further than MIN_ERROR), the
 * target the network is given moves on along the hand's error by `gain` of it each frame, up to
 * LIMIT metres in all; both conditions are ramps, so the loop stays continuous. A new target
 * starts the push from zero. The gain is the model's (manifest `aim_integral`, 0 off).
 * Allocates nothing per frame.
 */

export const STALL_SPEED = 0.1; // m/s: a hand slower than this is stalled (fully below half of it)
export const MIN_ERROR = 0.05; // m: a hand nearer its target than this gets no push (fully beyond twice it)
export const LIMIT = 0.3; // m: the push's largest length

export class AimIntegral {
  /** [B, 2, 3] each hand's push, root space (m) */
  readonly push: Float64Array;
  private readonly goal: Float64Array; // [B, 2, 3] the target of the last update
  private readonly hand: Float64Array; // [B, 2, 3] the hand of the last update
  private readonly started: Uint8Array; // [B, 2]
  private readonly step: number; // m a frame

  constructor(batch: number, readonly gain: number, fps: number) {
    this.push = new Float64Array(batch * 6);
    this.goal = new Float64Array(batch * 6);
    this.hand = new Float64Array(batch * 6);
    this.started = new Uint8Array(batch * 2);
    this.step = STALL_SPEED / fps;
  }

  /** Character i starts again: its hands' pushes from zero, their last positions forgotten. */
  reset(i: number): void {
    this.started[2 * i] = this.started[2 * i + 1] = 0;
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
      for (let a = 0; a < 3; a++) { p[o + a] = 0; lg[o + a] = g[go + a]; lh[o + a] = h[ho + a]; }
    }
    if (g[go] !== lg[o] || g[go + 1] !== lg[o + 1] || g[go + 2] !== lg[o + 2]) p[o] = p[o + 1] = p[o + 2] = 0;
    const ex = g[go] - h[ho], ey = g[go + 1] - h[ho + 1], ez = g[go + 2] - h[ho + 2];
    const moved = Math.hypot(h[ho] - lh[o], h[ho + 1] - lh[o + 1], h[ho + 2] - lh[o + 2]);
    const stalled = clamp01(2 - (2 * moved) / this.step);
    const off = clamp01((Math.hypot(ex, ey, ez) - MIN_ERROR) / MIN_ERROR);
    const w = this.gain * stalled * off;
    const px = p[o] + w * ex, py = p[o + 1] + w * ey, pz = p[o + 2] + w * ez;
    const scale = Math.min(1, LIMIT / Math.max(Math.hypot(px, py, pz), 1e-12));
    p[o] = px * scale; p[o + 1] = py * scale; p[o + 2] = pz * scale;
    for (let a = 0; a < 3; a++) { lg[o + a] = g[go + a]; lh[o + a] = h[ho + a]; }
    return o;
  }
}

function clamp01(v: number): number {
  return v < 0 ? 0 : v > 1 ? 1 : v;
}
