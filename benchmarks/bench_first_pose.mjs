// Time from navigation to the demo's first drawn pose, and the frames drawn per second after it,
// for a few page variants in one run:
//
//   vite build && node benchmarks/bench_first_pose.mjs [--loads N] [--cases Q1,Q2,...]
//                                                       [--dists DIR,DIR] [--size WxH]
//
// Each load is a new browser context (nothing cached) on `vite preview` of a built dist/, at
// 640 x 360 (--size), `?backend=wasm&` + the case's query. The cases (default
// "quality=full,quality=light": the stage's drawing with and without MSAA and the 2048² shadow
// map) and the dists (default this checkout's dist/; give two to compare builds, e.g. a clone
// of the commit before) alternate load by load, so a change in the machine's load hits all of
// them. Per variant it prints the loads' first drawn pose (view.firstPoseAt) and the worker's
// first frame (view.firstFrameAt), in ms after navigation, the longest wait between two frames
// arriving at the page in the 3 s after the first pose, their medians, the medians of the
// page's start-up marks (its script, three.js and the view imported, the stage made, the
// worker's init answered, the first request), the medians of the
// worker's start-up marks (runtime up, first model file, its graph-interpreter runner, its session, first
// frame; read once the page is ready), and the frames drawn
// per second at 1280 x 720 with the default view playing (one load, after it is ready). The
// last line is the ratio of the first variant's median first pose to each other's.
//
// Starts the system Chromium (CHROMIUM=...), software WebGL here (SwiftShader): a floor for the
// drawing, not a user's figure.
import { loadavg } from 'node:os';
import { resolve } from 'node:path';
import { fileURLToPath } from 'node:url';
import { preview } from 'vite';
import { launchChromium } from './browser.mjs';

const ROOT = fileURLToPath(new URL('..', import.meta.url));
const arg = (n, d) => { const i = process.argv.indexOf(`--${n}`); return i > 0 ? process.argv[i + 1] : d; };
const loads = Number(arg('loads', '6'));
const cases = arg('cases', 'quality=full,quality=light').split(',');
const dists = arg('dists', ROOT).split(',').map((d) => resolve(d));
const [w, h] = arg('size', '640x360').split('x').map(Number);
if (!(loads >= 1) || !(w > 0) || !(h > 0)) throw new Error('bench_first_pose: --loads must be >= 1 and --size WxH positive');
const median = (xs) => [...xs].sort((a, b) => a - b)[xs.length >> 1];
const load = () => loadavg().map((x) => x.toFixed(2)).join(' ');

process.env.ONERIG_USER_MODELS = resolve(ROOT, 'test-results', 'no-user-models'); // bundled rigs only
const browser = await launchChromium();
const servers = [];
for (const root of dists) {
  const s = await preview({ root, base: '/', logLevel: 'error', preview: { host: '127.0.0.1', port: 0, strictPort: false, open: false } });
  servers.push({ s, url: `http://127.0.0.1:${s.httpServer.address().port}/` });
}
const variants = servers.flatMap((sv, k) => cases.map((q) => ({ name: `${dists.length > 1 ? `${dists[k]} ` : ''}${q}`, url: `${sv.url}?backend=wasm&${q}` })));
console.log(`load average at start: ${load()}; ${loads} loads of ${variants.length} variants, ${w} x ${h}`);

async function open(url, size) {
  const ctx = await browser.newContext({ viewport: size });
  const page = await ctx.newPage();
  await page.goto(url);
  await page.waitForFunction(() => window.oneRig?.view?.firstPoseAt != null, null, { timeout: 60_000 });
  return { ctx, page };
}

/** The worker's start-up marks (worker.ts, `mark`) in ms after the page's navigation: the
 * runtime up, the first model's file in, its session made, the first frame posted. */
async function workerSteps(page, origin) {
  // the simulation worker, not onnxruntime's thread workers (blocked in wasm, they never answer)
  const w = page.workers().find((x) => !x.url().includes('/ort/'));
  if (!w) return null;
  return w.evaluate(([o]) => {
    const at = (prefix) => performance.getEntriesByType('mark').find((m) => m.name.startsWith(prefix))?.startTime;
    const shift = performance.timeOrigin - o;
    return Object.fromEntries([['runtime up', 'onerig:runtime-up'], ['first file', 'onerig:file:'],
      ['first graph', 'onerig:graph:'], ['first session', 'onerig:session:'], ['first frame', 'onerig:first-frame']].map(([k, m]) => [k, (at(m) ?? NaN) + shift]));
  }, [origin]);
}

