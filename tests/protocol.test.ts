/** The worker protocol's request checks and frame layout, and the seeded autoplay. */
import { describe, expect, expectTypeOf, it } from 'vitest';
import { Autoplay, offgridPoint, rng, spawnPoint } from '../web/core/autoplay';
import { SimClient } from '../web/runtime/client';
import { checkRequest, frameLayout, MAX_STEP, MAX_TARGET_M, type Backend, type Replies, type Stats } from '../web/runtime/protocol';

describe('checkRequest', () => {
  it('accepts well-formed requests', () => {
    expect(checkRequest({ id: 1, type: 'init', modelsUrl: 'http://x/models/', ortUrl: '', backend: 'auto', threads: 1 })).toBeNull();
    expect(checkRequest({ id: 2, type: 'addGroup', group: 'g', model: 'R1-fe-moe-E1', count: 3 })).toBeNull();
    expect(checkRequest({ id: 3, type: 'setTarget', group: 'g', index: 0, hand: 'left', position: [0, 1, 0.5] })).toBeNull();
    expect(checkRequest({ id: 4, type: 'setTarget', group: 'g', index: 0, hand: 'right', position: null })).toBeNull();
    expect(checkRequest({ id: 5, type: 'step', frames: 0 })).toBeNull();
  });

  it('rejects malformed ones with a message naming the problem', () => {
    expect(checkRequest(null)).toMatch(/not an object/);
    expect(checkRequest({ type: 'stats' })).toMatch(/numeric id/);
    expect(checkRequest({ id: 1, type: 'nope' })).toMatch(/unknown request type "nope"/);
    expect(checkRequest({ id: 1, type: 'addGroup', group: 'g', model: 'm', count: 0 })).toMatch(/positive integer count/);
    expect(checkRequest({ id: 1, type: 'setTarget', group: 'g', index: 0, hand: 'middle', position: [0, 0, 0] })).toMatch(/hand/);
    expect(checkRequest({ id: 1, type: 'setTarget', group: 'g', index: 0, hand: 'left', position: [0, NaN, 0] })).toMatch(/position/);
    expect(checkRequest({ id: 1, type: 'speed', speed: 0 })).toMatch(/speed/);
    expect(checkRequest({ id: 1, type: 'backend', backend: 'webgl' })).toMatch(/backend/);
    expect(checkRequest({ id: 1, type: 'init', modelsUrl: '', ortUrl: '', backend: 'wasm', threads: 1, wasmBuild: 'webgl' })).toBe('init: wasmBuild must be plain|jsep');
    expect(checkRequest({ id: 1, type: 'init', modelsUrl: '', ortUrl: '', backend: 'wasm', threads: 1, wasmBuild: 'jsep' })).toBeNull();
    expect(checkRequest({ id: 1, type: 'preload', models: ['R1-fe-moe-E1', 'R2-fe-moe-E3'] })).toBeNull();
    expect(checkRequest({ id: 1, type: 'preload', models: 'R1-fe-moe-E1' })).toBe('preload needs models: an array of model ids');
    expect(checkRequest({ id: 1, type: 'preload', models: [1] })).toBe('preload needs models: an array of model ids');
  });

  it('bounds what would freeze the worker or blow up a pose: steps, targets, seeds', () => {
    expect(checkRequest({ id: 1, type: 'step', frames: MAX_STEP })).toBeNull();
    for (const frames of [-1, MAX_STEP + 1, 1e9, 1.5, NaN, '3']) {
      expect(checkRequest({ id: 1, type: 'step', frames }), String(frames)).toMatch(/step needs an integer number of frames in 0\.\.600/);
    }
    const target = (position: unknown) => checkRequest({ id: 1, type: 'setTarget', group: 'g', index: 0, hand: 'left', position });
    expect(target([MAX_TARGET_M, -MAX_TARGET_M, 0])).toBeNull();
    for (const p of [[MAX_TARGET_M + 0.01, 0, 0], [0, 1e308, 0], [0, -Infinity, 0], [0, '1', 0], [0, 0, 0, 0]]) {
      expect(target(p), JSON.stringify(p)).toMatch(/within 10 m/);
    }
    expect(checkRequest({ id: 1, type: 'autoplay', on: true, seed: 'x' })).toMatch(/integer seed/);
    expect(checkRequest({ id: 1, type: 'fault', model: 'm', after: 3 })).toBeNull();
    expect(checkRequest({ id: 1, type: 'fault', model: 'm', after: -3 })).toMatch(/fault needs/);
  });

  it('lays out a group frame without overlap', () => {
    const l = frameLayout({ count: 3, poseWidth: 372, controlWidth: 60, experts: 4 });
    expect([l.pose, l.control, l.gating, l.dist, l.size]).toEqual([0, 3 * 372, 3 * 372 + 3 * 60, 3 * 372 + 3 * 60 + 12, 3 * 372 + 3 * 60 + 12 + 6]);
  });
});

