/**
 * The render layer in Node (no WebGL, no DOM): click picking, mannequin placement, target
 * gizmo state and stage helpers. Expected values are derived by hand (geometry written out in
 * the comments) or from the rig JSON directly, not from the code under test.
 */
import { readFileSync } from 'node:fs';
import { fileURLToPath } from 'node:url';
import { type InstancedMesh, Matrix4, Mesh, Vector3 } from 'three';
import { describe, expect, it } from 'vitest';
import { parseRig, type Rig } from '../web/rig';
import { Mannequin } from '../web/render/mannequin';
import { nearestCharacter, pickTarget, type Reach } from '../web/render/picking';
import { CrowdMannequins } from '../web/render/crowd';
import { gridPlacements, placements, softwareRenderer } from '../web/render/scene';
import { TargetGizmos, TRAIL_LENGTH } from '../web/render/targets';

const RIG_DIR = fileURLToPath(new URL('../training/onerig/rigs/', import.meta.url));
type Json = any; // eslint-disable-line @typescript-eslint/no-explicit-any
const raw = (name: string): Json => JSON.parse(readFileSync(`${RIG_DIR}${name}.json`, 'utf8'));
const loadRig = (name: string): Rig => parseRig(raw(name), `${name}.json`);

const v = (x: number, y: number, z: number) => new Vector3(x, y, z);

function expectClose(actual: ArrayLike<number>, expected: ArrayLike<number>, digits = 6): void {
  expect(actual.length).toBe(expected.length);
  for (let i = 0; i < expected.length; i++) expect(actual[i]).toBeCloseTo(expected[i], digits);
}

// ---- picking ---------------------------------------------------------------------------

