/**
 * OneRigView against a scripted worker (no browser): which worker gets `init`. The stage is
 * replaced by a stub (no WebGL in Node); the rest of the view is the real code.
 */
import { readFileSync } from 'node:fs';
import { join } from 'node:path';
import { fileURLToPath } from 'node:url';
import { Scene } from 'three';
import { afterAll, describe, expect, it, vi } from 'vitest';
import { OneRigView } from '../web/app/view';
import { parseManifest } from '../web/core/manifest';
import { Rollout } from '../web/core/rollout';
import { SimClient } from '../web/runtime/client';
import { frameLayout, type FrameMessage } from '../web/runtime/protocol';
import { permutedManifest } from './permuted';

vi.mock('../web/render/scene', async (importActual) => {
  const actual = await importActual<typeof import('../web/render/scene')>();
  return {
    ...actual,
    createStage: () => ({
      scene: new Scene(), onFrame: () => () => undefined, start() {}, stop() {}, dispose() {}, frame() {}, invalidate() {},
      sun: { castShadow: true },
    }),
  };
});

const ROOT = fileURLToPath(new URL('..', import.meta.url));
const manifest = JSON.parse(readFileSync(join(ROOT, 'public', 'models', 'manifest.json'), 'utf8'));

type Message = { type: string; id?: number; [k: string]: unknown };

/** A worker that answers every request at once and remembers what it was sent. */
class ScriptedWorker {
  static made: ScriptedWorker[] = [];
  readonly sent: Message[] = [];
  onmessage: ((e: { data: unknown }) => void) | null = null;
  onerror: ((e: unknown) => void) | null = null;

  constructor() {
    ScriptedWorker.made.push(this);
  }

  /** models whose addGroup fails, as a missing or corrupt file makes it */
  readonly broken = new Set<string>();

  postMessage(m: Message): void {
    this.sent.push(m);
    if (m.type === 'recycle') return;
    const result = m.type === 'init' ? { backend: 'wasm', manifest } : null;
    const reply = m.type === 'addGroup' && this.broken.has(m.model as string)
      ? { ok: false, error: `${m.model}.onnx: HTTP 404` } : { ok: true, result };
    queueMicrotask(() => this.onmessage?.({ data: { type: 'reply', id: m.id, ...reply } }));
  }

  inits(): number {
    return this.sent.filter((m) => m.type === 'init').length;
  }

  terminate(): void {}
}

vi.stubGlobal('Worker', ScriptedWorker);
afterAll(() => {
  vi.unstubAllGlobals();
});

const container = {} as HTMLElement;
const options = { modelsUrl: 'http://test/models/', ortUrl: '', interactive: false };
const ownClient = () => new SimClient(new ScriptedWorker() as unknown as Worker);

describe('OneRigView init', () => {
  it('initialises the shared worker even when a view with its own client came first', async () => {
    const own = ownClient();
    const a = new OneRigView(container, { ...options, client: own });
    await a.ready;
    const b = new OneRigView(container, options); // the page's shared worker
    await b.ready;
    const shared = b.client.worker as unknown as ScriptedWorker;
    expect(shared).not.toBe(own.worker);
    expect((own.worker as unknown as ScriptedWorker).inits()).toBe(1);
    expect(shared.inits(), 'the shared worker was never sent init').toBe(1);
    const c = new OneRigView(container, options); // a second default view shares that init
    await c.ready;
    expect(shared.inits()).toBe(1);
    expect(c.catalog?.models.size).toBe(manifest.models.length);
    for (const v of [a, b, c]) await v.dispose();
  });

  it('initialises a client of its own once, and again for other models', async () => {
    const own = ownClient();
    const worker = own.worker as unknown as ScriptedWorker;
    const a = new OneRigView(container, { ...options, client: own });
    const b = new OneRigView(container, { ...options, client: own });
    await Promise.all([a.ready, b.ready]);
    expect(worker.inits()).toBe(1);
    const c = new OneRigView(container, { ...options, modelsUrl: 'http://test/other/', client: own });
    await c.ready;
    expect(worker.inits()).toBe(2);
    expect(worker.sent.filter((m) => m.type === 'init').map((m) => m.modelsUrl)).toEqual([options.modelsUrl, 'http://test/other/']);
    for (const v of [a, b, c]) await v.dispose();
  });
});

