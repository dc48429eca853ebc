/**
 * The typed message protocol between the page (client.ts) and the simulation worker
 * (worker.ts). Requests carry an id and get exactly one Reply with that id (ok or error);
 * what an ok reply carries is Replies[request type], for the client and the worker alike.
 * The worker also pushes Frame, Progress, Notice and Error messages unprompted.
 *
 * A "group" is the set of characters one model drives: they run batched, one session run per
 * frame. Positions and targets are in each character's root space (the page owns placement).
 */
import type { Manifest } from '../core/manifest';
import type { OrtBuild } from './ort';

export type Backend = 'webgpu' | 'wasm';
export type BackendChoice = Backend | 'auto';
export type HandName = 'left' | 'right';

export interface InitRequest {
  type: 'init';
  /** absolute URL of public/models/ (manifest.json and the .onnx files) */
  modelsUrl: string;
  /** folder with onnxruntime-web's .wasm/.mjs files; "" = next to the bundle (the default) */
  ortUrl: string;
  backend: BackendChoice;
  /** wasm threads (1 unless the page is cross-origin isolated) */
  threads: number;
  /**
   * the onnxruntime-web build of the wasm backend: plain (the default: the wasm-only build) or
   * jsep (the WebGPU-capable build; the benchmark compares them). WebGPU always runs on jsep.
   */
  wasmBuild?: OrtBuild;
  /**
   * step a model's first frames on the plain-TypeScript graph interpreter (graph.ts) while
   * onnxruntime's runtime starts, then on its session (the default: true; the demo's
   * ?graphfirst=0 turns it off, for the benchmark's comparison)
   */
  graphFirst?: boolean;
  /** test hook: honour FaultRequest (the demo page's ?faults=1); off otherwise */
  faults?: boolean;
  /**
   * 'default': start loading the manifest's default view models as soon as the manifest is read
   * (the demo's default and crowd views show them): the files come while the page still builds
   * its stage, and a later preload or addGroup finds them loading. Absent: nothing until asked.
   */
  preload?: 'default';
}
export interface AddGroupRequest { type: 'addGroup'; group: string; model: string; count: number }
/**
 * Start fetching and loading these models now, all at once (the page sends it before its
 * addGroups, which then find them loaded or loading): the files come in parallel, not one
 * after another. A model that fails here fails at its addGroup, which says why.
 */
export interface PreloadRequest { type: 'preload'; models: string[] }
export interface RemoveGroupRequest { type: 'removeGroup'; group: string }
export interface SetTargetRequest {
  type: 'setTarget'; group: string; index: number; hand: HandName;
  /** root space metres; null sends the hand home */
  position: [number, number, number] | null;
}
export interface ResetRequest { type: 'reset'; group?: string }
export interface PlayRequest { type: 'play'; playing: boolean }
/** At most MAX_STEP frames (10 s simulated): a bigger step would hold every request behind it. */
export interface StepRequest { type: 'step'; frames: number }
export const MAX_STEP = 600;
export interface SpeedRequest { type: 'speed'; speed: number }
/** Autoplay for one group, or (no group) for all groups and the ones added later. */
export interface AutoplayRequest { type: 'autoplay'; on: boolean; seed?: number; group?: string }
export interface BackendRequest { type: 'backend'; backend: BackendChoice }
export interface StatsRequest { type: 'stats' }
/** Hold one group (e.g. a widget scrolled out of view): it is not stepped until resumed. */
export interface HoldRequest { type: 'hold'; group: string; held: boolean }
/**
 * Test hook, honoured only after an init with faults: true: every group of `model` throws
 * at its run `after` frames from now, as a failing session would (the e2e suite's fault tests).
 */
export interface FaultRequest { type: 'fault'; model: string; after: number }

/** A request as the page writes it; the client adds the id. */
export type RequestBody =
  | InitRequest | AddGroupRequest | PreloadRequest | RemoveGroupRequest | SetTargetRequest | ResetRequest | PlayRequest
  | StepRequest | SpeedRequest | AutoplayRequest | BackendRequest | StatsRequest | HoldRequest | FaultRequest;
export type Request = RequestBody & { id: number };
export type RequestType = RequestBody['type'];
/** The request of one type, as the worker receives it. */
export type RequestOf<T extends RequestType> = Extract<RequestBody, { type: T }> & { id: number };

export interface Stats {
  backend: Backend | null;
  /** the onnxruntime-web build the sessions run on (ort.ts) */
  build: OrtBuild | null;
  /** ms per simulation frame (all groups), over the last few seconds */
  msPerStep: { p50: number; p95: number };
  framesStepped: number;
  /** reach events that ended in contact (of the drawn hand) / reach events finished or touched so far */
  contactAccuracy: number | null;
  groups: number;
  characters: number;
  /** onnxruntime sessions alive (one per model in use) */
  sessions: number;
  /** character steps run on the graph interpreter (the first frames, while onnxruntime started) */
  graphSteps: number;
}

/** What the reply to each request type carries. */
export interface Replies {
  init: { backend: Backend; manifest: Manifest };
  addGroup: { group: string; model: string; rig: string; count: number };
  preload: null;
  removeGroup: { groups: number; sessions: number };
  setTarget: null;
  reset: null;
  play: null;
  step: { frame: number };
  speed: null;
  autoplay: null;
  backend: { backend: Backend };
  stats: Stats;
  hold: null;
  fault: null;
}

export type Reply = { type: 'reply'; id: number } & (
  | { ok: true; result: Replies[RequestType] }
  | { ok: false; error: string }
);

