/**
 * A solid mannequin for any rig: tapered limbs between joints, an ellipsoid head, mitten hands
 * and wedge feet, built once from the rig and placed every frame from a pose.
 *
 * A pose is two flat arrays in root space (metres, Y up, the character faces +Z, left is +X):
 *   pos [J*3]  joint positions (m)
 *   rot [J*9]  joint rotations, row-major 3x3; columns are the joint's local x, y, z axes
 *
 * Pieces:
 *   segments  one mesh per drawn bone, spanning joint `from` -> joint `to`. Its geometry lies
 *             along local +Y from 0 to the rest length; update() points +Y at the segment,
 *             stretches Y to the current length and takes the twist (local X/Z) from the
 *             `from` joint's rotation, so it follows whatever positions it is given.
 *             Joints with no role (twist/roll joints) are spanned over, not drawn.
 *   rigid     head, hands, feet, pelvis, shoulder balls: geometry baked in the joint's rest frame (= root
 *             axes, rest rotations being identity) with the joint at the origin, so update()
 *             only copies the joint's position and rotation.
 * Fingers, toes' end sites, jaws and head end sites are covered by the hand, foot and head.
 *
 * No allocation in update(): module-level scratch objects, math on the flat arrays.
 * Sizes are fractions of rig.height (H), so every rig gets the same proportions.
 */
import {
  type BufferGeometry, Color, type ColorRepresentation, Group, LatheGeometry, Matrix4, Mesh,
  MeshStandardMaterial, SphereGeometry, Vector2, Vector3,
} from 'three';
import { RoundedBoxGeometry } from 'three/addons/geometries/RoundedBoxGeometry.js';
import type { Rig } from '../rig';

export interface MannequinOptions {
  /** body colour; hands, feet and pelvis use a slightly deeper shade of it */
  color?: ColorRepresentation;
}

/** A drawn bone: mesh spans joint `from` -> joint `to`; `length` is the rest length (m). */
export interface Segment {
  readonly mesh: Mesh;
  readonly from: number;
  readonly to: number;
  readonly length: number;
  readonly kind: SegmentKind;
}

export type SegmentKind = 'torso' | 'neck' | 'clavicle' | 'upperArm' | 'forearm' | 'thigh' | 'shin';

/** A piece rigid in one joint's frame (geometry origin = the joint). */
export interface RigidPiece {
  readonly mesh: Mesh;
  readonly joint: number;
}

export const DEFAULT_COLOR = '#c9ced6';

/** Limb radii at the [from, to] ends, as fractions of rig height. */
const LIMB_RADII: Record<Exclude<SegmentKind, 'torso'>, readonly [number, number]> = {
  neck: [0.029, 0.026],
  clavicle: [0.024, 0.026],
  upperArm: [0.027, 0.021],
  forearm: [0.02, 0.0145],
  thigh: [0.044, 0.029],
  shin: [0.028, 0.019],
};

/**
 * Torso half-width (fraction of H) along the spine chain, by arc-length fraction from the
 * hips (0) to the neck base (1): hips, waist, ribcage, base of the neck.
 */
const TORSO_WIDTH: readonly (readonly [number, number])[] = [
  [0, 0.074], [0.3, 0.066], [0.72, 0.082], [1, 0.036],
];
/** Torso depth / width at the same fractions (the torso is an elliptic section). */
const TORSO_DEPTH: readonly (readonly [number, number])[] = [
  [0, 0.7], [0.3, 0.72], [0.72, 0.66], [1, 0.95],
];

/** Radius of the shoulder balls (fraction of H): a touch over the upper arm's, for a round deltoid. */
const DELTOID = 0.031;

const LATHE_SEGMENTS = 20;
const CAP_STEPS = 6;

// ---- per-frame scratch (module level: update() allocates nothing) ----------------------
const _a = new Vector3();
const _b = new Vector3();
const _x = new Vector3();
const _y = new Vector3();
const _z = new Vector3();
const _m = new Matrix4();

export class Mannequin {
  /** everything drawn for the character; put it under the character's placement group */
  readonly group = new Group();
  readonly segments: readonly Segment[];
  readonly head: Mesh;
  /** [left, right] */
  readonly hands: readonly [Mesh, Mesh];
  /** [left, right] */
  readonly feet: readonly [Mesh, Mesh];
  readonly pelvis: Mesh;
  /** [left, right] deltoid balls on the upper-arm joints */
  readonly shoulders: readonly [Mesh, Mesh];
  readonly rigid: readonly RigidPiece[];
  readonly materials: readonly [MeshStandardMaterial, MeshStandardMaterial];

