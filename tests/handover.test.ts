/**
 * The first frames on the graph interpreter, then onnxruntime (worker.ts handOver), with the real
 * simulation worker in this process and onnxruntime's start held back (as startup.test.ts does):
 * a character added before the runtime is up steps at once on web/runtime/graph.ts; once the
 * runtime is up its onnxruntime session takes over between two frames; and the poses of the
 * whole run equal a run on onnxruntime alone (the same targets and frames) within 1e-4 m.
 */
import { readFileSync } from 'node:fs';
import { join } from 'node:path';
import * as ort from 'onnxruntime-web';
import { afterAll, beforeAll, describe, expect, it, vi } from 'vitest';
import { Rollout } from '../web/core/rollout';
import type { SimClient as Client } from '../web/runtime/client';
import { frameLayout, type FrameMessage, type Stats } from '../web/runtime/protocol';
import { stepRunner } from '../web/runtime/session';
import { inProcessClient, serveModels } from './inprocess';
import { catalog, maxAbsDiff, MODELS } from './reference';

let runtimeUp!: () => void; // releases the worker's warmUp: the runtime is up
const runtimeHeld = new Promise<void>((r) => (runtimeUp = r));
vi.mock('../web/runtime/ort', async (importOriginal) => {
  const o = await importOriginal<typeof import('../web/runtime/ort')>();
  return { ...o, warmUp: async (...a: Parameters<typeof o.warmUp>) => { await runtimeHeld; return o.warmUp(...a); } };
});

const MODELS_URL = 'http://models.test/';
const model = catalog.models.get(catalog.manifest.default_view[0])!;
let client: Client;

beforeAll(async () => {
  serveModels(MODELS_URL, MODELS, vi.stubGlobal);
  client = await inProcessClient();
}, 60_000);

afterAll(async () => {
  runtimeUp();
  await client?.request({ type: 'removeGroup', group: 'g' }).catch(() => undefined);
  await client?.request({ type: 'play', playing: false }).catch(() => undefined);
  vi.unstubAllGlobals();
});

describe('the first frames on the graph interpreter', () => {
  it('step before the runtime is up, hand over to onnxruntime unseen', async () => {
    const count = 2;
    await client.request({ type: 'init', modelsUrl: MODELS_URL, ortUrl: '', backend: 'wasm', threads: 1, preload: 'default' });
    await client.request({ type: 'play', playing: false });
    await client.request({ type: 'addGroup', group: 'g', model: model.id, count }); // the runtime is still held
    const rig = catalog.rigs.get(model.rig)!.entry;
    const target: [number, number, number] = [rig.home.targets[0] + 0.25, rig.home.targets[1] + 0.2, rig.home.targets[2] + 0.3];
    await client.request({ type: 'setTarget', group: 'g', index: 0, hand: 'left', position: target });

    let last: { frame: number; pose: Float32Array; poseWidth: number } | null = null;
    const off = client.on('frame', (m: FrameMessage) => { // the buffer goes back to the worker: copy
      const g = m.groups[0], lay = frameLayout(g);
      last = { frame: m.frame, pose: g.data.slice(lay.pose, lay.pose + g.count * g.poseWidth), poseWidth: g.poseWidth };
    });
    const stats = () => client.request({ type: 'stats' }) as Promise<Stats>;
    const step = (n: number) => client.request({ type: 'step', frames: n });
    await step(30);
    const early = await stats();
    expect(early.graphSteps, 'every frame so far on the graph interpreter').toBe(30 * count);

    runtimeUp();
    let frames = 30;
    for (let before = early.graphSteps; ; before = (await stats()).graphSteps) {
      await new Promise((r) => setTimeout(r, 20)); // this process's messages are microtasks: let timers run
      await step(1);
      frames++;
      if ((await stats()).graphSteps === before) break; // this frame ran on onnxruntime
      expect(frames, 'onnxruntime takes over').toBeLessThan(1000);
    }
    await step(30);
    frames += 30;
    const after = await stats();
    expect(after.build).toBe('plain');
    expect(after.graphSteps, 'nothing more on the graph interpreter').toBe((frames - 31) * count);
    await expect.poll(() => last?.frame, { timeout: 10_000 }).toBe(frames);
    off();

    // the same run on onnxruntime alone
    ort.env.wasm.numThreads = 1;
    const session = await ort.InferenceSession.create(readFileSync(join(MODELS, model.file)), { executionProviders: ['wasm'] });
    const roll = new Rollout(model, catalog.layouts.get(model.id)!, rig, count);
    roll.setHandTarget(0, 0, target);
    const run = stepRunner(ort, session, model);
    for (let t = 0; t < frames; t++) await roll.step(run);
    const g = last!;
    const err = maxAbsDiff(g.pose, roll.pose);
    expect(err, `pose after ${frames} frames: max difference ${err.toExponential(2)}`).toBeLessThanOrEqual(1e-4);
    expect(maxAbsDiff(roll.pose.subarray(0, g.poseWidth), roll.pose.subarray(g.poseWidth)), 'the target moved character 0').toBeGreaterThan(0.01);
  }, 120_000);
});
