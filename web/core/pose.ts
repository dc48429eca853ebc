/**
 * The model's pose -> what the renderer draws: per-bone local rotations, then forward
 * kinematics with the rig's own offsets, so bones keep their lengths whatever the network
 * predicts for positions; then each limb bent by two-bone IK so its hand or foot is where the
 * pose's positions put it (the model's positions and rotations disagree by centimetres, and
 * plain FK would draw a hand the model never placed), an arm whose hand is beyond its reach
 * first swinging its clavicle toward it (clavicleSwing, at most CLAVICLE_CAP). Root position:
 * the predicted position of joint 0. The mirror of DrawnPose / kinematics.Limbs in Python.
 *
 * This is the one place the drawn pose is computed: the renderer draws it, the page's API
 * reports it (handPositions, pose), and contacts are tested on its hands (DrawnHands).
 */
import type { Rig } from '../rig';
import {
  CLAVICLE_CAP, clavicleSwing, forwardKinematics, LIMB_POLES, LIMB_ROLES, localFromGlobal, matMul, sixdToMatrix,
  twoBoneIk,
} from './kinematics';
import type { Layout } from './manifest';

export class PoseToBones {
  readonly joints: number;
  private readonly parents: Int32Array;
  private readonly offsets: Float64Array;
  /** [J*9] root-space rotations drawn: decoded from the pose's 6D block, the limbs then bent */
  readonly global: Float64Array;
  /** [J*9] local rotations (R_parent^T R), what a skinned rig would take */
  readonly local: Float64Array;
  /** per limb (LIMB_ROLES' order): its root, middle and end joints */
  private readonly abc: Int32Array;
  /** per limb: the joints of its upper segment (turned by q1) and of its lower one (q2 q1) */
  private readonly upper: Int32Array[];
  private readonly lower: Int32Array[];
  /** per limb: its clavicle joint (an arm's left_shoulder / right_shoulder role), or -1 */
  private readonly clavicle: Int32Array;
  /** per limb: the joints of the clavicle's segment (turned by q0), under the clavicle and above the upper arm */
  private readonly clavicleSegment: Int32Array[];
  private readonly poles: Float64Array;
  private readonly fkPos: Float64Array;
  private readonly fkRot: Float64Array;
  /** [4 limbs * 27]: q0, q1 q0 and q2 q1 q0 of each limb */
  private readonly q: Float64Array;
  /** the limb's root, middle and end joints turned with the clavicle by q0 [9] */
  private readonly swung = new Float64Array(9);
  private readonly tmp = new Float64Array(9);
  /** the joints computed (ascending: parents first) when only some are asked for; null: all */
  private readonly sub: Int32Array | null;
  /** the limbs bent (indices into LIMB_ROLES' order) */
  private readonly limbs: Int32Array;

  /**
   * pose: where pos and rot sit in a pose row (the model's Layout). reach: bend the limbs so
   * the hands and feet are the pose's own (two-bone IK, Limbs in Python); false draws plain
   * forward kinematics of the decoded rotations. only: compute just these joints (and their
   * ancestors, the limbs among them): the same numbers for them, the rest of run()'s outputs
   * left as they were (DrawnHands asks for the hands: about a third of the work on R1).
   */
  constructor(rig: Rig, private readonly pose: Layout['pose'], readonly reach = true, only?: readonly number[]) {
    const j = rig.numJoints;
    this.joints = j;
    this.parents = rig.parents;
    this.offsets = rig.offsets;
    this.global = new Float64Array(9 * j);
    this.local = new Float64Array(9 * j);
    this.abc = Int32Array.from(LIMB_ROLES.flatMap((limb) => limb.map((r) => rig.role(r))));
    const under = (a: number, b: number) => rig.isAncestor(a, b);
    const all = [...Array(j).keys()];
    this.upper = LIMB_ROLES.map((_, k) => Int32Array.from(all.filter(
      (i) => under(this.abc[3 * k], i) && !under(this.abc[3 * k + 1], i))));
    this.lower = LIMB_ROLES.map((_, k) => Int32Array.from(all.filter(
      (i) => under(this.abc[3 * k + 1], i) && !under(this.abc[3 * k + 2], i))));
    this.clavicle = Int32Array.from(LIMB_ROLES.map((limb) => {
      const role = limb[0].replace('upper_arm', 'shoulder');
      return role !== limb[0] && rig.hasRole(role) ? rig.role(role) : -1;
    }));
    this.clavicleSegment = LIMB_ROLES.map((_, k) => Int32Array.from(this.clavicle[k] < 0 ? [] : all.filter(
      (i) => under(this.clavicle[k], i) && !under(this.abc[3 * k], i))));
    this.poles = Float64Array.from(LIMB_ROLES.flatMap((limb) => LIMB_POLES[limb[2].endsWith('hand') ? 'hand' : 'foot']));
    this.fkPos = new Float64Array(3 * j);
    this.fkRot = new Float64Array(9 * j);
    this.q = new Float64Array(27 * LIMB_ROLES.length);
    let limbs = LIMB_ROLES.map((_, k) => k);
    this.sub = null;
    if (only) {
      const keep = new Set<number>();
      for (const o of only) for (let i = o; i >= 0 && !keep.has(i); i = rig.parents[i]) keep.add(i);
      this.sub = Int32Array.from([...keep].sort((a, b) => a - b));
      limbs = limbs.filter((k) => keep.has(this.abc[3 * k + 2])); // a limb whose end is not needed moves nothing needed
      for (const k of limbs) {
        this.upper[k] = this.upper[k].filter((i) => keep.has(i));
        this.lower[k] = this.lower[k].filter((i) => keep.has(i));
        this.clavicleSegment[k] = this.clavicleSegment[k].filter((i) => keep.has(i));
      }
    }
    this.limbs = Int32Array.from(limbs);
  }

