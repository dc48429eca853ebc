/**
 * The simulation worker: owns the onnxruntime-web sessions (one per model, loaded lazily and
 * shared by every group that uses it) and runs the autoregressive loop at a fixed 60 Hz
 * (simulated time; `speed` scales it), all characters of a group batched into one session run
 * per frame. After each frame it posts every group's poses as transferable Float32Arrays;
 * the page hands the buffers back (recycle). In steady state the loop allocates nothing of its
 * own per frame: frame layouts and the frame message are built once per set of groups,
 * contacts go into a reused array of pooled events, the step-time percentiles are sorted every
 * STATS_EVERY frames (and on a stats request), autoplay calls a spawn function made once per
 * character, and the session's input tensors are made once per rollout (session.ts); what
 * onnxruntime allocates inside a run (its output tensors) is its own.
 * Contacts, contact accuracy and the hand distances it posts are those of the hands the page
 * draws (DrawnHands), not of the joint positions in the model's pose row.
 *
 * Backend: WebGPU when the browser offers an adapter (or when asked), wasm otherwise; a WebGPU
 * failure at load or run falls back to wasm and says so with a notice. Each backend runs on its
 * own onnxruntime-web build, loaded when first needed (ort.ts): wasm on the plain wasm build,
 * WebGPU on the JSEP build.
 *
 * Faults stay with the characters they hit: a model file that is missing, corrupt, or not the
 * bytes the manifest's sha256 names fails the addGroup of that model alone; a group whose run
 * throws is stopped and named in an Error message, and every other group runs on.
 */
import type * as Ort from 'onnxruntime-web';
import { Autoplay, inContact, type Spawn } from '../core/autoplay';
import { parseManifest, parseManifestText, USER_DIR, withUserManifest, type Catalog, type ModelEntry } from '../core/manifest';
import { DrawnHands } from '../core/pose';
import { Rollout, type RunStep } from '../core/rollout';
import {
  checkRequest, frameLayout, HANDS, type Backend, type BackendChoice, type ContactEvent, type GroupFrame,
  type FrameMessage, type InitRequest, type Replies, type Request, type RequestOf, type RequestType, type Stats, type WorkerMessage,
} from './protocol';
import { GraphError, graphRunner, parseGraph } from './graph';
import { loadOrt, prefetchWasm, warmUp, type OrtBuild } from './ort';
import { SessionError, stepRunner } from './session';

interface Group {
  id: string;
  model: ModelEntry;
  rollout: Rollout;
  drawn: DrawnHands; // the hands the page draws: contacts and distances are theirs
  contact: Uint8Array; // [B*2] hand currently within the contact radius
  reached: Uint8Array; // [B*2] the current target has been touched
  pending: Uint8Array; // [B*2] a reach event is open (a target was placed away from home)
  autoplay: Autoplay[];
  /** per character: autoplay's spawn function, made once (not a closure per frame) */
  spawns: Spawn[];
  pool: Float32Array[];
  held: boolean;
  /** why its run failed: it is no longer stepped (null while it runs) */
  failed: string | null;
  /** the frame from which the fault test hook makes its run throw (Infinity: never) */
  faultAt: number;
  autoplayOn: boolean;
  radius: number; // contact radius of the rig (m)
  /** its entry of the frame message, made once (data: the buffer of the frame going out) */
  out: GroupFrame;
  frame: ReturnType<typeof frameLayout>; // offsets and size of GroupFrame.data
}

const post = (m: WorkerMessage, transfer: Transferable[] = []) => (self as unknown as Worker).postMessage(m, transfer);

let catalog: Catalog | null = null;
let init: InitRequest | null = null;
let backend: Backend | null = null;
let build: OrtBuild | null = null; // the build the last session was made on
/** A model ready to step: its onnxruntime session (null while its first frames step on the graph
 * interpreter) and its runner. */
interface Loaded {
  session: Ort.InferenceSession | null;
  run: RunStep;
  release(): Promise<void>;
}
const sessions = new Map<string, Promise<Loaded>>();
/** the last session creation asked for: sessions are made in the order they were asked for
 * (one thread makes them one at a time), so the first character's comes first, not whichever
 * file happened to arrive first */
