/**
 * The runtime in Chromium (docs/runtime.md): the first drawn pose after navigation and how the
 * default view's models arrive (in parallel, cacheable), rendering on demand, the crowd view
 * (one batched run per model, instanced drawing, the page API), and the JS heaps of the page
 * and of the simulation worker over 10,000 frames (DevTools protocol: collectGarbage, then
 * getHeapUsage, on the page and on the worker's target).
 */
import type { CDPSession, Page } from 'playwright-core';
import { describe, expect, it } from 'vitest';
import { openDemo, useSite, watch } from './browser';

/* eslint-disable @typescript-eslint/no-explicit-any */
type Vec3 = [number, number, number];
const site = useSite('/');
const sleep = (ms: number) => new Promise((r) => setTimeout(r, ms));

/** A page of the site's browser for one test, closed however the test ends (a page left
 * playing would slow every test after it). */
async function withPage(viewport: { width: number; height: number }, body: (page: Page) => Promise<void>): Promise<void> {
  const page = await site.browser.newPage({ viewport });
  try {
    await body(page);
  } finally {
    await page.close();
  }
}

describe('first frame and model loading', () => {
  it('draws the default view\'s first pose, its models fetched (the first beside the runtime, then the others in parallel) with cache validators; draws nothing while paused and still', async () => {
    await withPage({ width: 640, height: 360 }, async (page) => {
    const problems = watch(page);
    const models: { file: string; start: number; end: number; sent: number; encoding: string; cache: string; etag: string }[] = [];
    const t0 = Date.now();
    page.on('requestfinished', async (r) => {
      const m = /\/models\/([\w.-]+\.onnx)$/.exec(r.url());
      if (!m) return;
      const res = await r.response();
      const t = r.timing(); // ms, startTime absolute; the rest relative to it
      models.push({ file: m[1], start: t.startTime, end: t.startTime + t.responseEnd, sent: (await r.sizes()).responseBodySize,
        encoding: res?.headers()['content-encoding'] ?? 'identity',
        cache: res?.headers()['cache-control'] ?? '', etag: res?.headers().etag ?? '' });
    });
    await page.goto(`${site.url}?backend=wasm`);
    await page.waitForFunction(() => (window as any).oneRig?.view?.firstPoseAt != null, null, { timeout: 60_000 });
    const [first, frameIn, quality] = await page.evaluate(() => [(window as any).oneRig.view.firstPoseAt, (window as any).oneRig.view.firstFrameAt, (window as any).oneRig.view.stage.quality] as [number, number, string]);
    const manifest = await page.evaluate(() => (window as any).oneRig.view.catalog.manifest);
    const want = manifest.default_view.map((id: string) => manifest.models.find((m: any) => m.id === id));
    await expect.poll(() => models.length, { timeout: 10_000 }).toBe(want.length);
    // the first character's model downloads beside the runtime's wasm; the others together once
    // the runtime is up (worker.ts, runtimeUp)
    const firstFile = want[0].file, rest = models.filter((m) => m.file !== firstFile);
    models.sort((a, b) => a.file.localeCompare(b.file));
    const total = want.reduce((a: number, m: any) => a + m.bytes, 0), sent = models.reduce((a, m) => a + m.sent, 0);
    const parallel = Math.max(...rest.map((m) => m.start)) < Math.min(...rest.map((m) => m.end));
    console.log(`first drawn pose ${first.toFixed(0)} ms after navigation (the worker's first frame arrived at ${frameIn.toFixed(0)} ms, `
      + `then ${(first - frameIn).toFixed(0)} ms to the next animation frame; wall ${Date.now() - t0} ms to see it here; drawing quality ${quality}); `
      + `the default view loads ${models.length} models, ${(total / 1e6).toFixed(2)} MB (${(sent / 1e6).toFixed(2)} MB sent, ${models[0].encoding}), `
      + `the first beside the runtime, the other ${rest.length} ${parallel ? 'in parallel' : 'one after another'} once it is up; `
      + `Cache-Control "${models[0].cache}", ETag ${models[0].etag ? 'yes' : 'no'}`);
    expect(models.map((m) => m.file)).toEqual(want.map((m: any) => m.file).sort()); // each once (the worker checks size and sha256)
    expect(parallel, 'every model after the first requested before any of them is in').toBe(true);
    for (const m of models) expect([m.cache, m.etag !== ''], m.file).toEqual(['no-cache', true]); // kept, revalidated on reload
    expect(first, 'first drawn pose (ms after navigation; 2 s is the aim on an unloaded machine)').toBeLessThan(20_000);
    expect(frameIn, 'the first frame arrives before its pose is drawn').toBeLessThanOrEqual(first);
    expect(quality, 'software WebGL (SwiftShader, this browser\'s) draws light').toBe('light');

    // on demand: paused and untouched, nothing is drawn; a new target draws it again; playing draws.
    // First the whole view is loaded (the first pose can come while later models, the robot's
    // mesh and the camera's framing still arrive, each of which draws a frame)
    await page.evaluate(() => (window as any).oneRig.ready);
    const drawn = (ms: number) => page.evaluate(async (t) => {
      const st = (window as any).oneRig.view.stage, n = st.rendered;
      await new Promise((r) => setTimeout(r, t));
      return st.rendered - n;
    }, ms);
    await page.evaluate(() => (window as any).oneRig.pause());
    // the frames still in flight, the camera's damping and the late loads settle: on a loaded
    // machine that takes longer than on an idle one, so the page must reach 1.5 s without a
    // drawn frame within 20 s; a page that keeps drawing (every frame or every second) never does
    const quietBy = Date.now() + 20_000;
    while ((await drawn(1500)) > 0) expect(Date.now(), 'a paused, untouched page reaches 1.5 s without drawing within 20 s').toBeLessThan(quietBy);
    const [dx, dy] = await page.evaluate(() => { // a click on the page (the pointer moves over it)
      const r = (window as any).oneRig, [x, y, z] = r.view.rootPosition('c0');
      return r.screenOf([x + 0.2, y + 1.2, z + 0.4]);
    });
    const moved = page.evaluate(() => new Promise<number>((resolve) => {
      const st = (window as any).oneRig.view.stage, n = st.rendered;
      setTimeout(() => resolve(st.rendered - n), 1500);
    }));
    await page.mouse.click(dx, dy);
    expect(await moved, 'frames drawn after a click that places a target').toBeGreaterThan(0);
    await page.evaluate(() => (window as any).oneRig.resume());
    expect(await drawn(1500), 'frames drawn in 1.5 s, playing').toBeGreaterThan(0);
    expect(problems).toEqual([]);
    });
  });

  // The first load of a just-started browser (the test above) also pays for the browser's own
  // start (its GPU process, the first shader programs): three first visits in a running browser,
  // each a new context with nothing cached, are what a user's visit is
  it('prints the first drawn pose of three first visits; their first frames step on the graph interpreter, then onnxruntime', async () => {
    const pose: number[] = [], frame: number[] = [];
    // the page's start-up marks (app/sim.ts pageMark), in the order it reaches them
    const MARKS = ['main', 'view', 'stage', 'init', 'request'];
    const marks: number[][] = [];
    for (let i = 0; i < 3; i++) {
      const ctx = await site.browser.newContext({ viewport: { width: 640, height: 360 } });
      try {
        const page = await ctx.newPage();
        const problems = watch(page);
        await page.goto(`${site.url}?backend=wasm`);
        await page.waitForFunction(() => (window as any).oneRig?.view?.firstPoseAt != null, null, { timeout: 60_000 });
        const [p, f] = await page.evaluate(() => [(window as any).oneRig.view.firstPoseAt, (window as any).oneRig.view.firstFrameAt] as [number, number]);
        pose.push(p);
        frame.push(f);
        const m = await page.evaluate((names) => names.map((n) => performance.getEntriesByName(`onerig:page:${n}`, 'mark')[0]?.startTime ?? NaN), MARKS);
        expect(m.every((t, k) => t > 0 && (k === 0 || t >= m[k - 1])) && m[m.length - 1] <= p,
          `the page's marks ${MARKS.join(' < ')} <= the first pose: ${m.map((t) => t.toFixed(0)).join(', ')}; ${p.toFixed(0)}`).toBe(true);
        marks.push(m);
        await page.evaluate(() => (window as any).oneRig.ready);
        const early = await page.evaluate(() => (window as any).oneRig.stats());
        expect(early.graphSteps, 'the first frames stepped on the graph interpreter').toBeGreaterThan(0);
        // once onnxruntime is up, every character steps on it: the interpreter's count stops
        await expect.poll(async () => {
          const a = (await page.evaluate(() => (window as any).oneRig.stats())).graphSteps;
          await page.evaluate(() => (window as any).oneRig.step(10));
          return (await page.evaluate(() => (window as any).oneRig.stats())).graphSteps - a;
        }, { timeout: 30_000 }).toBe(0);
        expect(problems).toEqual([]);
      } finally {
        await ctx.close();
      }
    }
    const med = (xs: number[]) => [...xs].sort((a, b) => a - b)[1];
    console.log(`first drawn pose of three first visits: ${pose.map((x) => x.toFixed(0)).join(', ')} ms after navigation, median ${med(pose).toFixed(0)} `
      + `(the worker's first frame ${frame.map((x) => x.toFixed(0)).join(', ')} ms, median ${med(frame).toFixed(0)}; in the page, medians: `
      + `${MARKS.map((n, k) => `${n} ${med(marks.map((m) => m[k])).toFixed(0)}`).join(', ')} ms)`);
    for (const p of pose) expect(p, 'first drawn pose (ms after navigation; 2 s is the aim on an unloaded machine)').toBeLessThan(20_000);
  });
});