describe('pickTarget', () => {
  // cylinder: axis through (x 0, z 0.1), radius max(0.6, 0.7) = 0.7, y clamped to [0.3, 2]
  const reach: Reach = { centre: [0, 1.4, 0.1], radii: [0.6, 0.7], height: [0.3, 2.0] };
  const home = { position: v(0, 0, 0), yaw: 0 };
  // a ray along -Z at x = 0.2 meets x^2 + (z - 0.1)^2 = 0.49 at z = 0.1 +- sqrt(0.45)
  const FRONT_Z = 0.1 + Math.sqrt(0.45);

  it('hits the front of the cylinder for a ray straight at the character', () => {
    const p = pickTarget(v(0.2, 1.2, 5), v(0, 0, -1), home, reach, 'auto')!;
    expect(p.onCylinder).toBe(true);
    expectClose(p.point, [0.2, 1.2, FRONT_Z]);
  });

  it('auto picks the hand on the side of the point (+X is the left)', () => {
    expect(pickTarget(v(0.2, 1.2, 5), v(0, 0, -1), home, reach, 'auto')!.hand).toBe('left');
    expect(pickTarget(v(-0.3, 1.2, 5), v(0, 0, -1), home, reach, 'auto')!.hand).toBe('right');
    // x exactly at the centre goes left (x >= centre.x)
    expect(pickTarget(v(0, 1.2, 5), v(0, 0, -1), home, reach, 'auto')!.hand).toBe('left');
    // an off-centre reach centre moves the dividing line
    const shifted = { ...reach, centre: [0.5, 1.4, 0.1] };
    expect(pickTarget(v(0.2, 1.2, 5), v(0, 0, -1), home, shifted, 'auto')!.hand).toBe('right');
  });

  it('keeps an explicit hand', () => {
    expect(pickTarget(v(0.2, 1.2, 5), v(0, 0, -1), home, reach, 'right')!.hand).toBe('right');
  });

  it('clamps y to the height range', () => {
    // from (0, 3, 5) along (0, -0.1, -1): front wall at z = 0.8, t = 4.2, y = 3 - 0.42 = 2.58
    const hi = pickTarget(v(0, 3, 5), v(0, -0.1, -1), home, reach)!;
    expectClose(hi.point, [0, 2.0, 0.8]);
    // from (0, -1, 5) level: y = -1 -> 0.3
    const lo = pickTarget(v(0, -1, 5), v(0, 0, -1), home, reach)!;
    expectClose(lo.point, [0, 0.3, 0.8]);
  });

  it('gives the rotated result for a yawed placement', () => {
    // yaw pi/2 maps root (x, z) to world (z, -x): the character at (2, 0, 1) faces world +X
    // and its left is world -Z. World origin (7, 1.2, 0.8) is root (0.2, 1.2, 5); world
    // direction -X is root -Z: the same ray as the front test, so the same root-space answer.
    const placed = { position: v(2, 0, 1), yaw: Math.PI / 2 };
    const p = pickTarget(v(7, 1.2, 0.8), v(-1, 0, 0), placed, reach, 'auto')!;
    expect(p.hand).toBe('left');
    expectClose(p.point, [0.2, 1.2, FRONT_Z]);
    // and a yaw of pi: root = -(world - position) in x and z
    const back = { position: v(0, 0, 0), yaw: Math.PI };
    const q = pickTarget(v(-0.2, 1.2, -5), v(0, 0, 1), back, reach, 'auto')!;
    expectClose(q.point, [0.2, 1.2, FRONT_Z]);
  });

  it('takes the front wall for a ray from behind the character', () => {
    // from (0.1, 1, -5) along +Z: walls at z = 0.1 -+ sqrt(0.48); the back one comes first
    const p = pickTarget(v(0.1, 1, -5), v(0, 0, 1), home, reach)!;
    expectClose(p.point, [0.1, 1, 0.1 + Math.sqrt(0.48)]);
  });

  it('uses the exit point for a ray starting inside the cylinder', () => {
    const p = pickTarget(v(0, 1.4, 0.1), v(0, 0, 2), home, reach)!; // direction need not be unit
    expectClose(p.point, [0, 1.4, 0.8]);
  });

  it('falls back to the vertical plane through the centre when the cylinder is missed', () => {
    // x = 2 > 0.7 misses; the plane facing a -Z ray through the centre is z = 0.1
    const p = pickTarget(v(2, 1.0, 5), v(0, 0, -1), home, reach)!;
    expect(p.onCylinder).toBe(false);
    expect(p.hand).toBe('left');
    expectClose(p.point, [2, 1.0, 0.1]);
    // an oblique miss: from (4, 1, 2) along (-1, 0, -1) the line x - z = 2 passes
    // 2.1 / sqrt2 = 1.48 m from the axis; the plane facing it is x + z = 0.1, met at
    // (4 - s) + (2 - s) = 0.1, s = 2.95: (1.05, 1, -0.95)
    const q = pickTarget(v(4, 1, 2), v(-1, 0, -1), home, reach)!;
    expect(q.onCylinder).toBe(false);
    expectClose(q.point, [1.05, 1, -0.95]);
  });

  it('returns null when nothing is ahead of the ray', () => {
    expect(pickTarget(v(2, 1, 5), v(0, 0, 1), home, reach)).toBeNull(); // plane behind
    expect(pickTarget(v(0, 5, 0), v(0, -1, 0), home, reach)).toBeNull(); // vertical
  });
});

describe('nearestCharacter', () => {
  const row = [-1.6, 0, 1.6].map((x) => ({ position: v(x, 0, 0) }));

  it('picks the root nearest the ray in the XZ plane', () => {
    expect(nearestCharacter(v(1.5, 1.5, 6), v(0, -0.1, -1), row)).toBe(2);
    expect(nearestCharacter(v(-0.5, 1.5, 6), v(0, -0.1, -1), row)).toBe(1);
    // oblique: from (6, 1, 6) towards (-1.6, 0, 0); passes through that root exactly
    expect(nearestCharacter(v(6, 1, 6), v(-7.6, -1, -6), row)).toBe(0);
  });

  it('measures only ahead of the ray origin, and honours maxDistance', () => {
    // from (0.05, 1, 1) looking +Z, root 1 at the origin is behind: it counts from the ray
    // origin, hypot(0.05, 1) = 1.001 m, so a root 0.85 m off the ray ahead wins (on the
    // whole line root 1 would be 0.05 m away)
    const more = [...row, { position: v(0.9, 0, 3) }];
    expect(nearestCharacter(v(0.05, 1, 1), v(0, 0, 1), more)).toBe(3);
    // distances 1.97, 1.001, 1.80 -> root 1; none within 0.9 m
    expect(nearestCharacter(v(0.05, 1, 1), v(0, 0, 1), row)).toBe(1);
    expect(nearestCharacter(v(0.05, 1, 1), v(0, 0, 1), row, 0.9)).toBe(-1);
    expect(nearestCharacter(v(0, 1, 5), v(0, 0, -1), [])).toBe(-1);
  });
});