  // flat copies of the segment table for the update loop
  private readonly segFrom: Int32Array;
  private readonly segTo: Int32Array;
  private readonly segInvLen: Float32Array;
  private readonly geometries = new Map<string, BufferGeometry>();

  constructor(readonly rig: Rig, options: MannequinOptions = {}) {
    this.group.name = `mannequin:${rig.name}`;
    const H = rig.height;
    const body = new MeshStandardMaterial({
      color: options.color ?? DEFAULT_COLOR, roughness: 0.62, metalness: 0.0,
    });
    const accent = body.clone();
    accent.color = new Color(options.color ?? DEFAULT_COLOR).multiplyScalar(0.8);
    accent.roughness = 0.5;
    this.materials = [body, accent];
    const rest = rig.restPositions();

    // ---- bones ----------------------------------------------------------------------
    const segs: Segment[] = [];
    const roleOf = jointRoles(rig);
    const torsoFrac = torsoFractions(rig, rest);
    for (let j = 0; j < rig.numJoints; j++) {
      const role = roleOf.get(j);
      if (role === undefined || rig.parents[j] < 0) continue;
      let a = rig.parents[j];
      while (a >= 0 && !roleOf.has(a)) a = rig.parents[a]; // span roll/twist joints
      if (a < 0) continue;
      const kind = segmentKind(role, roleOf.get(a)!);
      if (kind === null) continue;
      const length = dist3(rest, a, j);
      if (length < 1e-4) continue;
      let r0: number, r1: number, d0 = 1, d1 = 1;
      if (kind === 'torso') {
        const f0 = torsoFrac.get(a) ?? 0, f1 = torsoFrac.get(j) ?? 1;
        r0 = H * piecewise(TORSO_WIDTH, f0);
        r1 = H * piecewise(TORSO_WIDTH, f1);
        d0 = piecewise(TORSO_DEPTH, f0);
        d1 = piecewise(TORSO_DEPTH, f1);
      } else {
        [r0, r1] = LIMB_RADII[kind].map((r) => r * H) as [number, number];
      }
      const key = `limb:${r(length)}:${r(r0)}:${r(r1)}:${r(d0)}:${r(d1)}`;
      const geo = this.shared(key, () => taperedCapsule(length, r0, r1, d0, d1));
      const mesh = this.mesh(geo, body, `${kind}:${rig.jointNames[a]}>${rig.jointNames[j]}`);
      segs.push({ mesh, from: a, to: j, length, kind });
    }
    this.segments = segs;
    this.segFrom = Int32Array.from(segs, (s) => s.from);
    this.segTo = Int32Array.from(segs, (s) => s.to);
    this.segInvLen = Float32Array.from(segs, (s) => 1 / s.length);

    // ---- rigid pieces ---------------------------------------------------------------
    const rigid: RigidPiece[] = [];
    const add = (joint: number, geo: BufferGeometry, mat: MeshStandardMaterial, name: string) => {
      const mesh = this.mesh(geo, mat, name);
      rigid.push({ mesh, joint });
      return mesh;
    };
    const headJ = rig.role('head');
    this.head = add(headJ, this.shared(`head:${r(H)}`, () => headGeometry(H)), body, 'head');
    const hips = rig.role('hips');
    this.pelvis = add(hips, this.shared(`pelvis:${r(H)}`, () => pelvisGeometry(rig, H)), accent, 'pelvis');
    const hand = (side: 'left' | 'right') => {
      const j = rig.role(`${side}_hand`);
      const { key, make } = handGeometry(rig, j, H);
      return add(j, this.shared(key, make), accent, `${side}_hand`);
    };
    const foot = (side: 'left' | 'right') => {
      const j = rig.role(`${side}_foot`);
      const { key, make } = footGeometry(rig, rest, j, side, H);
      return add(j, this.shared(key, make), accent, `${side}_foot`);
    };
    const deltoid = this.shared(`ball:${r(DELTOID * H)}`, () => new SphereGeometry(DELTOID * H, 24, 16));
    this.shoulders = [
      add(rig.role('left_upper_arm'), deltoid, body, 'left_shoulder'),
      add(rig.role('right_upper_arm'), deltoid, body, 'right_shoulder'),
    ];
    this.hands = [hand('left'), hand('right')];
    this.feet = [foot('left'), foot('right')];
    this.rigid = rigid;

    // rest pose until the first update()
    const pos = Float32Array.from(rest);
    const rot = new Float32Array(rig.numJoints * 9);
    for (let j = 0; j < rig.numJoints; j++) rot[9 * j] = rot[9 * j + 4] = rot[9 * j + 8] = 1;
    this.update(pos, rot);
  }