let creating: Promise<void> = Promise.resolve();
/**
 * Settled when the runtime is up (its wasm fetched and compiled, its threads started: warmUp) or
 * failed to come up. Every model file after the first waits for it: on one server, five model
 * downloads beside the runtime's 15 MB wasm made the wasm take 1.2 s instead of 0.16 s, and the
 * first pose waits for the wasm, not for the later characters' files.
 */
let runtimeUp: Promise<void> = Promise.resolve();
/** the runtime came up or failed to: until then a model's first frames may step on graph.ts */
let runtimeSettled = false;
let graphSteps = 0; // character steps run on the graph interpreter
/**
 * The runtime's start waits, when the first model steps on the graph interpreter, for the first
 * frame to go out (at most GRAPH_GRACE_MS after the model is in). Its start holds this thread:
 * onnxruntime's instantiation, init and first sessions are one synchronous stretch of 0.7-1.0 s
 * on a busy 2-core machine (wasm compiled by the baseline tier; docs/runtime.md), and the page's
 * first requests would wait behind it. Its wasm downloads meanwhile (prefetched at init).
 */
const GRAPH_GRACE_MS = 1500;
/** the first model's way is known: resolved with true when it steps on the graph interpreter */
let firstModelWay: (graph: boolean) => void = () => undefined;
let firstFrameOut: () => void = () => undefined;
const firstFrame = new Promise<void>((r) => (firstFrameOut = r));
const sleep = (ms: number) => new Promise<void>((r) => setTimeout(r, ms));
let files = 0; // model files asked for since init
/**
 * Start-up marks (User Timing, in the worker's timeline: DevTools' performance panel shows them,
 * benchmarks/bench_first_pose.mjs reads them): 'onerig:init', 'onerig:runtime-up',
 * 'onerig:file:ID' and 'onerig:session:ID' per model, 'onerig:first-frame'. One-off, not per frame.
 */
const mark = (name: string) => performance.mark(`onerig:${name}`);
let firstFrameMarked = false;
const groups = new Map<string, Group>();
/** the groups in insertion order, as an array (the per-frame loops index it: no iterators) */
let groupList: Group[] = [];
let playing = true, speed = 1, autoplayOn = false, autoplaySeed = 1;
let frame = 0;
let clockStart = 0, clockFrames = 0; // wall time of the last (re)start and frames stepped since
const stepMs = new Float64Array(240);
let stepCount = 0;
/** frames between two sorts of stepMs for the stats that go with frames (a stats request sorts at once) */
const STATS_EVERY = 30;
let events = 0, hits = 0; // reach events closed (touched, or replaced untouched) and touched
let busy: Promise<void> = Promise.resolve();
let requests: Promise<void> = Promise.resolve(); // the last request from the page, handled or failed
let inFlight = 0; // frame messages the page has not handed back yet
/** contacts since the last frame that went out: events from contactPool, reused */
const contacts: ContactEvent[] = [];
const contactPool: ContactEvent[] = [];

function fps(): number {
  return catalog?.manifest.models[0]?.fps ?? 60;
}

async function chooseBackend(choice: BackendChoice): Promise<Backend> {
  if (choice === 'wasm') return 'wasm';
  const gpu = (navigator as Navigator & { gpu?: { requestAdapter(): Promise<unknown> } }).gpu;
  const adapter = gpu ? await gpu.requestAdapter().catch(() => null) : null;
  if (adapter) return 'webgpu';
  if (choice === 'webgpu') post({ type: 'notice', message: 'WebGPU is not available in this browser: running on wasm' });
  return 'wasm';
}

async function fetchBytes(url: string, what: string): Promise<Uint8Array> {
  const res = await fetch(url);
  if (!res.ok) throw new SessionError(`${what}: HTTP ${res.status} from ${url}`);
  const total = Number(res.headers.get('content-length')) || 0;
  if (!res.body) return new Uint8Array(await res.arrayBuffer());
  const reader = res.body.getReader();
  const chunks: Uint8Array[] = [];
  let loaded = 0;
  for (;;) {
    const { done, value } = await reader.read();
    if (done) break;
    chunks.push(value);
    loaded += value.length;
    post({ type: 'progress', what, loaded, total });
  }
  const out = new Uint8Array(loaded);
  let o = 0;
  for (const c of chunks) {
    out.set(c, o);
    o += c.length;
  }
  return out;
}