// ---- mannequin -------------------------------------------------------------------------

/** Rest positions straight from the JSON: each joint's offsets summed up to the root. */
function restFromJson(name: string): Float32Array {
  const joints = raw(name).joints as { parent: number; offset: number[] }[];
  const out = new Float32Array(joints.length * 3);
  joints.forEach((_, j) => {
    for (let k = j; k >= 0; k = joints[k].parent) {
      for (let c = 0; c < 3; c++) out[3 * j + c] += joints[k].offset[c];
    }
  });
  return out;
}

function identityRot(J: number): Float32Array {
  const rot = new Float32Array(J * 9);
  for (let j = 0; j < J; j++) rot[9 * j] = rot[9 * j + 4] = rot[9 * j + 8] = 1;
  return rot;
}

/** World point of a mesh-local point (the mannequin group sits at the origin). */
function meshPoint(mesh: Mesh, x: number, y: number, z: number): number[] {
  mesh.updateMatrixWorld(true);
  return v(x, y, z).applyMatrix4(mesh.matrixWorld).toArray();
}

const jointPos = (pos: ArrayLike<number>, j: number) => [pos[3 * j], pos[3 * j + 1], pos[3 * j + 2]];

/** rotation by angle a about +X (row-major 3x3) */
const rotXRows = (a: number) => [1, 0, 0, 0, Math.cos(a), -Math.sin(a), 0, Math.sin(a), Math.cos(a)];

