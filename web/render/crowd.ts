/**
 * A crowd of mannequins of one rig, drawn instanced: per piece of the rig's Mannequin (each
 * limb capsule, the head, hands, feet, pelvis, shoulder balls) one InstancedMesh with a slot per
 * character, and one InstancedMesh of target balls (two per character, tinted by hand and lit
 * on contact). So the draw calls are the pieces of one mannequin plus one, whatever the count.
 *
 * The pieces are placed by the same code that places a single mannequin (Mannequin.update, on
 * a template that is never drawn), then composed with the character's placement matrix: the
 * crowd draws exactly the pose a single mannequin would. No allocation per frame: scratch
 * matrices, setMatrixAt / setColorAt into the instance buffers.
 *
 * Pose arrays are as Mannequin's (root space: pos [J*3], rot [J*9] row-major).
 */
import {
  Color, type ColorRepresentation, Group, InstancedMesh, Matrix4, type Mesh, MeshStandardMaterial, SphereGeometry,
} from 'three';
import type { Rig } from '../rig';
import { Mannequin } from './mannequin';
import { HAND_COLORS } from './targets';

const _m = new Matrix4();
const _t = new Matrix4();
const _c = new Color();

/** Target balls: radius (m), and how much brighter a touched one is. */
const TARGET_RADIUS = 0.03;
const CONTACT_GLOW = 1.8;

export class CrowdMannequins {
  /** everything drawn for the crowd (world space: put it under the scene) */
  readonly group = new Group();
  readonly count: number;
  private readonly template: Mannequin;
  private readonly pieces: Mesh[];
  private readonly instances: InstancedMesh[];
  private readonly targets: InstancedMesh;
  private readonly targetGeo = new SphereGeometry(TARGET_RADIUS, 12, 8);
  private readonly targetMat = new MeshStandardMaterial({ roughness: 0.4, emissive: '#000000' });
  private readonly handColors = HAND_COLORS.map((c) => new Color(c));
  private readonly contact: Uint8Array; // [count*2] the hand's target is lit

  constructor(readonly rig: Rig, count: number, options: { color?: ColorRepresentation } = {}) {
    this.count = count;
    this.group.name = `crowd:${rig.name}`;
    this.template = new Mannequin(rig, options);
    this.pieces = this.template.group.children as Mesh[];
    this.instances = this.pieces.map((p) => {
      const inst = new InstancedMesh(p.geometry, p.material, count);
      inst.name = `crowd:${rig.name}:${p.name}`;
      inst.frustumCulled = false; // the instances move every frame; the bounding sphere would go stale
      inst.castShadow = false; // one shadow pass of hundreds of characters is the software renderer's limit
      inst.receiveShadow = false;
      this.group.add(inst);
      return inst;
    });
    this.targets = new InstancedMesh(this.targetGeo, this.targetMat, 2 * count);
    this.targets.name = `crowd:${rig.name}:targets`;
    this.targets.frustumCulled = false;
    this.group.add(this.targets);
    this.contact = new Uint8Array(2 * count);
    for (let k = 0; k < 2 * count; k++) this.targets.setColorAt(k, this.handColors[k & 1]);
  }

  /** Character k's pose (root space) placed by its root matrix (root space -> world). */
  setPose(k: number, pos: ArrayLike<number>, rot: ArrayLike<number>, root: Matrix4): void {
    this.template.update(pos, rot);
    for (let i = 0; i < this.pieces.length; i++) {
      const p = this.pieces[i];
      p.updateMatrix();
      this.instances[i].setMatrixAt(k, _m.multiplyMatrices(root, p.matrix));
    }
  }

  /** Hand h's target of character k at p[o..o+3] (root space), lit when touched. */
  setTarget(k: number, h: 0 | 1, p: ArrayLike<number>, o: number, root: Matrix4, touched: boolean): void {
    _t.makeTranslation(p[o], p[o + 1], p[o + 2]);
    this.targets.setMatrixAt(2 * k + h, _m.multiplyMatrices(root, _t));
    const n = 2 * k + h, on = touched ? 1 : 0;
    if (this.contact[n] !== on) {
      this.contact[n] = on;
      this.targets.setColorAt(n, on ? _c.copy(this.handColors[h]).multiplyScalar(CONTACT_GLOW) : this.handColors[h]);
      this.targets.instanceColor!.needsUpdate = true;
    }
  }

  /** Character k no longer drawn (its model failed to load): its instances shrink to nothing. */
  hide(k: number): void {
    _m.makeScale(0, 0, 0);
    for (let i = 0; i < this.instances.length; i++) this.instances[i].setMatrixAt(k, _m);
    this.targets.setMatrixAt(2 * k, _m);
    this.targets.setMatrixAt(2 * k + 1, _m);
    this.commit();
  }

  /** After the setPose / setTarget calls of a frame: upload the instance matrices. */
  commit(): void {
    for (let i = 0; i < this.instances.length; i++) this.instances[i].instanceMatrix.needsUpdate = true;
    this.targets.instanceMatrix.needsUpdate = true;
  }

  /** Draw calls this crowd costs (its pieces and the targets), whatever the count. */
  get drawCalls(): number {
    return this.instances.length + 1;
  }

  dispose(): void {
    for (const inst of this.instances) inst.dispose();
    this.targets.dispose();
    this.targetGeo.dispose();
    this.targetMat.dispose();
    this.template.dispose();
    this.group.removeFromParent();
    this.group.clear();
  }
}