const hex = (b: ArrayBuffer) => Array.from(new Uint8Array(b), (x) => x.toString(16).padStart(2, '0')).join('');

/** The bytes are the file the manifest names: its size, then its sha256 (Web Crypto). */
async function checkBytes(bytes: Uint8Array, model: ModelEntry): Promise<void> {
  if (bytes.length !== model.bytes) {
    throw new SessionError(`${model.file}: ${bytes.length} bytes, but the manifest says ${model.bytes}`);
  }
  if (!globalThis.crypto?.subtle) { // Web Crypto needs a secure context (https or localhost)
    post({ type: 'notice', message: `${model.file}: not checked against its sha256 (no Web Crypto on a plain-http page)` });
    return;
  }
  const got = hex(await crypto.subtle.digest('SHA-256', bytes as Uint8Array<ArrayBuffer>));
  if (got !== model.sha256) {
    throw new SessionError(`${model.file}: sha256 ${got.slice(0, 12)}… does not match the manifest's ${model.sha256.slice(0, 12)}…`);
  }
}

/** The build a backend runs on: WebGPU the JSEP build; wasm the plain one (unless init asked for JSEP). */
function buildOf(b: Backend): OrtBuild {
  return b === 'webgpu' ? 'jsep' : init?.wasmBuild ?? 'plain';
}

/** onnxruntime-web for a backend (its build loaded on first use) */
async function runtime(b: Backend) {
  const ort = await loadOrt(buildOf(b), { wasmPaths: init!.ortUrl, numThreads: init!.threads });
  build = buildOf(b);
  return ort;
}

function ortLoaded(session: Ort.InferenceSession, run: RunStep): Loaded {
  return { session, run, release: () => session.release() };
}

/**
 * The graph interpreter's runner of a model (graph.ts), or null where it does not run it (a
 * recurrent model, an operator it lacks, a file it cannot read: onnxruntime says why, if at all).
 */
function graphRunnerOf(bytes: Uint8Array, model: ModelEntry): RunStep | null {
  if (model.state || init?.graphFirst === false) return null;
  try {
    const run = graphRunner(parseGraph(bytes, model.file), model);
    return async (x) => {
      const out = await run(x);
      graphSteps += x.batch;
      return out;
    };
  } catch {
    return null;
  }
}

/**
 * A model that steps on the graph interpreter until its onnxruntime session is made, then on
 * that session: the runtime's start-up (its wasm compiled, its threads started) is the first
 * pose's long pole, and the interpreter needs only the model's file. The two compute the same
 * step (tests/graph.test.ts: the PyTorch fixtures, 1 mm over 300 closed-loop frames), so the
 * hand-over between two frames is not seen. A failure of the session fails the next step, with
 * the error onnxruntime gave; a step the interpreter cannot take waits for the session.
 */
function handOver(early: RunStep, made: Promise<Loaded>): Loaded {
  let ort: Loaded | null = null, failed: unknown = null, released = false;
  let graph: RunStep | null = early; // dropped once handed over: its folded weights (~6 MB) go with it
  const settled = made.then((l) => {
    graph = null;
    if (released) void l.release();
    else {
      ort = l;
      out.session = l.session;
    }
  }, (e) => {
    graph = null;
    failed = e;
  });
  const out: Loaded = {
    session: null,
    run: async (x) => {
      if (failed) throw failed;
      if (ort) return ort.run(x);
      try {
        if (graph) return await graph(x);
      } catch (e) {
        if (!(e instanceof GraphError)) throw e;
      }
      await settled; // a step the interpreter could not take (or one racing the hand-over)
      if (!ort) throw failed;
      return (ort as Loaded).run(x);
    },
    release: async () => {
      released = true;
      if (ort) await ort.release();
    },
  };
  return out;
}

