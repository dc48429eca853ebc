/**
 * The worker's start-up order (docs/runtime.md, Startup), with the real simulation worker run in
 * this process (onnxruntime-web, wasm) and the model files served from public/models/ by a fetch
 * stub that can hold a file back:
 * - an init with `preload: 'default'` fetches the default view's models in its order before the
 *   page asks for any model: the first at once, the others once the runtime is up (its wasm
 *   downloads alone beside the first model; ort.ts's warmUp is held back here to show it);
 * - a model that is still downloading holds back neither the frames of the characters already
 *   added nor their requests' replies; its own addGroup answers once it is in.
 */
import { readFileSync } from 'node:fs';
import { join } from 'node:path';
import { fileURLToPath } from 'node:url';
import { afterAll, beforeAll, describe, expect, it, vi } from 'vitest';
import { parseManifest } from '../web/core/manifest';
import type { SimClient as Client } from '../web/runtime/client';
import type { FrameMessage } from '../web/runtime/protocol';
import { inProcessClient, workerSelf } from './inprocess';

let runtimeUp!: () => void; // releases the worker's warmUp: the runtime is up
const runtimeHeld = new Promise<void>((r) => (runtimeUp = r));
vi.mock('../web/runtime/ort', async (importOriginal) => {
  const ort = await importOriginal<typeof import('../web/runtime/ort')>();
  return { ...ort, warmUp: async (...a: Parameters<typeof ort.warmUp>) => { await runtimeHeld; return ort.warmUp(...a); } };
});

const ROOT = fileURLToPath(new URL('..', import.meta.url));
const MODELS = join(ROOT, 'public', 'models');
const MODELS_URL = 'http://models.test/';
const catalog = parseManifest(JSON.parse(readFileSync(join(MODELS, 'manifest.json'), 'utf8')), 'manifest.json');
const defaults = catalog.manifest.default_view;
const fileOf = (id: string) => catalog.models.get(id)!.file;
/** a shipped model outside the default view: the one held back */
const later = [...catalog.models.keys()].find((id) => !defaults.includes(id))!;

const realFetch = globalThis.fetch;
const fetched: string[] = []; // model files asked for, in order
const held = new Map<string, () => void>(); // file -> release
let client: Client;
const sleep = (ms: number) => new Promise((r) => setTimeout(r, ms));

beforeAll(async () => {
  vi.stubGlobal('self', workerSelf);
  vi.stubGlobal('fetch', async (url: string | URL, init?: RequestInit) => {
    const u = String(url);
    if (!u.startsWith(MODELS_URL)) return realFetch(url, init);
    const file = u.slice(MODELS_URL.length);
    if (file.endsWith('.onnx')) fetched.push(file);
    if (file === fileOf(later)) await new Promise<void>((release) => held.set(file, release));
    return new Response(readFileSync(join(MODELS, file)));
  });
  client = await inProcessClient();
}, 60_000);

afterAll(async () => {
  runtimeUp();
  for (const release of held.values()) release();
  // the worker's loop runs on in this process: stop it before its `self` goes
  for (const group of ['first', 'slow']) await client?.request({ type: 'removeGroup', group }).catch(() => undefined);
  await client?.request({ type: 'play', playing: false }).catch(() => undefined);
  vi.unstubAllGlobals();
});

describe('worker start-up', () => {
  it("init with preload 'default' fetches the default view's first model at once, the others once the runtime is up", async () => {
    await client.request({ type: 'init', modelsUrl: MODELS_URL, ortUrl: '', backend: 'wasm', threads: 1, preload: 'default' });
    expect(defaults.length).toBeGreaterThan(1);
    await expect.poll(() => fetched.slice(), { timeout: 10_000 }).toEqual([fileOf(defaults[0])]);
    await sleep(500);
    expect(fetched, 'nothing else downloads beside the runtime').toEqual([fileOf(defaults[0])]);
    runtimeUp();
    await expect.poll(() => fetched.slice(), { timeout: 10_000 }).toEqual(defaults.map(fileOf));
  }, 60_000);

  it('a model still downloading holds back neither the running characters\' frames nor other replies', async () => {
    await client.request({ type: 'addGroup', group: 'first', model: defaults[0], count: 1 });
    const frames: string[][] = [];
    const off = client.on('frame', (m: FrameMessage) => frames.push(m.groups.map((g) => g.group)));
    let answered = false;
    const slow = client.request({ type: 'addGroup', group: 'slow', model: later, count: 1 }).then((r) => {
      answered = true;
      return r;
    });
    await expect.poll(() => held.has(fileOf(later)), { timeout: 10_000 }).toBe(true); // its file is on its way
    frames.length = 0;
    await sleep(600);
    expect(answered, 'its addGroup waits for its file').toBe(false);
    expect(frames.length, 'frames of the character already added, while the later model downloads').toBeGreaterThan(5);
    expect(frames.every((g) => g.join() === 'first')).toBe(true);
    held.get(fileOf(later))!();
    expect(await slow).toMatchObject({ group: 'slow', model: later, count: 1 });
    frames.length = 0;
    await expect.poll(() => frames.at(-1)?.join(), { timeout: 10_000 }).toBe('first,slow');
    off();
  }, 60_000);
});