/**
 * One group's state after a frame, rows in the model's Layout: data = pose [B*poseWidth] |
 * control [B*controlWidth] (the targets, and the costs that drove the step) | gating [B*E] |
 * dist [B*2] (drawn hand to target, m: the hand the page draws, DrawnHands).
 */
export interface GroupFrame {
  group: string;
  count: number;
  poseWidth: number;
  controlWidth: number;
  experts: number;
  data: Float32Array;
}
/** A drawn hand came within the rig's contact radius of its target. */
export interface ContactEvent { group: string; index: number; hand: HandName; frame: number }
export interface FrameMessage {
  type: 'frame';
  frame: number;
  groups: GroupFrame[];
  contacts: ContactEvent[];
  stats: Stats;
}
export interface ProgressMessage { type: 'progress'; what: string; loaded: number; total: number }
export interface NoticeMessage { type: 'notice'; message: string }
/** Something failed outside a request: `group` when one group's run failed (it is stopped, the others run on). */
export interface ErrorMessage { type: 'error'; message: string; group?: string }
/** Page -> worker without reply: frame buffers handed back for reuse (no allocation per frame). */
export interface RecycleMessage { type: 'recycle'; buffers: Float32Array[] }

export type WorkerMessage = Reply | FrameMessage | ProgressMessage | NoticeMessage | ErrorMessage;

export const HANDS: readonly HandName[] = ['left', 'right'];

/** Offsets inside GroupFrame.data. */
export function frameLayout(g: Pick<GroupFrame, 'count' | 'poseWidth' | 'controlWidth' | 'experts'>) {
  const pose = 0, control = g.count * g.poseWidth, gating = control + g.count * g.controlWidth;
  const dist = gating + g.count * g.experts;
  return { pose, control, gating, dist, size: dist + g.count * HANDS.length };
}

/**
 * The furthest a target may be from its character's root, per axis (m): five times any rig's
 * reach. The models were trained on targets within reach; measured on the shipped models, a
 * target 10 m away keeps the pose within ~4 m of the root, one 100 m away throws it 40 m.
 */
export const MAX_TARGET_M = 10;

/** A target point, root space: 3 numbers, none beyond MAX_TARGET_M (so none NaN or infinite). */
export function isTarget(p: unknown): p is [number, number, number] {
  return Array.isArray(p) && p.length === 3 && p.every((v) => typeof v === 'number' && Math.abs(v) <= MAX_TARGET_M);
}

/** A frame count a step may ask for: an integer in 0..MAX_STEP. */
export function isFrames(n: unknown): n is number {
  return Number.isInteger(n) && (n as number) >= 0 && (n as number) <= MAX_STEP;
}

/** Check a request's shape (the worker trusts nothing); returns an error message or null. */
export function checkRequest(r: unknown): string | null {
  if (!r || typeof r !== 'object') return 'request is not an object';
  const m = r as Record<string, unknown>;
  if (typeof m.id !== 'number') return 'request has no numeric id';
  switch (m.type) {
    case 'init':
      if (m.wasmBuild !== undefined && m.wasmBuild !== 'plain' && m.wasmBuild !== 'jsep') return 'init: wasmBuild must be plain|jsep';
      if (m.graphFirst !== undefined && typeof m.graphFirst !== 'boolean') return 'init: graphFirst must be a boolean';
      return typeof m.modelsUrl === 'string' && typeof m.ortUrl === 'string' ? null : 'init needs modelsUrl and ortUrl (may be "")';
    case 'addGroup':
      return typeof m.group === 'string' && typeof m.model === 'string' && Number.isInteger(m.count) && (m.count as number) > 0
        ? null : 'addGroup needs group, model and a positive integer count';
    case 'preload':
      return Array.isArray(m.models) && m.models.every((x) => typeof x === 'string') ? null : 'preload needs models: an array of model ids';
    case 'removeGroup':
      return typeof m.group === 'string' ? null : 'removeGroup needs group';
    case 'setTarget': {
      const p = m.position;
      return typeof m.group === 'string' && Number.isInteger(m.index) && (m.hand === 'left' || m.hand === 'right') && (p === null || isTarget(p))
        ? null : `setTarget needs group, index, hand "left"|"right" and position [x, y, z] (root space, each within ${MAX_TARGET_M} m) or null`;
    }
    case 'step':
      return isFrames(m.frames) ? null : `step needs an integer number of frames in 0..${MAX_STEP}`;
    case 'speed':
      return typeof m.speed === 'number' && m.speed > 0 && m.speed <= 8 ? null : 'speed must be in (0, 8]';
    case 'play':
      return typeof m.playing === 'boolean' ? null : 'play needs playing: boolean';
    case 'autoplay':
      return typeof m.on === 'boolean' && (m.seed === undefined || Number.isInteger(m.seed))
        ? null : 'autoplay needs on: boolean (and an integer seed, if any)';
    case 'backend':
      return m.backend === 'auto' || m.backend === 'wasm' || m.backend === 'webgpu' ? null : 'backend must be auto|wasm|webgpu';
    case 'hold':
      return typeof m.group === 'string' && typeof m.held === 'boolean' ? null : 'hold needs group and held: boolean';
    case 'fault':
      return typeof m.model === 'string' && isFrames(m.after) ? null : 'fault needs model and after (frames)';
    case 'reset':
    case 'stats':
      return null;
    default:
      return `unknown request type ${JSON.stringify(m.type)}`;
  }
}