  /** A pose row at po -> joint positions outPos [J*3] and rotations outRot [J*9], root space. */
  run(pose: ArrayLike<number>, po: number, outPos: Float32Array | Float64Array, outRot: Float32Array | Float64Array): void {
    if (this.sub) {
      this.runSome(this.sub, pose, po, outPos, outRot);
      return;
    }
    const rot = po + this.pose.rot.start, pos = po + this.pose.pos.start;
    for (let i = 0; i < this.joints; i++) sixdToMatrix(pose, rot + 6 * i, this.global, 9 * i);
    localFromGlobal(this.parents, this.global, this.local);
    if (this.reach) {
      forwardKinematics(this.parents, this.offsets, this.local, pose, pos, this.fkPos, this.fkRot);
      this.bendLimbs(pose, pos);
      localFromGlobal(this.parents, this.global, this.local);
    }
    forwardKinematics(this.parents, this.offsets, this.local, pose, pos, outPos, outRot);
  }

  /** run() for the joints of sub only (ascending, closed under parents): the same steps, joint by joint. */
  private runSome(sub: Int32Array, pose: ArrayLike<number>, po: number, outPos: Float32Array | Float64Array, outRot: Float32Array | Float64Array): void {
    const rot = po + this.pose.rot.start, pos = po + this.pose.pos.start;
    for (let n = 0; n < sub.length; n++) sixdToMatrix(pose, rot + 6 * sub[n], this.global, 9 * sub[n]);
    this.localOf(sub);
    if (this.reach) {
      this.fkOf(sub, pose, pos, this.fkPos, this.fkRot);
      this.bendLimbs(pose, pos);
      this.localOf(sub);
    }
    this.fkOf(sub, pose, pos, outPos, outRot);
  }

  /** Bend each limb of this.limbs so its end meets the pose row's own position of it (pos: the
   * row's offset of the positions): two-bone IK on fkPos, the turns applied to global. */
  private bendLimbs(pose: ArrayLike<number>, pos: number): void {
    const q = this.q, tmp = this.tmp, fk = this.fkPos;
    for (let n = 0; n < this.limbs.length; n++) {
      const k = this.limbs[n];
      const a = this.abc[3 * k], b = this.abc[3 * k + 1], c = this.abc[3 * k + 2], o = 27 * k;
      const cl = this.clavicle[k];
      if (cl < 0) {
        twoBoneIk(fk, 3 * a, 3 * b, 3 * c, pose, pos + 3 * c, this.poles, 3 * k, q, o + 9, q, o + 18);
      } else {
        clavicleSwing(fk, 3 * cl, 3 * a, 3 * b, 3 * c, pose, pos + 3 * c, CLAVICLE_CAP, q, o);
        this.swing(cl, k, o);
        twoBoneIk(this.swung, 0, 3, 6, pose, pos + 3 * c, this.poles, 3 * k, q, o + 9, q, o + 18);
        matMul(q, o + 9, q, o, tmp); // q1 q0
        for (let i = 0; i < 9; i++) q[o + 9 + i] = tmp[i];
        this.turn(this.clavicleSegment[k], o);
      }
      matMul(q, o + 18, q, o + 9, tmp); // q2 q1 (q0)
      for (let i = 0; i < 9; i++) q[o + 18 + i] = tmp[i];
      this.turn(this.upper[k], o + 9);
      this.turn(this.lower[k], o + 18);
    }
  }

  /** localFromGlobal for the joints of sub. */
  private localOf(sub: Int32Array): void {
    const g = this.global, l = this.local, parents = this.parents;
    for (let n = 0; n < sub.length; n++) {
      const j = sub[n];
      if (j === 0) for (let i = 0; i < 9; i++) l[i] = g[i];
      else matMul(g, 9 * parents[j], g, 9 * j, l, 9 * j, true);
    }
  }