function session(model: ModelEntry) {
  let s = sessions.get(model.id);
  if (!s) {
    const before = creating;
    let done!: () => void;
    creating = new Promise<void>((r) => (done = r));
    const make = async (bytes: Uint8Array): Promise<Loaded> => {
      await before; // the files download in parallel; the sessions are made in order,
      await new Promise((r) => setTimeout(r, 0)); // each after a due frame of those already running
      let ort = await runtime(backend!);
      let sess: Ort.InferenceSession;
      try {
        sess = await ort.InferenceSession.create(bytes, { executionProviders: [backend!] });
      } catch (e) {
        if (backend !== 'webgpu') throw new SessionError(`${model.file}: session failed: ${(e as Error).message}`);
        post({ type: 'notice', message: `WebGPU failed for ${model.file} (${(e as Error).message}): falling back to wasm` });
        backend = 'wasm';
        ort = await runtime('wasm');
        sess = await ort.InferenceSession.create(bytes, { executionProviders: ['wasm'] });
      }
      mark(`session:${model.id}`);
      return ortLoaded(sess, stepRunner(ort, sess, model));
    };
    s = (async () => {
      let made: Promise<Loaded>;
      let early: RunStep | null = null;
      try {
        if (files++ > 0) await runtimeUp;
        const bytes = await fetchBytes(new URL(model.file, init!.modelsUrl).href, model.file);
        mark(`file:${model.id}`);
        await checkBytes(bytes, model);
        if (!runtimeSettled) early = graphRunnerOf(bytes, model);
        firstModelWay(early !== null);
        made = early ? runtimeUp.then(() => make(bytes)) : make(bytes);
      } catch (e) {
        firstModelWay(false);
        done();
        throw e;
      }
      made.then(done, done);
      if (!early) return made;
      mark(`graph:${model.id}`);
      return handOver(early, made);
    })();
    sessions.set(model.id, s);
    s.catch(() => sessions.delete(model.id));
  }
  return s;
}

/** Start loading these models (fetched in parallel, sessions made in this order). */
function preload(ids: readonly string[]): void {
  for (const id of ids) {
    const model = catalog!.models.get(id);
    if (model) void session(model).catch(() => undefined); // unknown or failing: its addGroup says why
  }
}

async function releaseSessions(): Promise<void> {
  const all = [...sessions.values()];
  sessions.clear();
  for (const s of all) await s.then((x) => x.release()).catch(() => undefined);
}

/** The catalogue with the adapted rigs of models/user/ added when that folder has a manifest
 * (absent: unchanged, silently; malformed: unchanged, with a notice naming the problem). */
async function withUserRigs(bundled: Catalog, modelsUrl: string): Promise<Catalog> {
  const url = new URL(`${USER_DIR}manifest.json`, modelsUrl).href;
  let user: unknown;
  try {
    const res = await fetch(url);
    // absent (204 from the dev and preview servers, 404 or an HTML fallback from a static host)
    if (res.status !== 200 || !(res.headers.get('content-type') ?? '').includes('json')) return bundled;
    user = await res.json();
  } catch {
    post({ type: 'notice', message: `${USER_DIR}manifest.json: not readable JSON; adapted rigs not loaded` });
    return bundled;
  }
  try {
    const { manifest, skipped } = withUserManifest(bundled.manifest, user);
    if (skipped.length) post({ type: 'notice', message: `${USER_DIR}manifest.json: ${skipped.join(', ')} left out (the bundled manifest has that name)` });
    return parseManifest(manifest, `manifest.json + ${USER_DIR}manifest.json`);
  } catch (e) {
    post({ type: 'notice', message: `${(e as Error).message}; adapted rigs not loaded` });
    return bundled;
  }
}

