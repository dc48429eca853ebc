/**
 * The autoregressive loop, pure: the same code steps characters in the worker (browser) and in
 * the parity tests (Node). It owns preallocated buffers for B characters of one model and
 * takes a `run(inputs) -> outputs` function (an onnxruntime session in practice), so it knows
 * nothing about backends. Each character's control row holds its targets (set between
 * frames); per frame, for every character, its costs are recomputed from the current pose
 * (costsFromPose, as OMG.control_for does), then one batched run, then the outputs become the
 * next phase, pose (and LSTM state). Matches onerig.eval.closed_loop. Every row is in the
 * model's Layout; the rig's vectors (start, home) are unpacked into it once.
 *
 * A hand target set with setHandTarget (a click, a drag, autoplay, the API) reaches the model
 * moved into the rig's reach volume (clampToReach): `control` keeps the target as set (what is
 * drawn and what contacts are measured against), `modelControl` the one the model is given.
 * Targets from setTargets (the data's) go to the model as they are. A model with the hands' aim
 * integral (manifest `aim_integral`, aim.ts) is given each hand's target pushed on along the
 * hand's error once the hand has settled short of it, within the rig's reach volume:
 * `modelControl` then holds the pushed target (what the network is given), `goal` the one before
 * the push.
 */
import { AimIntegral } from './aim';
import { clampToReach } from './autoplay';
import { costsFromPose, targetRotation, unpackBlocks } from './features';
import { matrixTo6d } from './kinematics';
import { span, type Layout, type ModelEntry, type RigEntry } from './manifest';

/** One row per character, each in the model's layout (Layout). */
export interface StepInputs {
  batch: number;
  phase: Float32Array; // [B, phase width]
  pose: Float32Array; // [B, pose width]
  control: Float32Array; // [B, control width]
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
  readonly layout: Layout;
  readonly phaseWidth: number;
  readonly poseWidth: number;
  readonly controlWidth: number;
  readonly experts: number;
  readonly key: number[];
  readonly phase: Float32Array;
  readonly pose: Float32Array;
  /** [B, control width]: the targets as set (root space), and the costs that drove the last step */
  readonly control: Float32Array;
  /** [B, control width]: the model's input, the targets within reach (clampToReach) and their costs */
  readonly modelControl: Float32Array;
  readonly cost: Float32Array; // [B, cost_pos + cost_rot] the model's predicted cost of the last step
  readonly gating: Float32Array; // [B, E]
  readonly h: Float32Array | null;
  readonly c: Float32Array | null;
  /** the loop's push on stalled hands (null: the model has none) */
  readonly aim: AimIntegral | null;
  /** [B, 2, 3] the hands' targets as the model is given them, before the aim integral's push */
  readonly goal: Float32Array;
  frame = 0;
  private readonly rig: RigEntry;
  private readonly stateSize: number;
  private readonly inputs: StepInputs;
  /** the rig's start phase and pose and its home targets, in this layout */
  private readonly startPhase: Float32Array;
  private readonly startPose: Float32Array;
  private readonly home: Float32Array;

  constructor(model: ModelEntry, layout: Layout, rig: RigEntry, batch: number) {
    this.batch = batch;
    this.rig = rig;
    this.layout = layout;
    this.joints = rig.joints;
    this.phaseWidth = layout.phase.width;
    this.poseWidth = layout.pose.width;
    this.controlWidth = layout.control.width;
    this.key = rig.key;
    this.experts = Math.max(1, model.experts);
    this.phase = new Float32Array(batch * this.phaseWidth);
    this.pose = new Float32Array(batch * this.poseWidth);
    this.control = new Float32Array(batch * this.controlWidth);
    this.modelControl = new Float32Array(batch * this.controlWidth);
    this.cost = new Float32Array(batch * span(layout.order.costs));
    this.gating = new Float32Array(batch * this.experts);
    this.startPhase = new Float32Array(this.phaseWidth);
    this.startPose = new Float32Array(this.poseWidth);
    this.home = new Float32Array(this.controlWidth);
    unpackBlocks(layout.order.phase, rig.start.phase, 0, this.startPhase, 0);
    unpackBlocks(layout.order.pose, rig.start.pose, 0, this.startPose, 0);
    unpackBlocks(layout.order.targets, rig.home.targets, 0, this.home, 0);
    this.stateSize = model.state ? model.state.hidden : 0;
    const state = model.state ? model.state.layers * batch * model.state.hidden : 0;
    this.h = state ? new Float32Array(state) : null;
    this.c = state ? new Float32Array(state) : null;
    this.aim = model.aim_integral ? new AimIntegral(batch, model.aim_integral, model.fps, rig.reach) : null;
    this.goal = new Float32Array(batch * 6);
    this.inputs = { batch, phase: this.phase, pose: this.pose, control: this.modelControl };
    if (this.h && this.c) {
      this.inputs.h = this.h;
      this.inputs.c = this.c;
    }
    for (let i = 0; i < batch; i++) this.reset(i);
  }