describe('the crowd view', () => {
  it('?view=crowd&n=32: the default view\'s six rigs on a grid, one batched run per model, instanced drawing, window.oneRig works', async () => {
    await withPage({ width: 480, height: 270 }, async (page) => { // small: software drawing of a crowd is slow
    const problems = watch(page);
    await openDemo(page, `${site.url}?view=crowd&n=32&backend=wasm&paused=1`);
    const info = await page.evaluate(async () => {
      const r = (window as any).oneRig;
      const chars = r.characters();
      const roots = chars.map((c: any) => r.view.rootPosition(c.id));
      const before = chars.map((c: any) => r.handPositions(c.id));
      await r.step(120); // autoplay is on: each character reaches for its own targets
      const after = chars.map((c: any) => r.handPositions(c.id));
      const targets = chars.map((c: any) => r.targets(c.id));
      return { chars, roots, before, after, targets, stats: await r.stats(), search: location.search,
        calls: r.view.stage.renderer.info.render.calls };
    });
    const { chars, stats } = info;
    expect(chars.length).toBe(32);
    expect(info.search).toBe('?view=crowd&n=32');
    const rigs = [...new Set(chars.map((c: any) => c.rig))].sort();
    expect(rigs).toEqual(['R1', 'R2', 'R3', 'R4', 'R5', 'robot']);
    // one group (one batched session run per frame) per model, all 32 stepped
    expect([stats.groups, stats.sessions, stats.characters]).toEqual([6, 6, 32]);
    expect(new Set(info.roots.map((p: Vec3) => `${p[0].toFixed(2)},${p[2].toFixed(2)}`)).size, 'every character on its own spot').toBe(32);
    const dist = (a: Vec3, b: Vec3) => Math.hypot(a[0] - b[0], a[1] - b[1], a[2] - b[2]);
    const movedHands = info.after.filter((h: Vec3[], i: number) => Math.max(dist(h[0], info.before[i][0]), dist(h[1], info.before[i][1])) > 0.02).length;
    console.log(`crowd of 32: ${movedHands} characters moved a hand in 120 frames; ${info.calls} draw calls; step p50 ${stats.msPerStep.p50.toFixed(2)} ms`);
    expect(movedHands, 'characters whose hands moved (autoplay)').toBeGreaterThanOrEqual(24);
    // hands are reported next to their own character, targets differ between characters
    info.after.forEach((h: Vec3[], i: number) => {
      for (const p of h) expect(Math.hypot(p[0] - info.roots[i][0], p[2] - info.roots[i][2]), chars[i].id).toBeLessThan(1.5);
    });
    expect(new Set(info.targets.map((t: Vec3[]) => t[0].map((v) => v.toFixed(3)).join())).size).toBeGreaterThan(16);
    // instanced: the draw calls are those of the six rigs' pieces, not of 32 characters
    expect(info.calls).toBeLessThan(200);

    // the API: a target for one character, which its drawn hand reaches; contacts are events
    const reach = await page.evaluate(async () => {
      const r = (window as any).oneRig;
      await r.autoplay(false);
      const contacts: string[] = [];
      r.on('contact', (e: any) => contacts.push(`${e.id} ${e.hand}`));
      const [x, , z] = r.view.rootPosition('c0');
      const goal: Vec3 = [x + 0.25, 1.2, z + 0.4];
      await r.setTarget('c0', 'left', goal);
      let best = Infinity;
      for (let k = 0; k < 30; k++) {
        await r.step(5);
        const h = r.handPositions('c0')[0];
        best = Math.min(best, Math.hypot(h[0] - goal[0], h[1] - goal[1], h[2] - goal[2]));
      }
      return { best, contacts, model: r.characters()[0].model };
    });
    expect(reach.model).toBe('R1-fe-moe-E1');
    expect(reach.best, 'closest drawn left hand of c0 to its target (m)').toBeLessThan(0.1);
    expect(reach.contacts).toContain('c0 left');

    // drawing while it runs: the frame rate here (software WebGL, so a floor), over 5 frames drawn
    const fps = await page.evaluate(async () => {
      const r = (window as any).oneRig, st = r.view.stage;
      await r.resume();
      await new Promise((res) => setTimeout(res, 500));
      const n = st.rendered, t = performance.now(), f = (await r.stats()).framesStepped;
      while (st.rendered - n < 5 && performance.now() - t < 60_000) await new Promise((res) => setTimeout(res, 50));
      const s = (performance.now() - t) / 1000;
      return { frames: st.rendered - n, drawn: (st.rendered - n) / s, stepped: ((await r.stats()).framesStepped - f) / s };
    });
    console.log(`crowd of 32 playing (480 x 270): ${fps.drawn.toFixed(1)} frames drawn/s, ${fps.stepped.toFixed(1)} simulation frames/s (software WebGL)`);
    expect(fps.frames, 'frames drawn within 60 s, playing').toBeGreaterThanOrEqual(5);
    expect(problems).toEqual([]);
    });
  });
});