  /** forwardKinematics for the joints of sub (the root's position from the pose row at rp). */
  private fkOf(sub: Int32Array, rootPos: ArrayLike<number>, rp: number, outPos: Float32Array | Float64Array,
    outRot: Float32Array | Float64Array): void {
    const local = this.local, offsets = this.offsets;
    for (let n = 0; n < sub.length; n++) {
      const j = sub[n];
      if (j === 0) {
        for (let i = 0; i < 9; i++) outRot[i] = local[i];
        outPos[0] = rootPos[rp]; outPos[1] = rootPos[rp + 1]; outPos[2] = rootPos[rp + 2];
        continue;
      }
      const p = this.parents[j], o = 3 * j, po = 9 * p;
      const x = offsets[o], y = offsets[o + 1], z = offsets[o + 2];
      outPos[o] = outPos[3 * p] + outRot[po] * x + outRot[po + 1] * y + outRot[po + 2] * z;
      outPos[o + 1] = outPos[3 * p + 1] + outRot[po + 3] * x + outRot[po + 4] * y + outRot[po + 5] * z;
      outPos[o + 2] = outPos[3 * p + 2] + outRot[po + 6] * x + outRot[po + 7] * y + outRot[po + 8] * z;
      matMul(outRot, po, local, 9 * j, outRot, 9 * j);
    }
  }

  /** swung = limb k's root, middle and end joints of fkPos turned about the clavicle cl by q0 (q at
   * qo): x + (q0 - I)(x - p), which is x exactly where q0 is the identity. */
  private swing(cl: number, k: number, qo: number): void {
    const p = this.fkPos, q = this.q, s = this.swung;
    for (let n = 0; n < 3; n++) {
      const x = 3 * this.abc[3 * k + n], dx = p[x] - p[3 * cl], dy = p[x + 1] - p[3 * cl + 1], dz = p[x + 2] - p[3 * cl + 2];
      s[3 * n] = p[x] + ((q[qo] - 1) * dx + q[qo + 1] * dy + q[qo + 2] * dz);
      s[3 * n + 1] = p[x + 1] + (q[qo + 3] * dx + (q[qo + 4] - 1) * dy + q[qo + 5] * dz);
      s[3 * n + 2] = p[x + 2] + (q[qo + 6] * dx + q[qo + 7] * dy + (q[qo + 8] - 1) * dz);
    }
  }

  /** global[j] = q[qo..qo+9] global[j] for the joints of one segment. */
  private turn(joints: Int32Array, qo: number): void {
    const g = this.global, tmp = this.tmp;
    for (let n = 0; n < joints.length; n++) {
      const o = 9 * joints[n];
      matMul(this.q, qo, g, o, tmp);
      for (let i = 0; i < 9; i++) g[o + i] = tmp[i];
    }
  }
}

/**
 * The drawn hands of B characters of one model, root space: each pose row through PoseToBones
 * (the pose the renderer draws), its two hands kept. The worker tests contacts and reports
 * hand distances on these, so a contact is the hand on screen within reach of its target.
 */
export class DrawnHands {
  /** [B*6]: per character, the left hand's position, then the right hand's (root space, m) */
  readonly hands: Float32Array;
  private readonly bones: PoseToBones;
  private readonly pos: Float32Array;
  private readonly rot: Float32Array;
  private readonly poseWidth: number;
  private readonly controlWidth: number;
  private readonly targetPos: number;

  /** key: the rig's key joints (left hand, right hand first), as RigEntry.key */
  constructor(rig: Rig, layout: Layout, private readonly key: ArrayLike<number>, readonly batch: number) {
    this.bones = new PoseToBones(rig, layout.pose, true, [key[0], key[1]]); // the hands alone
    this.pos = new Float32Array(3 * rig.numJoints);
    this.rot = new Float32Array(9 * rig.numJoints);
    this.hands = new Float32Array(6 * batch);
    this.poseWidth = layout.pose.width;
    this.controlWidth = layout.control.width;
    this.targetPos = layout.control.targetPos.start;
  }

  /** From the characters' pose rows [B, pose width] (the model's layout). */
  update(pose: ArrayLike<number>): void {
    for (let i = 0; i < this.batch; i++) {
      this.bones.run(pose, i * this.poseWidth, this.pos, this.rot);
      for (let h = 0; h < 2; h++) {
        const j = 3 * this.key[h], o = 6 * i + 3 * h;
        this.hands[o] = this.pos[j]; this.hands[o + 1] = this.pos[j + 1]; this.hands[o + 2] = this.pos[j + 2];
      }
    }
  }

  /** Distance (m) from drawn hand `hand` of character i to its target in control rows [B, control width]. */
  distance(i: number, hand: 0 | 1, control: ArrayLike<number>): number {
    const o = 6 * i + 3 * hand, t = i * this.controlWidth + this.targetPos + 3 * hand;
    const p = this.hands;
    return Math.hypot(p[o] - control[t], p[o + 1] - control[t + 1], p[o + 2] - control[t + 2]);
  }
}
