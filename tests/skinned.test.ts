/**
 * The bundled robot's own mesh posed by a pose (web/render/skinned.ts), in Node: the file's
 * bones go where the rig's joints are drawn, bones the rig dropped follow their parents, and at
 * rest the skinned vertices sit where the file's bind pose puts them. The rig file and the .glb
 * are the committed ones (training/onerig/rigs/): the glTF node mapping comes from the importer.
 */
import { readFileSync } from 'node:fs';
import { Matrix4, type Object3D, type SkinnedMesh, Vector3 } from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { beforeAll, describe, expect, it } from 'vitest';
import { axisAngleToMatrix, forwardKinematics } from '../web/core/kinematics';
import { fileSource, parseRigText, type Rig } from '../web/rig';
import type { LoadedSkin } from '../web/render/skinned';
import { SkinnedCharacter } from '../web/render/skinned';

const DIR = new URL('../training/onerig/rigs/', import.meta.url);

async function loadRobot(): Promise<{ rig: Rig; skin: LoadedSkin }> {
  const rig = parseRigText(readFileSync(new URL('robot.json', DIR), 'utf8'), 'robot.json');
  const b = readFileSync(new URL('robot-expressive.glb', DIR));
  const gltf = await new GLTFLoader().parseAsync(b.buffer.slice(b.byteOffset, b.byteOffset + b.byteLength) as ArrayBuffer, '');
  const nodes = new Map<number, Object3D>();
  gltf.scene.traverse((o) => {
    const n = gltf.parser.associations.get(o)?.nodes;
    if (n !== undefined && !nodes.has(n)) nodes.set(n, o);
  });
  return { rig, skin: { gltf, nodes } };
}

/** A pose of the rig: random local rotations (up to ~70 degrees) through forward kinematics, root moved. */
function randomPose(rig: Rig, seed: number): { pos: Float64Array; rot: Float64Array } {
  let s = seed;
  const rnd = () => ((s = (s * 16807) % 2147483647) / 2147483647);
  const j = rig.numJoints, local = new Float64Array(9 * j);
  for (let i = 0; i < j; i++) {
    const x = rnd() - 0.5, y = rnd() - 0.5, z = rnd() - 0.5, n = Math.hypot(x, y, z);
    axisAngleToMatrix(x / n, y / n, z / n, 1.2 * rnd(), local, 9 * i);
  }
  const root = Float64Array.of(0.1, rig.restPositions()[1] - 0.05, -0.2);
  const pos = new Float64Array(3 * j), rot = new Float64Array(9 * j);
  forwardKinematics(rig.parents, rig.offsets, local, root, 0, pos, rot);
  return { pos, rot };
}

/** An object's world position relative to the character's group. */
function inGroup(o: Object3D, c: SkinnedCharacter): Vector3 {
  c.group.updateMatrixWorld(true);
  return new Vector3().setFromMatrixPosition(o.matrixWorld);
}