describe('Mannequin', () => {
  const rig = loadRig('R1');
  const J = rig.numJoints;
  const rest = restFromJson('R1');
  const headJ = raw('R1').joints.findIndex((j: Json) => j.name === 'mixamorig:Head');

  it('puts the head mesh on the head joint at rest (R1), with no renderer', () => {
    const m = new Mannequin(rig);
    m.update(rest, identityRot(J));
    // Hips + Spine + Spine1 + Spine2 + Neck + Head offsets, from R1.json
    const y = 0.99931 + 0.099931 + 0.119917 + 0.12991 + 0.149897 + 0.099931;
    const z = -0.004997 - 0.004997 + 0 + 0 + 0.009993 + 0.019986;
    expectClose(m.head.position.toArray(), [0, y, z], 5);
    expectClose(m.head.position.toArray(), jointPos(rest, headJ), 6);
    expect(m.head.quaternion.angleTo(m.head.quaternion.clone().identity())).toBeCloseTo(0, 9);
    // the head's bulk is above the head joint (the joint is the skull base)
    m.head.geometry.computeBoundingBox();
    expect(m.head.geometry.boundingBox!.getCenter(v(0, 0, 0)).y).toBeGreaterThan(0.05);
    m.dispose();
  });

  it('spans every bone from its parent joint to its child joint at rest', () => {
    const m = new Mannequin(rig);
    m.update(rest, identityRot(J));
    expect(m.segments.length).toBeGreaterThan(10);
    for (const s of m.segments) {
      expectClose(meshPoint(s.mesh, 0, 0, 0), jointPos(rest, s.from), 5);
      expectClose(meshPoint(s.mesh, 0, s.length, 0), jointPos(rest, s.to), 5);
    }
    const names = (k: string) => m.segments.filter((s) => s.kind === k)
      .map((s) => `${rig.jointNames[s.from]}>${rig.jointNames[s.to]}`);
    expect(names('upperArm')).toEqual(['mixamorig:LeftArm>mixamorig:LeftForeArm', 'mixamorig:RightArm>mixamorig:RightForeArm']);
    expect(names('shin')).toEqual(['mixamorig:LeftLeg>mixamorig:LeftFoot', 'mixamorig:RightLeg>mixamorig:RightFoot']);
    // fingers and toe end sites are not drawn as bones
    expect(m.segments.some((s) => /Hand(Index|Thumb|Middle)|Toe_End/.test(rig.jointNames[s.to]))).toBe(false);
    // a bone is thicker at the thigh than at the forearm
    const width = (k: string) => {
      const s = m.segments.find((x) => x.kind === k)!;
      s.mesh.geometry.computeBoundingBox();
      return s.mesh.geometry.boundingBox!.max.x;
    };
    expect(width('thigh')).toBeGreaterThan(1.5 * width('forearm'));
    m.dispose();
  });

  it('moves limbs when the positions move', () => {
    const m = new Mannequin(rig);
    m.update(rest, identityRot(J));
    const arm = rig.role('left_upper_arm'), fore = rig.role('left_forearm'), hand = rig.role('left_hand');
    const seg = m.segments.find((s) => s.from === arm && s.to === fore)!;
    const before = meshPoint(seg.mesh, 0, seg.length, 0);

    // raise the left arm straight forward: every joint below the shoulder turns -90 degrees
    // about +X around the shoulder, so (y, z) - shoulder -> (z, -y) relative: down -> forward
    const pos = Float32Array.from(rest);
    const [sx, sy, sz] = jointPos(rest, arm);
    for (let j = 0; j < J; j++) {
      if (j === arm || !rig.isAncestor(arm, j)) continue;
      const dy = rest[3 * j + 1] - sy, dz = rest[3 * j + 2] - sz;
      pos[3 * j + 1] = sy + dz;
      pos[3 * j + 2] = sz - dy;
    }
    const rot = identityRot(J);
    for (let j = 0; j < J; j++) if (rig.isAncestor(arm, j)) rot.set(rotXRows(-Math.PI / 2), 9 * j);
    m.update(pos, rot);

    const after = meshPoint(seg.mesh, 0, seg.length, 0);
    expectClose(after, jointPos(pos, fore), 5);
    expect(Math.hypot(after[0] - before[0], after[1] - before[1], after[2] - before[2])).toBeGreaterThan(0.2);
    // the elbow was 0.274 m below the shoulder (R1 LeftForeArm offset y); now it is in front
    expect(after[2] - sz).toBeCloseTo(0.273692, 5);
    expect(after[0] - sx).toBeCloseTo(0.058175, 5);
    // the hand mesh sits on the moved hand joint and turns with it
    const h = m.hands[0];
    expectClose(h.position.toArray(), jointPos(pos, hand), 6);
    const basis = new Matrix4().makeRotationFromQuaternion(h.quaternion).elements; // column-major
    expectClose([basis[4], basis[5], basis[6]], [0, 0, -1], 6); // local y -> -Z after -90 about X
    // twist comes from the bone's parent joint: the clavicle (shoulder -> arm) keeps the
    // unrotated shoulder's forward axis as its local z, not the turned arm's (which is +Y)
    const clav = m.segments.find((x) => x.kind === 'clavicle' && x.to === arm)!;
    const ce = new Matrix4().makeRotationFromQuaternion(clav.mesh.quaternion).elements;
    // R1 LeftArm offset d = (0.12991, -0.009993, -0.009993); z' = normalize(Z - (Z.d) d)
    const d = v(0.12991, -0.009993, -0.009993).normalize();
    const zExpected = v(0, 0, 1).addScaledVector(d, -d.z).normalize();
    expectClose([ce[8], ce[9], ce[10]], zExpected.toArray(), 5);
    expect(zExpected.z).toBeGreaterThan(0.99);
    // unaffected bones stay put
    const shin = m.segments.find((s) => s.kind === 'shin')!;
    expectClose(meshPoint(shin.mesh, 0, shin.length, 0), jointPos(rest, shin.to), 5);
    m.dispose();
  });

  it('stretches a bone to the given length and takes twist from the parent joint', () => {
    const m = new Mannequin(rig);
    const pos = Float32Array.from(rest);
    const fore = rig.role('left_forearm'), hand = rig.role('left_hand');
    // push the hand 0.1 m further along the forearm direction (0.05402, -0.254143, 0)
    const [dx, dy] = [0.05402, -0.254143];
    const L = Math.hypot(dx, dy);
    for (let j = 0; j < J; j++) {
      if (!rig.isAncestor(hand, j)) continue;
      pos[3 * j] += (0.1 * dx) / L;
      pos[3 * j + 1] += (0.1 * dy) / L;
    }
    m.update(pos, identityRot(J));
    const seg = m.segments.find((s) => s.from === fore && s.to === hand)!;
    expect(seg.mesh.scale.y).toBeCloseTo((L + 0.1) / L, 5);
    expectClose(meshPoint(seg.mesh, 0, seg.length, 0), jointPos(pos, hand), 5);

    // turn the whole character 90 degrees about Y (x, z) -> (z, -x): a torso piece's local X
    // (its width) follows the hips' local X to -Z
    const c = 0, s = 1;
    const yawed = new Float32Array(J * 3), rot = new Float32Array(J * 9);
    for (let j = 0; j < J; j++) {
      yawed[3 * j] = c * rest[3 * j] + s * rest[3 * j + 2];
      yawed[3 * j + 1] = rest[3 * j + 1];
      yawed[3 * j + 2] = -s * rest[3 * j] + c * rest[3 * j + 2];
      rot.set([c, 0, s, 0, 1, 0, -s, 0, c], 9 * j);
    }
    m.update(yawed, rot);
    const torso = m.segments.find((x) => x.kind === 'torso' && x.from === rig.role('hips'))!;
    const e = new Matrix4().makeRotationFromQuaternion(torso.mesh.quaternion).elements;
    expectClose([e[0], e[1], e[2]], [0, 0, -1], 5);
    m.dispose();
  });

  it('builds every bundled rig, casting shadows, sharing mirrored geometry', () => {
    for (const name of ['R1', 'R2', 'R3', 'R4', 'R5']) {
      const r = loadRig(name);
      const m = new Mannequin(r, { color: '#abcdef' });
      const meshes: Mesh[] = [];
      m.group.traverse((o) => { if (o instanceof Mesh) meshes.push(o); });
      expect(meshes.length).toBe(m.segments.length + m.rigid.length);
      expect(meshes.every((x) => x.castShadow)).toBe(true);
      const thighs = m.segments.filter((x) => x.kind === 'thigh');
      expect(thighs.length).toBe(2);
      expect(thighs[0].mesh.geometry).toBe(thighs[1].mesh.geometry);
      // the feet rest on the ground: lowest foot vertex at y ~ 0 in the rest pose
      const foot = m.feet[0];
      foot.geometry.computeBoundingBox();
      expect(foot.position.y + foot.geometry.boundingBox!.min.y).toBeCloseTo(0, 2);
      m.dispose();
      expect(m.group.children.length).toBe(0);
    }
  });
});

