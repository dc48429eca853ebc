/**
 * Click-to-target: which character a click ray belongs to, and where in that character's root
 * space the reach target goes. Pure math on three's math classes: no DOM, no scene, so it runs
 * in Node tests.
 *
 * Frames: world = placement.position + Ry(yaw) * root, with Ry the rotation about +Y by yaw
 * (three's Matrix4.makeRotationY): Ry(yaw) maps root (x, z) to world
 * (x cos + z sin, -x sin + z cos). Root space: metres, Y up, the character faces +Z, its left
 * is +X.
 */
import type { Vector3 } from 'three';

export type HandName = 'left' | 'right';

/** Where a character is: its root group's position and yaw about Y (radians). */
export interface Placement {
  readonly position: Vector3;
  readonly yaw: number;
}

/** The reach volume in root space: a vertical cylinder around `centre`, clipped in height. */
export interface Reach {
  /** [x, y, z] root space; the cylinder's axis is vertical through (x, z) */
  readonly centre: readonly [number, number, number] | readonly number[];
  /** the cylinder's radius is the largest of these (m) */
  readonly radii: readonly number[];
  /** [ymin, ymax]: picked points are clamped to this height range (m) */
  readonly height: readonly [number, number] | readonly number[];
}

export interface Pick {
  readonly hand: HandName;
  /** root space [x, y, z] */
  readonly point: [number, number, number];
  /** true when the point came from the cylinder, false from the fallback plane */
  readonly onCylinder: boolean;
}

/**
 * Map a click ray (world space; the direction need not be unit length) to a reach target.
 *
 * 1. The ray goes into the character's root space (undo the placement's translation, then its
 *    yaw).
 * 2. It is intersected with the vertical cylinder of radius max(reach.radii) around the axis
 *    through (centre.x, centre.z). Of the hits ahead of the ray origin (t > 0), the first one in
 *    front of the character (z > centre.z) wins, else the first hit at all: a click from behind
 *    still puts the target in front, where the far wall of the cylinder is.
 * 3. If the ray misses the cylinder, it is intersected with the vertical plane through the
 *    centre whose normal is the ray's horizontal direction (the plane faces the camera). That
 *    point lies outside the cylinder and is not pulled in.
 * 4. y is clamped to reach.height.
 * 5. 'auto' picks the hand on the point's side: x >= centre.x is the character's left.
 *
 * Returns null when nothing is hit ahead of the ray: a purely vertical ray that misses the
 * cylinder, or a plane behind the origin.
 */
export function pickTarget(
  rayOrigin: Vector3, rayDir: Vector3, placement: Placement, reach: Reach,
  hand: HandName | 'auto' = 'auto',
): Pick | null {
  const c = Math.cos(placement.yaw), s = Math.sin(placement.yaw);
  // root = Ry(-yaw) (world - position): (x, z) -> (x cos - z sin, x sin + z cos)
  const wx = rayOrigin.x - placement.position.x;
  const wy = rayOrigin.y - placement.position.y;
  const wz = rayOrigin.z - placement.position.z;
  const ox = wx * c - wz * s, oy = wy, oz = wx * s + wz * c;
  const dx = rayDir.x * c - rayDir.z * s, dy = rayDir.y, dz = rayDir.x * s + rayDir.z * c;

  const cx = reach.centre[0], cz = reach.centre[2];
  const radius = Math.max(...reach.radii);
  const a = dx * dx + dz * dz;
  const px = ox - cx, pz = oz - cz; // origin relative to the axis, horizontally

  let t = NaN, onCylinder = false;
  if (a > 1e-12) {
    // |p + t d|^2 = R^2 in XZ:  a t^2 + 2 b t + k = 0
    const b = px * dx + pz * dz, k = px * px + pz * pz - radius * radius;
    const disc = b * b - a * k;
    if (disc >= 0) {
      const root = Math.sqrt(disc);
      const t1 = (-b - root) / a, t2 = (-b + root) / a; // t1 <= t2
      const front1 = t1 > 0 && oz + t1 * dz > cz;
      const front2 = t2 > 0 && oz + t2 * dz > cz;
      if (front1) t = t1;
      else if (front2) t = t2;
      else if (t1 > 0) t = t1;
      else if (t2 > 0) t = t2;
      onCylinder = !Number.isNaN(t);
    }
    if (!onCylinder) {
      // plane through the centre, normal n = horizontal ray direction: n . (o + t d - c) = 0
      t = -(px * dx + pz * dz) / a;
      if (!(t > 0)) return null;
    }
  } else {
    return null; // a vertical ray runs along the cylinder or misses it, and no plane faces it
  }

  const x = ox + t * dx, z = oz + t * dz;
  const [ymin, ymax] = reach.height;
  const y = Math.min(ymax, Math.max(ymin, oy + t * dy));
  const side: HandName = hand === 'auto' ? (x >= cx ? 'left' : 'right') : hand;
  return { hand: side, point: [x, y, z], onCylinder };
}

/**
 * Which character a click belongs to: the index of the placement whose root position is
 * nearest the ray in the XZ plane (distance from the root to the ray's horizontal projection,
 * counting only the part ahead of the origin). -1 if there are none, or none within
 * maxDistance (m). A vertical ray measures from its origin.
 */
export function nearestCharacter(
  rayOrigin: Vector3, rayDir: Vector3,
  placements: readonly { readonly position: Vector3 }[], maxDistance = Infinity,
): number {
  const dx = rayDir.x, dz = rayDir.z, a = dx * dx + dz * dz;
  let best = -1, bestD2 = maxDistance * maxDistance;
  for (let i = 0; i < placements.length; i++) {
    const p = placements[i].position;
    let qx = p.x - rayOrigin.x, qz = p.z - rayOrigin.z;
    if (a > 1e-12) {
      const t = Math.max(0, (qx * dx + qz * dz) / a);
      qx -= t * dx;
      qz -= t * dz;
    }
    const d2 = qx * qx + qz * qz;
    if (d2 < bestD2 || (best < 0 && d2 <= bestD2)) {
      best = i;
      bestD2 = d2;
    }
  }
  return best;
}
