/**
 * The model's pose -> what the renderer draws: per-bone local rotations, then forward
 * kinematics with the rig's own offsets, so bones keep their lengths whatever the network
 * predicts for positions. Root position: the predicted position of joint 0.
 */
import type { Rig } from '../rig';
import { forwardKinematics, localFromGlobal, sixdToMatrix } from './kinematics';

export class PoseToBones {
  readonly joints: number;
  private readonly parents: Int32Array;
  private readonly offsets: Float64Array;
  /** [J*9] root-space rotations decoded from the pose's 6D block */
  readonly global: Float64Array;
  /** [J*9] local rotations (R_parent^T R), what a skinned rig would take */
  readonly local: Float64Array;

  constructor(rig: Rig) {
    this.joints = rig.numJoints;
    this.parents = rig.parents;
    this.offsets = rig.offsets;
    this.global = new Float64Array(9 * this.joints);
    this.local = new Float64Array(9 * this.joints);
  }

  /** pose [12J] at po -> joint positions outPos [J*3] and rotations outRot [J*9], root space. */
  run(pose: ArrayLike<number>, po: number, outPos: Float32Array | Float64Array, outRot: Float32Array | Float64Array): void {
    const j = this.joints;
    for (let i = 0; i < j; i++) sixdToMatrix(pose, po + 3 * j + 6 * i, this.global, 9 * i);
    localFromGlobal(this.parents, this.global, this.local);
    forwardKinematics(this.parents, this.offsets, this.local, pose, po, outPos, outRot);
  }
}
