/**
 * The model's pose -> what the renderer draws: per-bone local rotations, then forward
 * kinematics with the rig's own offsets, so bones keep their lengths whatever the network
 * predicts for positions. Root position: the predicted position of joint 0.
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