async function doInit(r: InitRequest): Promise<Replies['init']> {
  init = r;
  mark('init');
  // The backend is chosen, and its onnxruntime-web build (ort.ts: its .mjs, its wasm compiled,
  // its threads started by a trivial session) starts loading, while the manifest downloads:
  // the runtime is the first pose's long pole, the manifest only says which models to fetch.
  // A failure of the runtime shows at the first model. The model files after the first wait
  // for it (runtimeUp).
  files = 0;
  const chosen = chooseBackend(r.backend);
  // set now, not once the backend is chosen: a model file asked for before that must wait too
  runtimeSettled = false;
  const way = r.graphFirst === false ? Promise.resolve(false) : new Promise<boolean>((res) => (firstModelWay = res));
  runtimeUp = chosen.then(async (b) => {
    const ort = await runtime(b);
    if (r.graphFirst !== false) {
      const wasm = prefetchWasm(ort, buildOf(b), r.ortUrl);
      if (await way) await Promise.race([firstFrame, sleep(GRAPH_GRACE_MS)]);
      await wasm;
    }
    await warmUp(ort, b);
  }).then(() => void mark('runtime-up'), () => undefined).then(() => void (runtimeSettled = true));
  const url = new URL('manifest.json', r.modelsUrl).href;
  const res = await fetch(url);
  if (!res.ok) throw new Error(`${url}: HTTP ${res.status}`);
  catalog = parseManifestText(await res.text(), 'manifest.json');
  catalog = await withUserRigs(catalog, r.modelsUrl);
  backend = await chosen;
  if (r.preload === 'default') preload(catalog.manifest.default_view);
  return { backend, manifest: catalog.manifest };
}

function openEvent(g: Group, i: number, h: number) {
  const k = 2 * i + h;
  if (g.pending[k] && !g.reached[k]) events++; // the previous target was never touched
  g.pending[k] = 1;
  g.reached[k] = 0;
}

function setHand(g: Group, i: number, h: 0 | 1, p: ArrayLike<number> | null) {
  if (p) {
    g.rollout.setHandTarget(i, h, p);
    openEvent(g, i, h);
  } else {
    g.rollout.homeHand(i, h);
    const k = 2 * i + h;
    if (g.pending[k] && !g.reached[k]) events++;
    g.pending[k] = 0;
  }
}

const NO_DATA = new Float32Array(0); // a group's `out` before its first frame

async function addGroup(id: string, modelId: string, count: number) {
  if (!catalog) throw new Error('not initialised');
  const model = catalog.models.get(modelId);
  if (!model) throw new Error(`unknown model ${modelId}; the manifest has ${[...catalog.models.keys()].join(', ')}`);
  await session(model);
  const { entry: rig, rig: skeleton } = catalog.rigs.get(model.rig)!;
  const layout = catalog.layouts.get(model.id)!;
  const autoplay = Array.from({ length: count }, (_, i) => new Autoplay(rig.reach, model.fps, autoplaySeed + 7919 * i));
  const rollout = new Rollout(model, layout, rig, count);
  const drawn = new DrawnHands(skeleton, layout, rig.key, count);
  drawn.update(rollout.pose);
  const shape = { count, poseWidth: rollout.poseWidth, controlWidth: rollout.controlWidth, experts: rollout.experts };
  const frameOf = frameLayout(shape);
  const g: Group = {
    id, model, rollout, drawn, contact: new Uint8Array(2 * count),
    reached: new Uint8Array(2 * count), pending: new Uint8Array(2 * count), autoplay, spawns: [], pool: [], held: false, failed: null,
    faultAt: Infinity, autoplayOn,
    radius: rig.reach.contact_radius, out: { group: id, ...shape, data: NO_DATA }, frame: frameOf,
  };
  g.spawns = Array.from({ length: count }, (_, i): Spawn => (h, p) => setHand(g, i, h, p));
  setGroup(g);
  return { group: id, model: modelId, rig: model.rig, count };
}

/** groups changed: the list the frame loops index, and the frame message's group entries */
function setGroup(g: Group | null, remove?: string) {
  if (g) groups.set(g.id, g);
  if (remove !== undefined) groups.delete(remove);
  groupList = [...groups.values()];
  frameGroups.length = transfer.length = groupList.length;
  for (let k = 0; k < groupList.length; k++) frameGroups[k] = groupList[k].out;
}

function percentile(sorted: Float64Array, q: number): number {
  return sorted.length ? sorted[Math.min(sorted.length - 1, Math.floor(q * sorted.length))] : 0;
}