  /** Place every piece from a pose: pos [J*3], rot [J*9] row-major, both in root space. */
  update(pos: ArrayLike<number>, rot: ArrayLike<number>): void {
    const segs = this.segments;
    for (let i = 0; i < segs.length; i++) {
      const a = this.segFrom[i], b = this.segTo[i];
      _a.fromArray(pos, 3 * a);
      _b.fromArray(pos, 3 * b);
      _y.subVectors(_b, _a);
      const len = _y.length();
      const mesh = segs[i].mesh;
      mesh.position.copy(_a);
      if (len < 1e-6) { // degenerate: keep the last orientation, shrink to nothing
        mesh.scale.y = 0;
        continue;
      }
      _y.multiplyScalar(1 / len);
      // twist reference: the `from` joint's local z (forward), or its local y when the bone
      // runs along z (within ~18 degrees), projected off the bone axis
      const k = 9 * a;
      _z.set(rot[k + 2], rot[k + 5], rot[k + 8]);
      let d = _z.dot(_y);
      if (d > 0.95 || d < -0.95) {
        _z.set(rot[k + 1], rot[k + 4], rot[k + 7]);
        d = _z.dot(_y);
      }
      _z.addScaledVector(_y, -d).normalize();
      _x.crossVectors(_y, _z); // right-handed: x = y cross z
      _m.makeBasis(_x, _y, _z);
      mesh.quaternion.setFromRotationMatrix(_m);
      mesh.scale.y = len * this.segInvLen[i];
    }
    const rigid = this.rigid;
    for (let i = 0; i < rigid.length; i++) {
      const { mesh, joint: j } = rigid[i];
      const k = 9 * j;
      mesh.position.fromArray(pos, 3 * j);
      _m.set( // Matrix4.set takes row-major elements, like rot
        rot[k], rot[k + 1], rot[k + 2], 0,
        rot[k + 3], rot[k + 4], rot[k + 5], 0,
        rot[k + 6], rot[k + 7], rot[k + 8], 0,
        0, 0, 0, 1,
      );
      mesh.quaternion.setFromRotationMatrix(_m);
    }
  }

  set visible(v: boolean) {
    this.group.visible = v;
  }

  get visible(): boolean {
    return this.group.visible;
  }

  /** Free geometries and materials and detach from the scene. */
  dispose(): void {
    for (const g of this.geometries.values()) g.dispose();
    this.geometries.clear();
    for (const m of this.materials) m.dispose();
    this.group.removeFromParent();
    this.group.clear();
  }

  private shared(key: string, make: () => BufferGeometry): BufferGeometry {
    let g = this.geometries.get(key);
    if (!g) {
      g = make();
      this.geometries.set(key, g);
    }
    return g;
  }

  private mesh(geo: BufferGeometry, mat: MeshStandardMaterial, name: string): Mesh {
    const mesh = new Mesh(geo, mat);
    mesh.name = name;
    mesh.castShadow = true;
    mesh.receiveShadow = true;
    this.group.add(mesh);
    return mesh;
  }
}

// ---- rig analysis ----------------------------------------------------------------------

/** joint index -> role ("hips", "left_forearm", "spine", ...) for every role joint */
function jointRoles(rig: Rig): Map<number, string> {
  const out = new Map<number, string>();
  for (const j of rig.spine) out.set(j, 'spine');
  for (const [role, name] of Object.entries(rig.roles)) {
    if (typeof name === 'string') out.set(rig.index(name), role);
  }
  return out;
}

/** Which piece draws the bone ending at a joint of role `to` from the nearest role joint above. */
function segmentKind(to: string, from: string): SegmentKind | null {
  const side = to.replace(/^(left|right)_/, '');
  switch (side) {
    case 'spine': case 'chest': return 'torso';
    case 'neck': return 'torso'; // chest -> neck base: the top of the ribcage
    case 'head': return from === 'neck' || from === 'chest' || from === 'spine' ? 'neck' : null;
    case 'shoulder': case 'upper_arm': return 'clavicle';
    case 'forearm': return 'upperArm';
    case 'hand': return 'forearm';
    case 'shin': return 'thigh';
    case 'foot': return 'shin';
    default: return null; // thigh (pelvis covers hips -> thigh), toe (the foot covers it)
  }
}

