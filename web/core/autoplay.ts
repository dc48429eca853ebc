/**
 * Autoplay: targets spawned like the training data (onerig.data.reaching.spawn_point): points
 * on the reach cylinder (levels x points_per_level around the hips, radius from the rig's
 * radii), the one further to the character's left (+X) for the left hand. Frontal points only
 * (|angle| <= 90 deg), since the data's points behind a planted character are mostly
 * unreachable; now and then both hands go home. Seeded, so a run is reproducible.
 */
import type { RigEntry } from './manifest';

/** A hand within the rig's reach.contact_radius of its target (m) touches it (as the training data has it). */
export function inContact(distance: number, contactRadius: number): boolean {
  return distance < contactRadius;
}

/** mulberry32: a tiny seeded PRNG (Math.random cannot be seeded). */
export function rng(seed: number): () => number {
  let a = seed >>> 0;
  return () => {
    a = (a + 0x6d2b79f5) >>> 0;
    let t = a;
    t = Math.imul(t ^ (t >>> 15), t | 1);
    t ^= t + Math.imul(t ^ (t >>> 7), t | 61);
    return ((t ^ (t >>> 14)) >>> 0) / 4294967296;
  };
}

/**
 * A held-out target off the thesis's grid, root space (the volume part of
 * onerig.data.reaching's "offgrid" targets): front +-90 degrees, a radius between and on both of
 * the rig's radii, any height of its cylinder. rand: uniform in [0, 1) (rng).
 */
export function offgridPoint(reach: RigEntry['reach'], rand: () => number, out: number[] | Float64Array): void {
  const phi = (rand() - 0.5) * Math.PI; // from +Z (forward) toward +X (left)
  const lo = Math.min(reach.radii[0], reach.radii[1]), hi = Math.max(reach.radii[0], reach.radii[1]);
  const r = lo + rand() * (hi - lo);
  out[0] = reach.centre[0] + r * Math.sin(phi);
  out[1] = reach.height[0] + rand() * (reach.height[1] - reach.height[0]);
  out[2] = reach.centre[2] + r * Math.cos(phi);
}

/**
 * A hand target p (root space, m) as the model is given it, onerig.data.reaching.clamp_to_reach:
 * moved into the volume autoplay and offgridPoint draw from, the front half (+Z) of the
 * cylinder about reach.centre of radius max(radii) between the two heights. A point inside
 * comes back unchanged (to 1 nm, so a point computed on the rim or the plane stays put); one
 * behind the frontal plane is turned about the axis to the nearer side (+X when straight behind), one beyond the radius pulled in along its
 * horizontal direction, one above or below brought to the top or bottom. A model given targets
 * far beyond any it trained on, or behind it, wanders off and may not bring its hands home
 * (docs/hardening.md, "Soak"); the target drawn and measured stays the one set (Rollout keeps
 * both). out may be p.
 */
export function clampToReach(reach: RigEntry['reach'], p: ArrayLike<number>, out: number[] | Float64Array): void {
  const c = reach.centre;
  let rMax = 0;
  for (let k = 0; k < reach.radii.length; k++) rMax = Math.max(rMax, reach.radii[k]);
  let x = p[0], z = p[2];
  const y = Math.min(Math.max(p[1], reach.height[0]), reach.height[1]);
  let dx = x - c[0], dz = z - c[2];
  const d = Math.hypot(dx, dz);
  if (dz < -1e-9 || d > rMax + 1e-9) { // (inside, to 1 nm: x and z are returned as they came)
    if (dz < -1e-9) { // behind: the same distance from the axis, to the side
      dx = dx >= 0 ? d : -d;
      dz = 0;
    }
    const s = d > rMax ? rMax / d : 1;
    x = c[0] + dx * s;
    z = c[2] + dz * s;
  }
  out[0] = x; out[1] = y; out[2] = z;
}

/** The spawn point `index` (level * points_per_level + k) at `radius` (m), root space. */
export function spawnPoint(reach: RigEntry['reach'], index: number, radius: number, out: number[] | Float64Array): void {
  const level = Math.floor(index / reach.points_per_level), k = index % reach.points_per_level;
  const phi = (2 * Math.PI * k) / reach.points_per_level; // from +Z (forward) toward +X (left)
  const [y0, y1] = reach.height;
  out[0] = reach.centre[0] + radius * Math.sin(phi);
  out[1] = reach.levels > 1 ? y0 + ((y1 - y0) * level) / (reach.levels - 1) : (y0 + y1) / 2;
  out[2] = reach.centre[2] + radius * Math.cos(phi);
}

export type Spawn = (hand: 0 | 1, p: ArrayLike<number> | null) => void;

export class Autoplay {
  private readonly random: () => number;
  private next = 0;
  private readonly a = new Float64Array(3);
  private readonly b = new Float64Array(3);
  private readonly frontal: number[];

  constructor(private readonly reach: RigEntry['reach'], private readonly fps: number, seed = 1) {
    this.random = rng(seed);
    const n = reach.points_per_level;
    this.frontal = [];
    for (let k = 0; k < n; k++) if (Math.cos((2 * Math.PI * k) / n) >= -1e-9) this.frontal.push(k);
  }

  /** Call once per frame; spawns new targets when due (allocates nothing). */
  tick(frame: number, spawn: Spawn): void {
    if (frame < this.next) return;
    const t = this.reach.reach_time;
    this.next = frame + Math.round(this.fps * (t[0] + t[1] + 0.6 + 0.8 * this.random()));
    if (this.random() < 0.15) {
      spawn(0, null);
      spawn(1, null);
      return;
    }
    this.pick(this.a);
    this.pick(this.b);
    const aLeft = this.a[0] >= this.b[0]; // the point further to the character's left (+X) is the left hand's
    spawn(0, aLeft ? this.a : this.b);
    spawn(1, aLeft ? this.b : this.a);
  }

  /** A random frontal spawn point into out. */
  private pick(out: Float64Array): void {
    const level = Math.floor(this.random() * this.reach.levels);
    const k = this.frontal[Math.floor(this.random() * this.frontal.length)];
    const radius = this.reach.radii[Math.floor(this.random() * this.reach.radii.length)];
    spawnPoint(this.reach, level * this.reach.points_per_level + k, radius, out);
  }
}