const sortScratch = new Float64Array(stepMs.length);
let sortedAt = -1; // stepCount when frameStats' percentiles were last computed
/** the stats that go out with frames: one object, updated in place (postMessage copies it) */
const frameStats: Stats = {
  backend: null, build: null, msPerStep: { p50: 0, p95: 0 }, framesStepped: 0, contactAccuracy: null, groups: 0, characters: 0, sessions: 0, graphSteps: 0,
};

/** p50 and p95 of the last stepMs.length step times, into out. */
function percentiles(out: Stats['msPerStep']): void {
  const n = Math.min(stepCount, stepMs.length);
  const s = sortScratch.subarray(0, n);
  s.set(stepMs.subarray(0, n));
  s.sort();
  out.p50 = percentile(s, 0.5);
  out.p95 = percentile(s, 0.95);
}

/** Everything but the percentiles, into out. */
function counters(out: Stats): Stats {
  let chars = 0;
  for (let k = 0; k < groupList.length; k++) chars += groupList[k].rollout.batch;
  out.backend = backend;
  out.build = build;
  out.framesStepped = frame;
  out.contactAccuracy = events > 0 ? hits / events : null;
  out.groups = groups.size;
  out.characters = chars;
  out.sessions = sessions.size;
  out.graphSteps = graphSteps;
  return out;
}

/** The stats of a frame message: counters now, percentiles re-sorted every STATS_EVERY frames. */
function frameStatsNow(): Stats {
  if (sortedAt < 0 || stepCount - sortedAt >= STATS_EVERY) {
    percentiles(frameStats.msPerStep);
    sortedAt = stepCount;
  }
  return counters(frameStats);
}

/** Stats as a stats request gets them: a new object, sorted now. */
function stats(): Stats {
  const out = counters({ ...frameStats, msPerStep: { p50: 0, p95: 0 } });
  percentiles(out.msPerStep);
  return out;
}

async function runGroup(g: Group) {
  const s = await session(g.model);
  if (frame >= g.faultAt) throw new SessionError(`${g.model.file}: run failed: a fault from the test hook`);
  try {
    await g.rollout.step(s.run);
  } catch (e) {
    if (backend !== 'webgpu') throw e;
    post({ type: 'notice', message: `WebGPU run failed (${(e as Error).message}): falling back to wasm` });
    backend = 'wasm';
    await releaseSessions();
    await g.rollout.step((await session(g.model)).run);
  }
}

/** One simulation frame for every group, then a Frame message, unless the page is behind. */
async function stepFrame(forcePost = false): Promise<void> {
  const t0 = performance.now();
  const list = groupList; // a group added or removed meanwhile waits for the next frame
  for (let k = 0; k < list.length; k++) {
    const g = list[k];
    if (g.held || g.failed) continue;
    if (g.autoplayOn) {
      for (let i = 0; i < g.rollout.batch; i++) g.autoplay[i].tick(frame, g.spawns[i]);
    }
    try {
      await runGroup(g);
    } catch (e) { // this group stops where it is; the others go on
      g.failed = String((e as Error).message ?? e);
      post({ type: 'error', group: g.id, message: g.failed });
    }
  }
  frame++;
  const dt = performance.now() - t0;
  stepMs[stepCount++ % stepMs.length] = dt;
  detectContacts();
  // backpressure: at most two frames in flight; a page that renders slower than 60 Hz gets
  // the latest state (contacts are kept until the next frame that goes out)
  if (inFlight < 2 || forcePost) postFrame();
}

/** Contacts of the drawn hands (DrawnHands, updated here from the poses just stepped). */
function detectContacts() {
  for (let n = 0; n < groupList.length; n++) {
    const g = groupList[n];
    const r = g.rollout, radius = g.radius;
    g.drawn.update(r.pose);
    for (let i = 0; i < r.batch; i++) {
      for (let h = 0; h < 2; h++) {
        const k = 2 * i + h, inside = inContact(g.drawn.distance(i, h as 0 | 1, r.control), radius) ? 1 : 0;
        if (inside && !g.contact[k]) {
          const e = contactPool[contacts.length] ?? (contactPool[contacts.length] = { group: '', index: 0, hand: 'left', frame: 0 });
          e.group = g.id;
          e.index = i;
          e.hand = HANDS[h];
          e.frame = frame;
          contacts.push(e);
          if (g.pending[k] && !g.reached[k]) {
            g.reached[k] = 1;
            hits++;
            events++;
          }
        }
        g.contact[k] = inside;
      }
    }
  }
}