/** Arc-length fraction along hips -> spine... -> chest -> neck (or head) of each torso joint. */
function torsoFractions(rig: Rig, rest: Float64Array): Map<number, number> {
  const top = rig.hasRole('neck') ? rig.role('neck') : rig.role('head');
  const chain: number[] = [];
  for (let j = top; j >= 0; j = rig.parents[j]) {
    chain.unshift(j);
    if (j === rig.role('hips')) break;
  }
  const acc = [0];
  for (let i = 1; i < chain.length; i++) acc.push(acc[i - 1] + dist3(rest, chain[i - 1], chain[i]));
  const total = acc[acc.length - 1] || 1;
  return new Map(chain.map((j, i) => [j, acc[i] / total]));
}

function piecewise(table: readonly (readonly [number, number])[], f: number): number {
  if (f <= table[0][0]) return table[0][1];
  for (let i = 1; i < table.length; i++) {
    const [x1, y1] = table[i];
    if (f <= x1) {
      const [x0, y0] = table[i - 1];
      return y0 + ((f - x0) / (x1 - x0)) * (y1 - y0);
    }
  }
  return table[table.length - 1][1];
}

function dist3(p: ArrayLike<number>, a: number, b: number): number {
  const x = p[3 * b] - p[3 * a], y = p[3 * b + 1] - p[3 * a + 1], z = p[3 * b + 2] - p[3 * a + 2];
  return Math.sqrt(x * x + y * y + z * z);
}

/** key-friendly rounding of a length */
function r(v: number): string {
  return v.toFixed(4);
}

function offsetOf(rig: Rig, j: number, out: Vector3): Vector3 {
  return out.set(rig.offsets[3 * j], rig.offsets[3 * j + 1], rig.offsets[3 * j + 2]);
}

// ---- geometry --------------------------------------------------------------------------

/**
 * A cone-sphere along +Y: spheres of radius r0 at y = 0 and r1 at y = length joined by their
 * common tangent cone, so consecutive pieces meet in a smooth joint ball. Lathe profile:
 * circle 0 from its south pole up to the tangent latitude phi, then circle 1 from phi to its
 * north pole, where sin(phi) = (r0 - r1) / length.
 * d0, d1: depth (z) / width (x) of the section at the two ends, blended along y and baked in,
 * so torso pieces meeting at a joint have the same section there (no ridge).
 */
export function taperedCapsule(length: number, r0: number, r1: number, d0 = 1, d1 = 1): BufferGeometry {
  const s = Math.max(-0.9, Math.min(0.9, (r0 - r1) / length));
  const phi = Math.asin(s);
  const pts: Vector2[] = [];
  for (let i = 0; i <= CAP_STEPS; i++) {
    const t = -Math.PI / 2 + ((phi + Math.PI / 2) * i) / CAP_STEPS;
    pts.push(new Vector2(Math.max(r0 * Math.cos(t), 1e-5), r0 * Math.sin(t)));
  }
  for (let i = 0; i <= CAP_STEPS; i++) {
    const t = phi + ((Math.PI / 2 - phi) * i) / CAP_STEPS;
    pts.push(new Vector2(Math.max(r1 * Math.cos(t), 1e-5), length + r1 * Math.sin(t)));
  }
  const g = new LatheGeometry(pts, LATHE_SEGMENTS);
  if (d0 !== 1 || d1 !== 1) {
    const p = g.attributes.position, n = g.attributes.normal;
    for (let i = 0; i < p.count; i++) {
      const f = Math.min(1, Math.max(0, p.getY(i) / length));
      const d = d0 + f * (d1 - d0);
      p.setZ(i, p.getZ(i) * d);
      // normals take the inverse scale (ignoring d's slow change along y)
      const nx = n.getX(i), ny = n.getY(i), nz = n.getZ(i) / d;
      const k = 1 / Math.hypot(nx, ny, nz);
      n.setXYZ(i, nx * k, ny * k, nz * k);
    }
    g.computeBoundingSphere();
  }
  return g;
}

/** Head: an ellipsoid above and a little in front of the head joint (the skull base). */
function headGeometry(H: number): BufferGeometry {
  const g = new SphereGeometry(1, 28, 20);
  g.scale(0.049 * H, 0.062 * H, 0.056 * H);
  g.translate(0, 0.05 * H, 0.012 * H);
  return g;
}