describe('OneRigView frames', () => {
  it('reads targets and hands by the model\'s layout (a permuted one here)', async () => {
    const id = 'R1-fe-moe-E1';
    const catalog = parseManifest(permutedManifest(id));
    const own = ownClient(), worker = own.worker as unknown as ScriptedWorker;
    const view = new OneRigView(container, { ...options, client: own, catalog });
    await view.setModels([id]);
    const model = catalog.models.get(id)!, layout = catalog.layouts.get(id)!, entry = catalog.rigs.get(model.rig)!.entry;
    const near = (got: number[][], want: ArrayLike<number>[]) => {
      got.forEach((p, i) => p.forEach((v, a) => expect(v).toBeCloseTo(want[i][a], 6)));
    };
    const hands = (pose: ArrayLike<number>) => entry.key.slice(0, 2).map((j) => Array.from(pose).slice(3 * j, 3 * j + 3));
    // before any frame: the rig's start pose and home targets (data order: pos first, target_pos first)
    near(view.handPositions('c0'), hands(entry.start.pose));
    near(view.targets('c0'), [entry.home.targets.slice(0, 3), entry.home.targets.slice(3, 6)]);
    // a frame as the worker sends it, from a rollout in the same layout
    const r = new Rollout(model, layout, entry, 1);
    const left = [0.35, 1.15, 0.45], right = [-0.25, 1.0, 0.5];
    r.setHandTarget(0, 0, left);
    r.setHandTarget(0, 1, right);
    const rootShift = [0.05, -0.1, 0.05], handShift = [0.05, 0.05, 0.08];
    for (let a = 0; a < 3; a++) {
      r.pose[layout.pose.pos.start + a] += rootShift[a]; // the root joint moved: the drawn skeleton follows
      r.pose[layout.pose.pos.start + 3 * entry.key[0] + a] += handShift[a]; // and the arm bends to the hand's own position
    }
    const shape = { count: 1, poseWidth: r.poseWidth, controlWidth: r.controlWidth, experts: r.experts };
    const lay = frameLayout(shape), data = new Float32Array(lay.size);
    data.set(r.pose, lay.pose);
    data.set(r.control, lay.control);
    const group = worker.sent.find((m) => m.type === 'addGroup')!.group as string;
    const frame: FrameMessage = {
      type: 'frame', frame: 1, groups: [{ group, ...shape, data }], contacts: [],
      stats: { backend: 'wasm', build: 'plain', msPerStep: { p50: 0, p95: 0 }, framesStepped: 1, contactAccuracy: null, groups: 1, characters: 1, sessions: 1, graphSteps: 0 },
    };
    worker.onmessage?.({ data: frame });
    near(view.targets('c0'), [left, right]);
    const [l0, r0] = hands(entry.start.pose);
    // the drawn hands: the pose's own, the left one moved, the right one where it was (the arms reach them)
    near(view.handPositions('c0'), [l0.map((v, a) => v + handShift[a]), r0]);
    near([view.pose('c0').positions[0]], [entry.start.pose.slice(0, 3).map((v, a) => v + rootShift[a])]); // the drawn root
    // a target set through the view shows at once, at the layout's place
    await view.setTarget('c0', 'right', [0.1, 1, 0.3]);
    await view.setTarget('c0', 'left', null);
    near(view.targets('c0'), [entry.home.targets.slice(0, 3), [0.1, 1, 0.3]]);
    await view.dispose();
  });
});

describe('OneRigView under faults and bad values', () => {
  it('keeps a model that fails to load, or to run, to its own characters', async () => {
    const own = ownClient(), worker = own.worker as unknown as ScriptedWorker;
    worker.broken.add('R2-fe-moe-E3');
    const view = new OneRigView(container, { ...options, client: own });
    const errors: { message: string; id?: string }[] = [];
    view.on('error', (e) => errors.push(e));
    const chars = await view.setModels(['R1-fe-moe-E1', 'R2-fe-moe-E3', 'R3-fe-moe-E3']);
    expect(chars.map((c) => c.id)).toEqual(['c0', 'c2']);
    expect(errors).toEqual([{ message: 'R2-fe-moe-E3.onnx: HTTP 404', id: 'c1' }]);
    // a run that fails: its group's characters are marked, a group of another view is not ours
    const groups = worker.sent.filter((m) => m.type === 'addGroup').map((m) => m.group as string);
    worker.onmessage?.({ data: { type: 'error', group: groups[2], message: 'R3-fe-moe-E3.onnx: run failed' } });
    worker.onmessage?.({ data: { type: 'error', group: 'v999-1-R1-fe-moe-E1', message: 'not ours' } });
    expect(errors.slice(1)).toEqual([{ message: 'R3-fe-moe-E3.onnx: run failed', id: 'c2' }]);
    expect(view.characters()).toEqual([{ id: 'c0', rig: 'R1', model: 'R1-fe-moe-E1' },
      { id: 'c2', rig: 'R3', model: 'R3-fe-moe-E3', error: 'R3-fe-moe-E3.onnx: run failed' }]);
    await view.dispose();
  });

  it('refuses bad targets, ids, hands and steps without asking the worker', async () => {
    const own = ownClient(), worker = own.worker as unknown as ScriptedWorker;
    const view = new OneRigView(container, { ...options, client: own });
    await view.setModels(['R1-fe-moe-E1']);
    const sent = worker.sent.length;
    const root = view.rootPosition('c0');
    for (const p of [[NaN, 1, 0], [0, Infinity, 0], [1e9, 1, 0], [0, 1, root[2] + 10.5], [0, 1], '0,1,0', { 0: 0, 1: 1, 2: 0, length: 3 }]) {
      await expect(view.setTarget('c0', 'left', p as never), JSON.stringify(p)).rejects.toThrow(/^target must be \[x, y, z\] in metres, within 10 m/);
    }
    await expect(view.setTarget('c9', 'left', [0, 1, 0.4])).rejects.toThrow(/^unknown character "c9"; characters are c0$/);
    await expect(view.setTarget('c0', 'middle' as never, [0, 1, 0.4])).rejects.toThrow(/^hand must be "left" or "right"/);
    for (const n of [-1, 1e9, 601, 1.5, NaN, Infinity]) {
      await expect(view.step(n), String(n)).rejects.toThrow(/^step\(n\): n must be an integer number of frames in 0\.\.600/);
    }
    expect(() => view.handPositions('c9')).toThrow(/unknown character/);
    await expect(view.placeAt(NaN, 0)).rejects.toThrow(/finite client coordinates/);
    expect(worker.sent.length, 'nothing reached the worker').toBe(sent);
    await view.setTarget('c0', 'left', [root[0] + 9.9, 1, root[2]]); // the bound itself is fine
    expect(worker.sent.at(-1)).toMatchObject({ type: 'setTarget', hand: 'left' });
    await view.dispose();
  });
});