/** The frame message, one object: its groups (frameGroups, each group's `out`) are set by
 * setGroup, the rest here; postMessage copies it at once, so it is reused for the next frame. */
const frameGroups: GroupFrame[] = [];
const transfer: Transferable[] = []; // the buffers of frameGroups, in order
const frameMessage: FrameMessage = { type: 'frame', frame: 0, groups: frameGroups, contacts, stats: frameStats };

function postFrame() {
  if (!firstFrameMarked) {
    mark('first-frame');
    firstFrameMarked = true;
    firstFrameOut();
  }
  for (let k = 0; k < groupList.length; k++) {
    const g = groupList[k], r = g.rollout, lay = g.frame;
    const buf = g.pool.pop() ?? new Float32Array(lay.size); // none in the pool: the page is behind or a buffer was lost
    buf.set(r.pose, lay.pose);
    buf.set(r.control, lay.control);
    buf.set(r.gating, lay.gating);
    for (let i = 0; i < r.batch; i++) {
      for (let h = 0; h < 2; h++) buf[lay.dist + 2 * i + h] = g.drawn.distance(i, h as 0 | 1, r.control);
    }
    g.out.data = buf;
    transfer[k] = buf.buffer;
  }
  frameMessage.frame = frame;
  frameStatsNow();
  post(frameMessage, transfer);
  contacts.length = 0;
  inFlight++;
}

/** Serialise everything that touches the rollouts (frames, requests) through one chain. */
const settled = () => undefined;
function serial<T>(fn: () => Promise<T> | T): Promise<T> {
  const p = busy.then(fn);
  busy = p.then(settled, settled);
  return p;
}

let ticking = false; // a batch of frames is queued or running
let todo = 0; // frames of that batch

// the tick's steps, made once (not closures per tick)
const runDue = async () => {
  for (let k = 0; k < todo && playing; k++) await stepFrame();
};
const onTickError = (e: unknown) => { // not one group's fault (those stepFrame keeps to their group): stop, say why once
  playing = false;
  post({ type: 'error', message: `simulation paused: ${String((e as Error).message ?? e)}` });
};
const onTickDone = () => {
  ticking = false;
  const behind = Math.floor(((performance.now() - clockStart) / 1000) * fps() * speed) - clockFrames;
  if (behind > 8) restartClock();
};

function tick() {
  if (playing && !ticking && groupList.length && catalog) {
    const due = Math.floor(((performance.now() - clockStart) / 1000) * fps() * speed);
    // at most 4 frames per tick, and nothing new until they are done: a slow machine (or a
    // software WebGPU adapter) runs in slow motion instead of queueing a backlog that would
    // hold up every request behind it
    todo = Math.min(4, due - clockFrames);
    if (todo > 0) {
      ticking = true;
      clockFrames += todo;
      serial(runDue).catch(onTickError).finally(onTickDone);
    }
  }
  setTimeout(tick, 4);
}

function restartClock() {
  clockStart = performance.now();
  clockFrames = 0;
}