/** A DevTools session on the page's simulation worker (Target domain, messages relayed). */
async function workerSession(page: Page): Promise<(method: string) => Promise<any>> {
  const cdp: CDPSession = await page.context().browser()!.newBrowserCDPSession();
  const { targetInfos } = await cdp.send('Target.getTargets');
  const w = targetInfos.find((t) => t.type === 'worker' && /\/assets\/worker-[\w-]+\.js$/.test(t.url));
  if (!w) throw new Error(`no simulation worker among the targets: ${targetInfos.map((t) => `${t.type} ${t.url}`).join(', ')}`);
  const { sessionId } = await cdp.send('Target.attachToTarget', { targetId: w.targetId, flatten: false });
  let next = 0;
  const waiting = new Map<number, (m: any) => void>();
  cdp.on('Target.receivedMessageFromTarget', (e) => {
    const m = JSON.parse(e.message);
    waiting.get(m.id)?.(m);
    waiting.delete(m.id);
  });
  return (method) => new Promise((resolve, reject) => {
    const id = ++next;
    waiting.set(id, (m) => (m.error ? reject(new Error(`${method}: ${m.error.message}`)) : resolve(m.result)));
    void cdp.send('Target.sendMessageToTarget', { sessionId, message: JSON.stringify({ id, method, params: {} }) });
  });
}