describe('SkinnedCharacter (the robot)', () => {
  let rig: Rig, skin: LoadedSkin;
  beforeAll(async () => ({ rig, skin } = await loadRobot()));

  it('maps every joint the file holds to its node, scaled into the rig (1.74 m, not the file\'s 4 m)', () => {
    const src = fileSource(rig)!;
    expect(src.unit).toBeCloseTo(0.42, 6);
    const c = new SkinnedCharacter(rig, skin);
    const held = c.objects.filter((o) => o !== null).length;
    expect(held).toBe(src.nodes.filter((n) => n !== null).length);
    expect(held).toBeGreaterThan(40);
    // the file's own names (three.js drops the dots: "Palm2.L" -> "Palm2L")
    expect(c.objects[rig.role('left_hand')]!.name).toBe('Palm2L');
    expect(c.objects[rig.role('right_forearm')]!.name).toBe('LowerArmR');
  });

  it('at rest puts each file bone on its joint\'s rest position', () => {
    const c = new SkinnedCharacter(rig, skin);
    const rest = rig.restPositions();
    let worst = 0;
    c.objects.forEach((o, j) => {
      if (!o) return;
      const p = inGroup(o, c);
      worst = Math.max(worst, Math.hypot(p.x - rest[3 * j], p.y - rest[3 * j + 1], p.z - rest[3 * j + 2]));
    });
    expect(worst, 'largest bone-to-joint distance at rest (m)').toBeLessThan(1e-5);
  });

  it('puts each file bone where the pose draws its joint, turned by the joint\'s rotation', () => {
    const c = new SkinnedCharacter(rig, skin);
    const rest = new SkinnedCharacter(rig, skin); // its bind frames, for the rotation check
    for (const seed of [1, 7, 2021]) {
      const { pos, rot } = randomPose(rig, seed);
      c.update(pos, rot);
      c.group.updateMatrixWorld(true);
      rest.group.updateMatrixWorld(true);
      let worst = 0, worstRot = 0;
      const g = new Matrix4(), want = new Matrix4(), got = new Matrix4(), d = new Vector3(), e = new Vector3();
      c.objects.forEach((o, j) => {
        if (!o) return;
        const p = inGroup(o, c);
        worst = Math.max(worst, Math.hypot(p.x - pos[3 * j], p.y - pos[3 * j + 1], p.z - pos[3 * j + 2]));
        // the bone's axes turned from its rest ones by the joint's drawn rotation G_j
        const k = 9 * j;
        g.set(rot[k], rot[k + 1], rot[k + 2], 0, rot[k + 3], rot[k + 4], rot[k + 5], 0, rot[k + 6], rot[k + 7], rot[k + 8], 0, 0, 0, 0, 1);
        want.extractRotation(rest.objects[j]!.matrixWorld).premultiply(g);
        got.extractRotation(o.matrixWorld);
        for (let a = 0; a < 3; a++) {
          d.setFromMatrixColumn(want, a);
          e.setFromMatrixColumn(got, a);
          worstRot = Math.max(worstRot, d.distanceTo(e));
        }
      });
      expect(worst, `seed ${seed}: largest bone-to-joint distance (m)`).toBeLessThan(1e-5);
      expect(worstRot, `seed ${seed}: largest bone axis error`).toBeLessThan(1e-5);
    }
  });

  it('keeps the local transform of the bones the rig dropped (they follow their parents)', () => {
    const c = new SkinnedCharacter(rig, skin);
    const held = new Set(c.objects.filter((o) => o !== null));
    const dropped: { o: Object3D; m: Matrix4 }[] = [];
    c.scene.traverse((o) => {
      if ((o as { isBone?: boolean }).isBone && !held.has(o)) dropped.push({ o, m: o.matrix.clone() });
    });
    expect(dropped.map((d) => d.o.name).sort()).toEqual(['Bone', 'FootL', 'FootR', 'PoleTargetL', 'PoleTargetR']);
    const { pos, rot } = randomPose(rig, 5);
    c.update(pos, rot);
    c.group.updateMatrixWorld(true);
    for (const { o, m } of dropped) expect(o.matrix.equals(m), o.name).toBe(true);
  });

  it('at rest draws the skinned vertices where the file\'s bind pose has them (no deformation)', () => {
    const c = new SkinnedCharacter(rig, skin);
    c.group.updateMatrixWorld(true);
    const src = fileSource(rig)!;
    expect(src.axes).toEqual([1, 0, 0, 0, 1, 0, 0, 0, 1]);
    let meshes = 0, worst = 0;
    c.scene.traverse((o) => {
      const mesh = o as SkinnedMesh;
      if (!mesh.isSkinnedMesh) return;
      meshes++;
      const position = mesh.geometry.attributes.position, v = new Vector3(), bind = new Vector3();
      // the importer's mesh-to-file matrix C = W_top IBM_top, W_top the file's node pose of the
      // skin's first root bone (the loaded scene, which the character cloned and left as it was)
      const topBone = mesh.skeleton.bones.find((b) => !mesh.skeleton.bones.includes(b.parent as never))!;
      const top = mesh.skeleton.bones.indexOf(topBone);
      const gltfTop = skin.gltf.scene.getObjectByName(topBone.name)!;
      skin.gltf.scene.updateMatrixWorld(true);
      const C = new Matrix4().multiplyMatrices(gltfTop.matrixWorld, mesh.skeleton.boneInverses[top]);
      for (let i = 0; i < position.count; i += 37) {
        v.fromBufferAttribute(position, i);
        bind.copy(v).applyMatrix4(C).multiplyScalar(src.unit).add(new Vector3(0, src.lift, 0)); // T C v (axes: identity)
        mesh.applyBoneTransform(i, v).applyMatrix4(mesh.matrixWorld); // skinned, as drawn
        worst = Math.max(worst, v.distanceTo(bind));
      }
    });
    expect(meshes).toBeGreaterThanOrEqual(2); // the 2 skinned mesh nodes (a primitive each, as three.js loads them)
    expect(worst, 'largest vertex offset from the bind pose at rest (m)').toBeLessThan(1e-4);
  });

  it('refuses a rig with no glTF mapping, naming it', () => {
    const bare = parseRigText(readFileSync(new URL('R1.json', DIR), 'utf8'), 'R1.json');
    expect(() => new SkinnedCharacter(bare, skin)).toThrow('R1: the rig file has no glTF node mapping (source.nodes)');
  });
});