/** The longest wait between two of the worker's frames arriving at the page in the 3 s after
 * the first drawn pose (the page's own stalls count too: no new pose can be drawn then). */
const longestWait = (page) => page.evaluate(async () => {
  const v = window.oneRig.view, end = performance.now() + 3000;
  let at = v.lastFrameAt, worst = 0;
  while (performance.now() < end) {
    await new Promise((r) => setTimeout(r, 5));
    if (v.lastFrameAt !== at) {
      worst = Math.max(worst, v.lastFrameAt - at);
      at = v.lastFrameAt;
    }
  }
  return Math.max(worst, performance.now() - at);
});

/** The page's start-up marks (app/sim.ts, `pageMark`) in ms after navigation: its script
 * running, three.js and the view imported, the stage made, the worker's init answered (its
 * manifest parsed), the first characters asked for. */
const PAGE_MARKS = [['script', 'main'], ['view imported', 'view'], ['stage made', 'stage'], ['init answered', 'init'], ['first request', 'request']];
const pageSteps = (page) => page.evaluate((marks) => Object.fromEntries(marks.map(([k, m]) =>
  [k, performance.getEntriesByName(`onerig:page:${m}`, 'mark')[0]?.startTime ?? NaN])), PAGE_MARKS);

const got = variants.map(() => ({ pose: [], frame: [], steps: [], wait: [], page: [] }));
for (let i = 0; i < loads; i++) {
  for (let k = 0; k < variants.length; k++) {
    const { ctx, page } = await open(variants[k].url, { width: w, height: h });
    const [pose, frame, origin] = await page.evaluate(() => [window.oneRig.view.firstPoseAt, window.oneRig.view.firstFrameAt, performance.timeOrigin]);
    got[k].pose.push(pose);
    got[k].frame.push(frame);
    got[k].page.push(await pageSteps(page));
    got[k].wait.push(await longestWait(page));
    await page.evaluate(() => window.oneRig.ready); // a load left half-done would slow the next
    got[k].steps.push(await workerSteps(page, origin)); // after ready: the runtime may start after the first pose
    await ctx.close();
  }
  process.stdout.write(`\rload ${i + 1}/${loads}`);
}
process.stdout.write('\n');
const fps = [];
for (const v of variants) {
  const { ctx, page } = await open(v.url, { width: 1280, height: 720 });
  await page.evaluate(() => window.oneRig.ready);
  await new Promise((r) => setTimeout(r, 3000)); // the first frames' shader work done
  fps.push(await page.evaluate(async () => {
    const st = window.oneRig.view.stage, n = st.rendered, t = performance.now();
    await new Promise((r) => setTimeout(r, 8000));
    return { fps: (st.rendered - n) / ((performance.now() - t) / 1000), quality: st.quality };
  }));
  await ctx.close();
}
const ms = (xs) => xs.map((x) => x.toFixed(0)).join(' ');
variants.forEach((v, k) => {
  console.log(`${v.name} (drawing ${fps[k].quality}): first drawn pose ${ms(got[k].pose)} ms, median ${median(got[k].pose).toFixed(0)}; `
    + `worker's first frame ${ms(got[k].frame)} ms, median ${median(got[k].frame).toFixed(0)}; `
    + `longest wait between frames in the 3 s after it ${ms(got[k].wait)} ms, median ${median(got[k].wait).toFixed(0)}; `
    + `1280 x 720 playing: ${fps[k].fps.toFixed(1)} frames drawn/s`);
  const pg = got[k].page;
  console.log(`  in the page, medians (ms after navigation): ${PAGE_MARKS.map(([s]) => `${s} ${median(pg.map((x) => x[s])).toFixed(0)}`).join(', ')}`);
  const steps = got[k].steps.filter(Boolean);
  if (steps.length) {
    console.log(`  in the worker, medians (ms after navigation): ${Object.keys(steps[0]).map((s) => `${s} ${median(steps.map((x) => x[s])).toFixed(0)}`).join(', ')}`);
  }
});
console.log(`load average at end: ${load()}`);
const base = median(got[0].pose);
console.log(variants.slice(1).map((v, k) => `first pose ${variants[0].name} / ${v.name} = ${(base / median(got[k + 1].pose)).toFixed(2)}x`).join('; '));
for (const { s } of servers) await s.close();
await browser.close();