describe('SimClient early notices', () => {
  it('keeps a notice that came before any listener for the first one, after the code that added it has run', async () => {
    const worker = { onmessage: null as ((e: { data: unknown }) => void) | null, onerror: null, postMessage() {} };
    const client = new SimClient(worker as unknown as Worker);
    worker.onmessage!({ data: { type: 'notice', message: 'WebGPU is not available' } });
    // the first listener relays to listeners added just after it (a view, then the page's own)
    const got: string[] = [];
    let relay: ((m: string) => void) | null = null;
    client.on('notice', (m) => relay?.(m.message));
    relay = (m) => got.push(m);
    expect(got).toEqual([]);
    await Promise.resolve();
    expect(got).toEqual(['WebGPU is not available']);
    client.on('notice', (m) => got.push(`second ${m.message}`)); // kept for the first listener only
    await Promise.resolve();
    expect(got).toEqual(['WebGPU is not available']);
  });
});

describe('SimClient.request', () => {
  it('is typed by the reply of its request (checked by tsc) and settles by id', async () => {
    const replies: Partial<Replies> = { stats: { backend: 'wasm', build: 'plain', msPerStep: { p50: 1, p95: 2 }, framesStepped: 3,
      contactAccuracy: null, groups: 0, characters: 0, sessions: 0, graphSteps: 0 }, step: { frame: 7 }, backend: { backend: 'wasm' }, hold: null };
    const worker = {
      onmessage: null as ((e: { data: unknown }) => void) | null,
      postMessage(m: { id: number; type: keyof Replies }) {
        const reply = m.type in replies ? { ok: true, result: replies[m.type] } : { ok: false, error: `no ${m.type}` };
        queueMicrotask(() => this.onmessage?.({ data: { type: 'reply', id: m.id, ...reply } }));
      },
    };
    const client = new SimClient(worker as unknown as Worker);
    const stats = client.request({ type: 'stats' });
    const step = client.request({ type: 'step', frames: 2 });
    expectTypeOf(stats).toEqualTypeOf<Promise<Stats>>();
    expectTypeOf(step).toEqualTypeOf<Promise<{ frame: number }>>();
    expectTypeOf(client.request({ type: 'backend', backend: 'auto' })).toEqualTypeOf<Promise<{ backend: Backend }>>();
    expectTypeOf(client.request({ type: 'hold', group: 'g', held: true })).toEqualTypeOf<Promise<null>>();
    expect((await step).frame).toBe(7);
    // @ts-expect-error a stats reply has no frame
    expect((await stats).frame).toBeUndefined();
    await expect(client.request({ type: 'reset' })).rejects.toThrow('no reset');
  });

  it('settles every waiting request when the worker dies, so nothing waits forever', async () => {
    const worker = { onmessage: null, onerror: null as ((e: { message: string }) => void) | null, postMessage() {} };
    const client = new SimClient(worker as unknown as Worker);
    const pushed: string[] = [];
    client.on('error', (m) => pushed.push(m.message));
    const a = client.request({ type: 'stats' }), b = client.request({ type: 'step', frames: 1 });
    worker.onerror?.({ message: 'Uncaught SyntaxError' });
    await expect(a).rejects.toThrow('worker: Uncaught SyntaxError');
    await expect(b).rejects.toThrow('worker: Uncaught SyntaxError');
    expect(pushed).toEqual(['worker: Uncaught SyntaxError']);
  });
});