describe('JS heap', () => {
  it('10,000 frames of the default view grow neither the page\'s nor the worker\'s heap by 1 MB (after GC)', async () => {
    await withPage({ width: 320, height: 200 }, async (page) => { // small: software drawing takes less of the CPU the worker needs
    const problems = watch(page);
    await openDemo(page, `${site.url}?backend=wasm&paused=1&autoplay=1`);
    const pageCdp = await page.context().newCDPSession(page);
    const worker = await workerSession(page);
    const heaps = async () => {
      await sleep(600); // frames in flight are handled, drawing stops
      for (let k = 0; k < 2; k++) {
        await pageCdp.send('HeapProfiler.collectGarbage');
        await worker('HeapProfiler.collectGarbage');
      }
      return { page: (await pageCdp.send('Runtime.getHeapUsage')).usedSize, worker: (await worker('Runtime.getHeapUsage')).usedSize as number };
    };
    // the page's own step facility (paused: exactly these frames, as fast as they run); each
    // frame goes to the page while it keeps up, and is drawn
    const run = (frames: number) => page.evaluate(async (n) => {
      const r = (window as any).oneRig;
      for (let left = n; left > 0; left -= 600) await r.step(Math.min(600, left));
      return (await r.stats()).framesStepped as number;
    }, frames);
    await run(2000); // warm-up: compiled code and the browser's own buffers settle
    const a = await heaps();
    const t = Date.now();
    const f0 = (await page.evaluate(() => (window as any).oneRig.stats())).framesStepped;
    const f1 = await run(10_000);
    const b = await heaps();
    const mb = (x: number) => (x / 1e6).toFixed(3);
    console.log(`heap over ${f1 - f0} frames (${((Date.now() - t) / 1000).toFixed(1)} s): page ${mb(a.page)} -> ${mb(b.page)} MB, `
      + `worker ${mb(a.worker)} -> ${mb(b.worker)} MB`);
    expect(f1 - f0).toBe(10_000);
    expect(b.page - a.page, 'page heap growth (bytes)').toBeLessThan(1e6);
    expect(b.worker - a.worker, 'worker heap growth (bytes)').toBeLessThan(1e6);
    expect(problems).toEqual([]);
    });
  }, 600_000);
});
