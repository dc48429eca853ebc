/**
 * The autoregressive loop, pure: the same code steps characters in the worker (browser) and in
 * the parity tests (Node). It owns preallocated buffers for B characters of one model and
 * takes a `run(inputs) -> outputs` function (an onnxruntime session in practice), so it knows
 * nothing about backends. Per frame, for every character: control = targets + costs
 * recomputed from the current pose (controlFor), then one batched run, then the outputs become
 * the next phase, pose (and LSTM state). Matches onerig.eval.closed_loop.
 */
import { controlFor, N_CONTROL, N_COST, N_PHASE, N_TARGETS, targetRotation } from './features';
import { matrixTo6d } from './kinematics';
import type { ModelEntry, RigEntry } from './manifest';

export interface StepInputs {
  batch: number;
  phase: Float32Array; // [B, 2K]
  pose: Float32Array; // [B, 12J]
  control: Float32Array; // [B, 15K]
  h?: Float32Array; // [layers, B, hidden]
  c?: Float32Array;
}

export interface StepOutputs {
  next_phase: ArrayLike<number>;
  next_pose: ArrayLike<number>;
  next_cost: ArrayLike<number>;
  gating: ArrayLike<number>;
  h_next?: ArrayLike<number>;
  c_next?: ArrayLike<number>;
}

export type RunStep = (inputs: StepInputs) => Promise<StepOutputs>;

export type Hand = 0 | 1; // left, right (the order of the key joints)

export class Rollout {
  readonly batch: number;
  readonly joints: number;
  readonly poseWidth: number;
  readonly experts: number;
  readonly key: number[];
  readonly phase: Float32Array;
  readonly pose: Float32Array;
  readonly control: Float32Array;
  /** [B, 9K]: target_pos (3K) | target_rot (6K) per character, root space */
  readonly targets: Float32Array;
  readonly cost: Float32Array; // [B, 6K] the model's predicted cost of the last step
  readonly gating: Float32Array; // [B, E]
  readonly h: Float32Array | null;
  readonly c: Float32Array | null;
  frame = 0;
  private readonly rig: RigEntry;
  private readonly stateSize: number;
  private readonly inputs: StepInputs;

  constructor(model: ModelEntry, rig: RigEntry, batch: number) {
    this.batch = batch;
    this.rig = rig;
    this.joints = rig.joints;
    this.poseWidth = 12 * rig.joints;
    this.key = rig.key;
    this.experts = Math.max(1, model.experts);
    this.phase = new Float32Array(batch * N_PHASE);
    this.pose = new Float32Array(batch * this.poseWidth);
    this.control = new Float32Array(batch * N_CONTROL);
    this.targets = new Float32Array(batch * N_TARGETS);
    this.cost = new Float32Array(batch * N_COST);
    this.gating = new Float32Array(batch * this.experts);
    this.stateSize = model.state ? model.state.hidden : 0;
    const state = model.state ? model.state.layers * batch * model.state.hidden : 0;
    this.h = state ? new Float32Array(state) : null;
    this.c = state ? new Float32Array(state) : null;
    this.inputs = { batch, phase: this.phase, pose: this.pose, control: this.control };
    if (this.h && this.c) {
      this.inputs.h = this.h;
      this.inputs.c = this.c;
    }
    for (let i = 0; i < batch; i++) this.reset(i);
  }

  /** Character i back to the rig's start frame, targets home, LSTM state zero. */
  reset(i: number): void {
    this.phase.set(this.rig.start.phase, i * N_PHASE);
    this.pose.set(this.rig.start.pose, i * this.poseWidth);
    this.targets.set(this.rig.home.targets, i * N_TARGETS);
    if (this.h && this.c) {
      const layers = this.h.length / (this.batch * this.stateSize);
      for (let l = 0; l < layers; l++) {
        const o = (l * this.batch + i) * this.stateSize;
        this.h.fill(0, o, o + this.stateSize);
        this.c.fill(0, o, o + this.stateSize);
      }
    }
  }

  /** Targets of character i from a full [9K] vector (e.g. a test clip's frame). */
  setTargets(i: number, targets: ArrayLike<number>, offset = 0): void {
    for (let k = 0; k < N_TARGETS; k++) this.targets[i * N_TARGETS + k] = targets[offset + k];
  }

  /**
   * Move one hand's target of character i to p (root space). The orientation follows the
   * training data's rule (targetRotation) unless rot [9] is given.
   */
  setHandTarget(i: number, hand: Hand, p: ArrayLike<number>, rot?: ArrayLike<number>): void {
    const o = i * N_TARGETS;
    for (let a = 0; a < 3; a++) this.targets[o + 3 * hand + a] = p[a];
    const home = this.rig.home;
    const r = o + 12 + 6 * hand; // target_rot of this hand: (forward, up) = columns 2, 1
    if (!rot) {
      targetRotation(p, 0, home.shoulder[hand], 0, home.hand_pos[hand], 0, home.hand_rot[hand], 0, scratchRot);
    }
    matrixTo6d(rot ?? scratchRot, 0, this.targets, r);
  }

  /** Hand back to its home target. */
  homeHand(i: number, hand: Hand): void {
    const o = i * N_TARGETS;
    const t = this.rig.home.targets;
    for (let a = 0; a < 3; a++) this.targets[o + 3 * hand + a] = t[3 * hand + a];
    for (let a = 0; a < 6; a++) this.targets[o + 12 + 6 * hand + a] = t[12 + 6 * hand + a];
  }

  /** One frame for all characters. */
  async step(run: RunStep): Promise<void> {
    const w = this.poseWidth;
    for (let i = 0; i < this.batch; i++) {
      controlFor(this.pose, i * w, this.targets, i * N_TARGETS, this.joints, this.key, this.control, i * N_CONTROL);
    }
    const out = await run(this.inputs);
    this.phase.set(out.next_phase);
    this.pose.set(out.next_pose);
    this.cost.set(out.next_cost);
    this.gating.set(out.gating);
    if (this.h && this.c && out.h_next && out.c_next) {
      this.h.set(out.h_next);
      this.c.set(out.c_next);
    }
    this.frame++;
  }

  /** Key joint k (0 left hand, 1 right hand, 2 left foot, 3 right foot) of character i -> out[3], root space. */
  keyPosition(i: number, k: number, out: Float32Array | Float64Array | number[], oo = 0): void {
    const o = i * this.poseWidth + 3 * this.key[k];
    out[oo] = this.pose[o]; out[oo + 1] = this.pose[o + 1]; out[oo + 2] = this.pose[o + 2];
  }

  /** Distance from hand `hand` of character i to its target (m). */
  handDistance(i: number, hand: Hand): number {
    const o = i * this.poseWidth + 3 * this.key[hand];
    const t = i * N_TARGETS + 3 * hand;
    return Math.hypot(this.pose[o] - this.targets[t], this.pose[o + 1] - this.targets[t + 1],
      this.pose[o + 2] - this.targets[t + 2]);
  }
}

const scratchRot = new Float64Array(9);