describe('autoplay', () => {
  const reach = { centre: [0, 1, 0] as [number, number, number], radii: [0.7, 0.35], height: [0.65, 1.35] as [number, number],
    levels: 5, points_per_level: 8, contact_radius: 0.1, reach_time: [0.4, 0.6] as [number, number] };

  it('places spawn points on the cylinder like the training data', () => {
    const p = [0, 0, 0];
    spawnPoint(reach, 0, 0.7, p); // level 0, straight ahead
    expect(p[0]).toBeCloseTo(0, 12);
    expect(p[1]).toBeCloseTo(0.65, 12);
    expect(p[2]).toBeCloseTo(0.7, 12);
    spawnPoint(reach, 4 * 8 + 2, 0.35, p); // top level, 90 degrees to the left (+X)
    expect(p[0]).toBeCloseTo(0.35, 12);
    expect(p[1]).toBeCloseTo(1.35, 12);
    expect(p[2]).toBeCloseTo(0, 12);
  });

  it('draws off-grid points anywhere in the reach volume, in front, and only there', () => {
    const rand = rng(7), p = [0, 0, 0];
    let minR = Infinity, maxR = 0, minY = Infinity, maxY = -Infinity, left = 0;
    for (let i = 0; i < 4000; i++) {
      offgridPoint(reach, rand, p);
      const r = Math.hypot(p[0], p[2]);
      expect(p[2], 'in front (+-90 degrees)').toBeGreaterThanOrEqual(-1e-12);
      minR = Math.min(minR, r); maxR = Math.max(maxR, r); minY = Math.min(minY, p[1]); maxY = Math.max(maxY, p[1]);
      left += Number(p[0] > 0);
    }
    expect(minR).toBeGreaterThanOrEqual(0.35); expect(minR).toBeLessThan(0.36);
    expect(maxR).toBeLessThanOrEqual(0.7); expect(maxR).toBeGreaterThan(0.69);
    expect(minY).toBeGreaterThanOrEqual(0.65); expect(minY).toBeLessThan(0.67);
    expect(maxY).toBeLessThanOrEqual(1.35); expect(maxY).toBeGreaterThan(1.33);
    expect(left / 4000).toBeGreaterThan(0.45); expect(left / 4000).toBeLessThan(0.55);
  });

  it('is reproducible from its seed, frontal, and gives the left hand the point further left', () => {
    const runOnce = (seed: number) => {
      const a = new Autoplay(reach, 60, seed);
      const log: (number[] | null)[][] = [];
      for (let f = 0; f < 600; f++) {
        const spawned: (number[] | null)[] = [];
        a.tick(f, (_h, p) => spawned.push(p ? Array.from(p) : null));
        if (spawned.length) log.push(spawned);
      }
      return log;
    };
    const a = runOnce(7), b = runOnce(7), c = runOnce(8);
    expect(a).toEqual(b);
    expect(a).not.toEqual(c);
    expect(a.length).toBeGreaterThan(2);
    for (const [l, r] of a) {
      if (!l || !r) continue;
      expect(l[0]).toBeGreaterThanOrEqual(r[0]);
      expect(l[2]).toBeGreaterThanOrEqual(-1e-9);
      expect(r[2]).toBeGreaterThanOrEqual(-1e-9);
    }
    const u = rng(1);
    const xs = Array.from({ length: 1000 }, u);
    expect(Math.min(...xs)).toBeGreaterThanOrEqual(0);
    expect(Math.max(...xs)).toBeLessThan(1);
  });
});
