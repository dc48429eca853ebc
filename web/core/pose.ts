/**
 * The model's pose -> what the renderer draws: per-bone local rotations, then forward
 * kinematics with the rig's own offsets, so bones keep their lengths whatever the network
 * predicts for positions. Root position: the predicted position of joint 0.
 *
 * This is the one place the drawn pose is computed: the renderer draws it, the page's API
 * reports it (handPositions, pose), and contacts are tested on its hands (DrawnHands). For a
 * model whose step does not return its own skeleton, the drawn hand is not the hand the pose
 * row's positions say.
 */
import type { Rig } from '../rig';
import { forwardKinematics, localFromGlobal, sixdToMatrix } from './kinematics';
import type { Layout } from './manifest';

export class PoseToBones {
  readonly joints: number;
  private readonly parents: Int32Array;
  private readonly offsets: Float64Array;
  /** [J*9] root-space rotations decoded from the pose's 6D block */
  readonly global: Float64Array;
  /** [J*9] local rotations (R_parent^T R), what a skinned rig would take */
  readonly local: Float64Array;

  /** pose: where pos and rot sit in a pose row (the model's Layout) */
  constructor(rig: Rig, private readonly pose: Layout['pose']) {
    this.joints = rig.numJoints;
    this.parents = rig.parents;
    this.offsets = rig.offsets;
    this.global = new Float64Array(9 * this.joints);
    this.local = new Float64Array(9 * this.joints);
  }

  /** A pose row at po -> joint positions outPos [J*3] and rotations outRot [J*9], root space. */
  run(pose: ArrayLike<number>, po: number, outPos: Float32Array | Float64Array, outRot: Float32Array | Float64Array): void {
    const rot = po + this.pose.rot.start;
    for (let i = 0; i < this.joints; i++) sixdToMatrix(pose, rot + 6 * i, this.global, 9 * i);
    localFromGlobal(this.parents, this.global, this.local);
    forwardKinematics(this.parents, this.offsets, this.local, pose, po + this.pose.pos.start, outPos, outRot);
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
    this.bones = new PoseToBones(rig, layout.pose);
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
