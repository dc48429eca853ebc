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
import { SimClient } from '../web/runtime/client';

vi.mock('../web/render/scene', async (importActual) => {
  const actual = await importActual<typeof import('../web/render/scene')>();
  return {
    ...actual,
    createStage: () => ({
      scene: new Scene(), onFrame: () => () => undefined, start() {}, stop() {}, dispose() {}, frame() {},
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

  postMessage(m: Message): void {
    this.sent.push(m);
    if (m.type === 'recycle') return;
    const result = m.type === 'init' ? { backend: 'wasm', manifest } : null;
    queueMicrotask(() => this.onmessage?.({ data: { type: 'reply', id: m.id, ok: true, result } }));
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