/** One handler per request type, each typed by its reply (Replies). */
const handlers: { [T in RequestType]: (r: RequestOf<T>) => Promise<Replies[T]> | Replies[T] } = {
  init: doInit,
  addGroup: (r) => addGroup(r.group, r.model, r.count),
  preload: (r) => {
    if (!catalog) throw new Error('not initialised');
    preload(r.models);
    return null;
  },
  removeGroup: async (r) => {
    setGroup(null, r.group);
    // sessions no group uses any more are released
    for (const [id, s] of sessions) {
      if (![...groups.values()].some((g) => g.model.id === id)) {
        sessions.delete(id);
        await s.then((x) => x.release()).catch(() => undefined);
      }
    }
    return { groups: groups.size, sessions: sessions.size };
  },
  setTarget: (r) => {
    const g = groups.get(r.group);
    if (!g) throw new Error(`unknown group ${r.group}`);
    if (r.index < 0 || r.index >= g.rollout.batch) throw new Error(`${r.group}: no character ${r.index}`);
    setHand(g, r.index, r.hand === 'left' ? 0 : 1, r.position);
    return null;
  },
  reset: (r) => {
    for (const g of groups.values()) {
      if (r.group && g.id !== r.group) continue;
      for (let i = 0; i < g.rollout.batch; i++) g.rollout.reset(i);
      g.drawn.update(g.rollout.pose);
      g.contact.fill(0);
      g.pending.fill(0);
      g.reached.fill(0);
    }
    return null;
  },
  play: (r) => {
    playing = r.playing;
    restartClock();
    return null;
  },
  step: async (r) => {
    for (let k = 0; k < r.frames; k++) await stepFrame(k === r.frames - 1);
    return { frame };
  },
  speed: (r) => {
    speed = r.speed;
    restartClock();
    return null;
  },
  autoplay: (r) => {
    if (r.group) {
      const g = groups.get(r.group);
      if (!g) throw new Error(`unknown group ${r.group}`);
      g.autoplayOn = r.on;
    } else {
      autoplayOn = r.on;
      for (const g of groups.values()) g.autoplayOn = r.on;
    }
    if (r.seed !== undefined) {
      autoplaySeed = r.seed;
      for (const g of groups.values()) {
        const rig = catalog!.rigs.get(g.model.rig)!.entry;
        g.autoplay = g.autoplay.map((_, i) => new Autoplay(rig.reach, g.model.fps, r.seed! + 7919 * i)); // spawns stay: they name the group and index
      }
    }
    return null;
  },
  backend: async (r) => {
    const next = await chooseBackend(r.backend);
    if (next !== backend) {
      backend = next;
      await releaseSessions();
      for (const g of groups.values()) await session(g.model);
    }
    return { backend: next };
  },
  stats: () => stats(),
  hold: (r) => {
    const g = groups.get(r.group);
    if (g) g.held = r.held;
    return null;
  },
  fault: (r) => {
    if (!init?.faults) throw new Error('fault is a test hook: init with faults: true (the demo page\'s ?faults=1)');
    const hit = [...groups.values()].filter((g) => g.model.id === r.model);
    if (!hit.length) throw new Error(`no group runs ${r.model}`);
    for (const g of hit) g.faultAt = frame + r.after;
    return null;
  },
};

async function handle<T extends RequestType>(type: T, r: RequestOf<T>): Promise<Replies[T]> {
  return handlers[type](r);
}

self.onmessage = (e: MessageEvent) => {
  const msg = e.data;
  if (msg?.type === 'recycle') {
    inFlight = Math.max(0, inFlight - 1);
    const buffers = msg.buffers as Float32Array[];
    for (let n = 0; n < buffers.length; n++) {
      const b = buffers[n];
      for (let k = 0; k < groupList.length; k++) {
        const g = groupList[k];
        if (g.pool.length < 3 && b.length === g.frame.size) {
          g.pool.push(b);
          break;
        }
      }
    }
    return;
  }
  const bad = checkRequest(msg);
  if (bad) {
    post({ type: 'reply', id: typeof msg?.id === 'number' ? msg.id : -1, ok: false, error: bad });
    return;
  }
  const r = msg as Request;
  // Requests are handled in order. An addGroup first waits for its model outside the frame
  // chain: the characters already added keep stepping while the later models still load.
  const model = r.type === 'addGroup' ? catalog?.models.get(r.model) : undefined;
  const loaded = model ? session(model).catch(settled) : null;
  const handled = requests.then(() => loaded).then(() => serial(() => handle(r.type, r)));
  requests = handled.then(settled, settled);
  handled.then(
    (result) => post({ type: 'reply', id: r.id, ok: true, result }),
    (err) => post({ type: 'reply', id: r.id, ok: false, error: String((err as Error).message ?? err) }),
  );
};

restartClock();
tick();