/** Pelvis: a flattened ellipsoid in the hips frame spanning both hip joints. */
function pelvisGeometry(rig: Rig, H: number): BufferGeometry {
  const o = offsetOf(rig, rig.role('left_thigh'), new Vector3());
  const p = offsetOf(rig, rig.role('right_thigh'), new Vector3());
  const halfWidth = 0.5 * Math.abs(o.x - p.x) + 0.032 * H;
  const g = new SphereGeometry(1, 28, 16);
  g.scale(halfWidth, 0.058 * H, 0.052 * H);
  g.translate(0, 0.5 * (o.y + p.y) * 0.55 + 0.008 * H, 0.5 * (o.z + p.z) - 0.004 * H);
  return g;
}

/**
 * Mitten hand in the hand's rest frame: a rounded box from the wrist towards the fingers
 * (the mean of the hand's child offsets, or the forearm's direction if it has none), its
 * broad side facing away from the thumb side (the thumb child, else forward).
 */
function handGeometry(rig: Rig, j: number, H: number): { key: string; make: () => BufferGeometry } {
  const along = new Vector3(), thumb = new Vector3(), tmp = new Vector3();
  let n = 0;
  for (let c = j + 1; c < rig.numJoints; c++) {
    if (rig.parents[c] !== j) continue;
    along.add(offsetOf(rig, c, tmp));
    n++;
    if (/thumb/i.test(rig.jointNames[c])) thumb.copy(tmp);
  }
  if (n === 0 || along.lengthSq() < 1e-10) offsetOf(rig, j, along);
  along.normalize();
  if (thumb.lengthSq() < 1e-10) thumb.set(0, 0, 1);
  thumb.addScaledVector(along, -thumb.dot(along));
  if (thumb.lengthSq() < 1e-10) thumb.set(0, 0, 1).addScaledVector(along, -along.z);
  thumb.normalize();
  const palm = new Vector3().crossVectors(along, thumb); // palm normal
  const len = 0.1 * H, width = 0.05 * H, thick = 0.025 * H;
  const key = `hand:${r(H)}:${r(along.x)}:${r(along.y)}:${r(along.z)}:${r(thumb.x)}:${r(thumb.z)}`;
  const make = () => {
    const g = new RoundedBoxGeometry(thick, len, width, 3, 0.011 * H);
    g.translate(0, 0.5 * len - 0.012 * H, 0.004 * H);
    // local (x, y, z) = (palm normal, along the fingers, towards the thumb)
    g.applyMatrix4(new Matrix4().makeBasis(palm, along, thumb));
    return g;
  };
  return { key, make };
}

/**
 * Wedge foot in the foot's rest frame: sole on the rest ground (y = -rest height of the
 * ankle), from a heel behind the ankle to the toe tip (the toe joint's end site, or a bit
 * past the toe joint), high at the ankle and low at the toes.
 */
function footGeometry(
  rig: Rig, rest: Float64Array, j: number, side: 'left' | 'right', H: number,
): { key: string; make: () => BufferGeometry } {
  const ground = rest[3 * j + 1] > 0.01 ? -rest[3 * j + 1] : -0.045 * H;
  const tip = new Vector3(0, ground, 0.14 * H), tmp = new Vector3();
  if (rig.hasRole(`${side}_toe`)) {
    const t = rig.role(`${side}_toe`);
    offsetOf(rig, t, tip);
    let end = -1;
    for (let c = t + 1; c < rig.numJoints; c++) if (rig.parents[c] === t) { end = c; break; }
    if (end >= 0) tip.add(offsetOf(rig, end, tmp));
    else tip.z += 0.035 * H;
  }
  const heel = -0.03 * H, toe = tip.z, width = 0.05 * H;
  const hHeel = Math.max(0.04 * H, -ground + 0.012 * H), hToe = 0.022 * H;
  const xs = 0.25 * tip.x; // feet point straight ahead; a slight splay follows the toe offset
  const key = `foot:${r(H)}:${r(ground)}:${r(toe)}:${r(xs)}`;
  const make = () => {
    const len = toe - heel;
    const g = new RoundedBoxGeometry(width, hHeel, len, 3, 0.011 * H);
    // taper: lower the top towards the toe, then put the sole on the ground
    const p = g.attributes.position;
    for (let i = 0; i < p.count; i++) {
      const y = p.getY(i), z = p.getZ(i);
      const f = (z + 0.5 * len) / len; // 0 heel .. 1 toe
      if (y > 0) p.setY(i, y - f * f * (hHeel - hToe));
      p.setX(i, p.getX(i) + f * xs);
    }
    g.translate(0, ground + 0.5 * hHeel, heel + 0.5 * len);
    g.computeBoundingSphere();
    g.computeBoundingBox();
    return g;
  };
  return { key, make };
}