  /** Character i back to the rig's start frame, targets home, LSTM state zero. */
  reset(i: number): void {
    this.phase.set(this.startPhase, i * this.phaseWidth);
    this.pose.set(this.startPose, i * this.poseWidth);
    this.control.set(this.home, i * this.controlWidth);
    this.modelControl.set(this.home, i * this.controlWidth);
    this.keepGoal(i);
    this.aim?.reset(i);
    if (this.h && this.c) {
      const layers = this.h.length / (this.batch * this.stateSize);
      for (let l = 0; l < layers; l++) {
        const o = (l * this.batch + i) * this.stateSize;
        this.h.fill(0, o, o + this.stateSize);
        this.c.fill(0, o, o + this.stateSize);
      }
    }
  }

  /** Targets of character i from target_pos | target_rot packed (the data's order, e.g. a test clip's frame). */
  setTargets(i: number, targets: ArrayLike<number>, offset = 0): void {
    unpackBlocks(this.layout.order.targets, targets, offset, this.control, i * this.controlWidth);
    unpackBlocks(this.layout.order.targets, targets, offset, this.modelControl, i * this.controlWidth);
    this.keepGoal(i);
  }

  /** The hands' targets of character i as the model is given them, into `goal` (before any push). */
  private keepGoal(i: number): void {
    const o = i * this.controlWidth + this.layout.control.targetPos.start;
    for (let a = 0; a < 6; a++) this.goal[6 * i + a] = this.modelControl[o + a];
  }

  /**
   * Move one hand's target of character i to p (root space); the model is given p within reach
   * (clampToReach). The orientation follows the training data's rule (targetRotation, of the
   * point each row holds) unless rot [9] is given.
   */
  setHandTarget(i: number, hand: Hand, p: ArrayLike<number>, rot?: ArrayLike<number>): void {
    clampToReach(this.rig.reach, p, scratchPoint);
    this.writeTarget(this.control, i, hand, p, rot);
    this.writeTarget(this.modelControl, i, hand, scratchPoint, rot);
    this.keepGoal(i);
  }

  private writeTarget(row: Float32Array, i: number, hand: Hand, p: ArrayLike<number>, rot?: ArrayLike<number>): void {
    const o = i * this.controlWidth, c = this.layout.control;
    for (let a = 0; a < 3; a++) row[o + c.targetPos.start + 3 * hand + a] = p[a];
    const home = this.rig.home;
    if (!rot) {
      targetRotation(p, 0, home.shoulder[hand], 0, home.hand_pos[hand], 0, home.hand_rot[hand], 0, scratchRot);
    }
    // target_rot of this hand: (forward, up) = columns 2, 1
    matrixTo6d(rot ?? scratchRot, 0, row, o + c.targetRot.start + 6 * hand);
  }

  /** Hand back to its home target. */
  homeHand(i: number, hand: Hand): void {
    const o = i * this.controlWidth, c = this.layout.control;
    const p = c.targetPos.start + 3 * hand, r = c.targetRot.start + 6 * hand;
    for (let a = 0; a < 3; a++) this.control[o + p + a] = this.modelControl[o + p + a] = this.home[p + a];
    for (let a = 0; a < 6; a++) this.control[o + r + a] = this.modelControl[o + r + a] = this.home[r + a];
    this.keepGoal(i);
  }

  /** One frame for all characters. */
  async step(run: RunStep): Promise<void> {
    const w = this.poseWidth, cw = this.controlWidth, { costPos, costRot } = this.layout.control;
    const mc = this.modelControl, ctl = this.control, aim = this.aim, tp = this.layout.control.targetPos.start;
    const pos = this.layout.pose.pos.start;
    for (let i = 0; i < this.batch; i++) {
      const o = i * cw;
      if (aim) {
        // each hand's target pushed on once it has settled short of it (onerig.eval.aim.ModelAim)
        for (let k = 0; k < 2; k++) {
          const po = aim.update(i, k, this.goal, 6 * i + 3 * k, this.pose, i * w + pos + 3 * this.key[k]);
          for (let a = 0; a < 3; a++) mc[o + tp + 3 * k + a] = this.goal[6 * i + 3 * k + a] + aim.push[po + a];
        }
      }
      costsFromPose(this.pose, i * w, mc, o, this.layout, this.key, mc, o);
      // the costs that drive this step, in the row of the targets as set too
      for (let k = costPos.start; k < costPos.stop; k++) ctl[o + k] = mc[o + k];
      for (let k = costRot.start; k < costRot.stop; k++) ctl[o + k] = mc[o + k];
    }
    const out = await run(this.inputs);
    this.phase.set(out.next_phase);
    this.pose.set(out.next_pose); // the graph's outputs are in its inputs' layout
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
    const o = i * this.poseWidth + this.layout.pose.pos.start + 3 * this.key[k];
    out[oo] = this.pose[o]; out[oo + 1] = this.pose[o + 1]; out[oo + 2] = this.pose[o + 2];
  }

  /**
   * Distance from hand `hand` of character i to its target (m), the hand's position in the pose
   * row (the model's; the page tests contacts on the drawn hand, DrawnHands in pose.ts).
   */
  handDistance(i: number, hand: Hand): number {
    const o = i * this.poseWidth + this.layout.pose.pos.start + 3 * this.key[hand];
    const t = i * this.controlWidth + this.layout.control.targetPos.start + 3 * hand;
    const c = this.control;
    return Math.hypot(this.pose[o] - c[t], this.pose[o + 1] - c[t + 1], this.pose[o + 2] - c[t + 2]);
  }
}

const scratchRot = new Float64Array(9);
const scratchPoint = new Float64Array(3);