// ---- target gizmos and stage helpers ---------------------------------------------------

describe('TargetGizmos', () => {
  it('places targets and flags contact within the contact radius it was given', () => {
    const g = new TargetGizmos({ contactRadius: 0.07 });
    g.setTarget(1, [-0.3, 1.1, 0.5]);
    expectClose(g.getTarget(1, v(0, 0, 0)).toArray(), [-0.3, 1.1, 0.5]);
    expect(g.updateContact(1, [-0.3, 1.1, 0.5 + 0.069])).toBe(true);
    expect(g.isContact(1)).toBe(true);
    expect(g.updateContact(1, [-0.3, 1.1 + 0.071, 0.5])).toBe(false);
    expect(g.isContact(0)).toBe(false);
    g.dispose();
    const none = new TargetGizmos();
    expect(() => none.updateContact(0, [0, 0, 0])).toThrow(/contactRadius/);
    none.dispose();
  });

  it('keeps the last 180 trail points in order', () => {
    const g = new TargetGizmos();
    expect(TRAIL_LENGTH).toBe(180);
    for (let i = 0; i < 5; i++) g.pushTrail(0, [i, 0, 0]);
    expect(g.trailPoints(0).map((p) => p[0])).toEqual([0, 1, 2, 3, 4]);
    for (let i = 5; i < 400; i++) g.pushTrail(0, [i, 2 * i, -i]);
    const pts = g.trailPoints(0);
    expect(pts.length).toBe(180);
    expect(pts[0]).toEqual([220, 440, -220]);
    expect(pts[179]).toEqual([399, 798, -399]);
    expect(pts.every((p, i) => p[0] === 220 + i)).toBe(true);
    expect(g.trailPoints(1)).toEqual([]);
    g.clearTrail(0);
    expect(g.trailPoints(0)).toEqual([]);
    g.dispose();
  });
});

describe('placements', () => {
  it('centres n characters on x = 0', () => {
    expectClose(placements(5, 1.6), [-3.2, -1.6, 0, 1.6, 3.2]);
    expectClose(placements(2, 1.6), [-0.8, 0.8]);
    expect(placements(1)).toEqual([0]);
    expect(placements(0)).toEqual([]);
  });
});

describe('gridPlacements', () => {
  it('puts n characters on a centred grid of ceil(sqrt(n)) columns, spacing apart', () => {
    // 5 -> 3 columns, 2 rows: x in {-1.6, 0, 1.6}, z in {-0.8, 0.8}
    const g = gridPlacements(5, 1.6);
    expectClose(g.flat(), [-1.6, -0.8, 0, -0.8, 1.6, -0.8, -1.6, 0.8, 0, 0.8]);
    expect(gridPlacements(1)).toEqual([[0, 0]]);
    const big = gridPlacements(256, 1);
    expect(big.length).toBe(256);
    expect(new Set(big.map((p) => p.join())).size).toBe(256); // no two on one spot
    expect(Math.max(...big.map((p) => Math.abs(p[0])))).toBeCloseTo(7.5, 9); // 16 columns
  });
});

describe('CrowdMannequins', () => {
  const rig = loadRig('R1');
  const J = rig.numJoints;
  const rest = restFromJson('R1');
  const head = raw('R1').joints.findIndex((j: Json) => j.name === 'mixamorig:Head');
  const at = (inst: InstancedMesh, k: number) => v(0, 0, 0).applyMatrix4(inst.getMatrixAt(k, new Matrix4())).toArray();

  it('places each character\'s pieces by its root matrix, one draw call per piece whatever the count', () => {
    const crowd = new CrowdMannequins(rig, 3);
    const pieces = new Mannequin(rig).group.children.length;
    expect(crowd.drawCalls).toBe(pieces + 1); // + the target balls
    const meshes = crowd.group.children as InstancedMesh[];
    expect(meshes.every((m) => m.count === (m.name.endsWith(':targets') ? 6 : 3))).toBe(true);
    const root = new Matrix4().makeTranslation(2, 0, -1.6);
    crowd.setPose(1, rest, identityRot(J), root);
    crowd.setTarget(1, 0, [9, 0.3, 1.2, 0.4], 1, root, false);
    crowd.commit();
    // the head piece's origin is the head joint (rest position from the JSON), moved by the root
    const headMesh = meshes.find((m) => m.name === 'crowd:R1:head')!;
    expectClose(at(headMesh, 1), [2 + rest[3 * head], rest[3 * head + 1], -1.6 + rest[3 * head + 2]], 5);
    const targets = meshes.find((m) => m.name.endsWith(':targets'))!;
    expectClose(at(targets, 2), [2.3, 1.2, -1.2], 6); // character 1's left target
    // hidden: its pieces shrink to nothing
    crowd.hide(1);
    expect(headMesh.getMatrixAt(1, new Matrix4()).determinant()).toBe(0);
    crowd.dispose();
  });
});

// ---- drawing quality -------------------------------------------------------------------
describe('softwareRenderer', () => {
  it('names the software rasterisers by their renderer strings, and no GPU', () => {
    const software = [
      'ANGLE (Google, Vulkan 1.3.0 (SwiftShader Device (Subzero) (0x0000C0DE)), SwiftShader driver)', // this Chromium, headless
      'Google SwiftShader',
      'llvmpipe (LLVM 15.0.6, 256 bits)', // Mesa's CPU rasteriser (Linux without a GPU driver)
      'ANGLE (Microsoft, Microsoft Basic Render Driver Direct3D11 vs_5_0 ps_5_0, D3D11)', // WARP
      'softpipe',
    ];
    const gpus = [
      'ANGLE (NVIDIA, NVIDIA GeForce RTX 3080 Direct3D11 vs_5_0 ps_5_0, D3D11)',
      'ANGLE (Intel, Mesa Intel(R) UHD Graphics 620 (KBL GT2), OpenGL 4.6)',
      'Apple M1',
      'ANGLE (AMD, AMD Radeon Pro 5500M OpenGL Engine, OpenGL 4.1)',
      'Adreno (TM) 640',
      'Mali-G78', // no "warp" inside a word either
    ];
    expect(software.filter((n) => !softwareRenderer(n))).toEqual([]);
    expect(gpus.filter((n) => softwareRenderer(n))).toEqual([]);
  });
});
