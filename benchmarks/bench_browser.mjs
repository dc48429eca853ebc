// ms per simulation step in Chromium (the demo's worker, wasm backend, rendering off) against
// Node, and the batched step time of a crowd, in one run:
//
//   npm run bench:browser            (= vite build && node benchmarks/bench_browser.mjs)
//   node benchmarks/bench_browser.mjs [--model ID] [--frames N] [--rounds N] [--batches 1,8,...]
//                                     [--threads 1,2] [--crowds 32,128] [--plot FILE.png]
//                                     [--variant FILE.onnx]
//
// 1. One character of --model (default R1-fe-moe-E1), 1 thread: on onnxruntime-web's plain wasm
//    build (what the page loads for wasm), on the JSEP bundle (what it loaded before, for every
//    backend: ?wasmbuild=jsep), and on Node's build of the same package (plain wasm), through the
//    same Rollout and step runner as the worker. Each case steps --frames frames (default 1800)
//    and takes the p50 of the last 240 (the worker's own step timings, stats().msPerStep); the
//    frames before are warm-up, since each browser case is a new page whose wasm V8 compiles
//    baseline first and optimises in the background, while Node's session, made once, is warm
//    after its first round; the
//    three cases alternate for --rounds rounds (default 3), in a rotating order, so a change in
//    the machine's load hits all three. The ratio is of the medians over the rounds.
// 2. The batched step of N characters of the model (one session run per frame) for each
//    --batches N and --threads T (the page's ?threads=), and the largest N whose step fits
//    8 ms (half a 60 Hz frame), per thread count and at best: the line `N characters at 60 Hz`.
//    --variant: the same curve with another graph of the model (e.g. its int8 version from
//    benchmarks/quantize_int8.py), served in its place (the manifest routed to its size and sha256).
// 3. The crowd page (?view=crowd&n=N, drawing on, five models) for each --crowds N: frames
//    drawn and simulated per second (software WebGL here: a floor, not a user's figure).
// 4. A plot of ms/step against N into --plot (default docs/img/bench-browser-batch.png), made
//    with matplotlib (python3).
// The load average is printed at the start and the end (the ratios within a run are what count
// on a shared machine). The last line is `browser / node = R.RRx`.
//
// Starts `vite preview` on 127.0.0.1 (the built dist/) and the system Chromium (CHROMIUM=...).
import { execFileSync } from 'node:child_process';
import { createHash } from 'node:crypto';
import { readFileSync, writeFileSync } from 'node:fs';
import { loadavg, tmpdir } from 'node:os';
import { join } from 'node:path';
import { fileURLToPath } from 'node:url';
import * as ort from 'onnxruntime-web';
import { launchChromium } from './browser.mjs';
import { createServer, preview } from 'vite';

const ROOT = fileURLToPath(new URL('..', import.meta.url));
const arg = (n, d) => { const i = process.argv.indexOf(`--${n}`); return i > 0 ? process.argv[i + 1] : d; };
const list = (s) => s.split(',').filter(Boolean).map(Number);
const model = arg('model', 'R1-fe-moe-E1');
const frames = Number(arg('frames', '1800'));
const rounds = Number(arg('rounds', '3'));
const batches = list(arg('batches', '1,8,32,64,128,256'));
const threadsList = list(arg('threads', '1,2'));
const crowds = list(arg('crowds', '32,128'));
const plotFile = arg('plot', join(ROOT, 'docs', 'img', 'bench-browser-batch.png'));
const variantFile = arg('variant', '');
const variant = variantFile ? readFileSync(variantFile) : null;
const WINDOW = 240; // the worker's step-time ring (worker.ts stepMs)
const BUDGET_MS = 8; // half a 60 Hz frame: the step's share, the rest for drawing
if (frames < WINDOW + 30) throw new Error(`--frames must be at least ${WINDOW + 30} (the worker's p50 is over its last ${WINDOW} steps)`);
const load = () => loadavg().map((x) => x.toFixed(2)).join(' ');
const fmt = (x) => x.toFixed(3);
const median = (xs) => [...xs].sort((a, b) => a - b)[xs.length >> 1];

console.log(`load average (1, 5, 15 min) at start: ${load()}`);
const server = await preview({ logLevel: 'error', preview: { host: '127.0.0.1', port: 0 } });
const url = `http://127.0.0.1:${server.httpServer.address().port}/`;
const browser = await launchChromium();
console.log(`Chromium ${browser.version()}, Node ${process.version}, onnxruntime-web ${ort.env.versions.web}; model ${model}`);

/** The demo paused with rendering off; `query` adds parameters; `bytes` replace the model's graph. */
async function openPage(query, bytes = null) {
  const page = await browser.newPage({ viewport: { width: 640, height: 400 } });
  if (bytes) {
    await page.route('**/models/manifest.json', async (route) => {
      const response = await route.fetch();
      const json = await response.json();
      Object.assign(json.models.find((m) => m.id === model), { bytes: bytes.length, sha256: createHash('sha256').update(bytes).digest('hex') });
      await route.fulfill({ response, json });
    });
    await page.route(`**/models/${model}.onnx`, (route) => route.fulfill({ status: 200, body: bytes, contentType: 'application/octet-stream' }));
  }
  await page.goto(`${url}?view=single&backend=wasm&paused=1&render=0&${query}`);
  await page.waitForFunction(() => window.oneRig);
  await page.evaluate(() => window.oneRig.ready);
  return page;
}

/** n characters of the model on the page (a grid: instanced, nothing drawn anyway), f frames stepped: the worker's stats. */
const stepOn = (page, n, f) => page.evaluate(async ([mid, count, todo]) => {
  const r = window.oneRig;
  await r.view.setModels(Array(count).fill(mid), { layout: 'grid' });
  for (let left = todo; left > 0; left -= 600) await r.step(Math.min(600, left));
  return r.stats();
}, [model, n, f]);

async function browserOne(build) {
  const page = await openPage(`threads=1${build === 'jsep' ? '&wasmbuild=jsep' : ''}`);
  const s = await stepOn(page, 1, frames);
  await page.close();
  if (s.build !== build || s.backend !== 'wasm') throw new Error(`asked for wasm on the ${build} build, got ${s.backend} on ${s.build}`);
  return s.msPerStep.p50;
}

// Node: the package's node build (plain wasm), the page's Rollout and step runner (TypeScript, through vite)
ort.env.wasm.numThreads = 1;
ort.env.logLevel = 'error';
const vite = await createServer({ root: ROOT, logLevel: 'error', server: { middlewareMode: true, hmr: false }, appType: 'custom' });
const { parseManifest } = await vite.ssrLoadModule('/web/core/manifest.ts');
const { Rollout } = await vite.ssrLoadModule('/web/core/rollout.ts');
const { stepRunner } = await vite.ssrLoadModule('/web/runtime/session.ts');
const catalog = parseManifest(JSON.parse(readFileSync(join(ROOT, 'public/models/manifest.json'), 'utf8')));
const entry = catalog.models.get(model);
if (!entry) throw new Error(`--model ${model}: not in public/models/manifest.json`);
const nodeSession = await ort.InferenceSession.create(readFileSync(join(ROOT, 'public/models', entry.file)), { executionProviders: ['wasm'] });
const nodeRun = stepRunner(ort, nodeSession, entry);

/** As the worker times it: performance.now() around one step, p50 of the last WINDOW of f steps. */
async function nodeOne() {
  const roll = new Rollout(entry, catalog.layouts.get(model), catalog.rigs.get(entry.rig).entry, 1);
  const ms = [];
  for (let i = 0; i < frames; i++) {
    const t = performance.now();
    await roll.step(nodeRun);
    ms.push(performance.now() - t);
  }
  return median(ms.slice(-WINDOW));
}

// ---- 1. one character -----------------------------------------------------------------------
const cases = { plain: () => browserOne('plain'), jsep: () => browserOne('jsep'), node: nodeOne };
const names = Object.keys(cases);
const got = { plain: [], jsep: [], node: [] };
console.log(`\none character, 1 thread, ${frames} frames per case, p50 of the last ${WINDOW} (ms/step)`);
console.log('round | Chromium, plain wasm build | Chromium, JSEP bundle | Node, plain wasm build');
for (let r = 0; r < rounds; r++) {
  for (let k = 0; k < names.length; k++) {
    const name = names[(k + r) % names.length]; // rotate the order
    got[name].push(await cases[name]());
  }
  console.log(`${String(r + 1).padStart(5)} | ${fmt(got.plain[r]).padStart(26)} | ${fmt(got.jsep[r]).padStart(21)} | ${fmt(got.node[r]).padStart(22)}`);
}
const med = { plain: median(got.plain), jsep: median(got.jsep), node: median(got.node) };
console.log(`median | ${fmt(med.plain).padStart(25)} | ${fmt(med.jsep).padStart(21)} | ${fmt(med.node).padStart(22)}`);
console.log(`plain build / JSEP bundle = ${(med.plain / med.jsep).toFixed(2)}x; browser / node = ${(med.plain / med.node).toFixed(2)}x`);
await nodeSession.release();
await vite.close();

// ---- 2. batched --------------------------------------------------------------------------------
console.log(`\nbatched: N characters of ${model}, one session run per frame, Chromium, plain wasm build (ms/step, p50 / p95)`);
console.log(`threads | ${batches.map((n) => `N=${n}`.padStart(15)).join(' | ')}`);
const curve = {}, variantCurve = {};
async function batchCurve(t, bytes) {
  const page = await openPage(`threads=${t}`, bytes);
  const out = [];
  for (const n of batches) {
    const s = await stepOn(page, n, Math.max(WINDOW + 30, 600));
    out.push({ n, p50: s.msPerStep.p50, p95: s.msPerStep.p95 });
  }
  await page.close();
  return out;
}
const row = (label, pts) => console.log(`${label.padStart(7)} | ${pts.map((c) => `${c.p50.toFixed(2)} / ${c.p95.toFixed(2)}`.padStart(15)).join(' | ')}`);
for (const t of threadsList) {
  curve[t] = await batchCurve(t, null);
  row(String(t), curve[t]);
  if (variant) {
    variantCurve[t] = await batchCurve(t, variant);
    row(`${t} var`, variantCurve[t]);
  }
}
if (variant) console.log(`  "var": ${variantFile} in place of ${model}.onnx`);
const most = Math.max(...threadsList);
/** The largest measured N whose p50 fits the budget, the first that does not, and a linear interpolation between them. */
function fit(pts) {
  const fits = pts.filter((c) => c.p50 <= BUDGET_MS);
  const largest = fits.length ? fits[fits.length - 1] : null;
  const above = pts.find((c) => c.p50 > BUDGET_MS) ?? null;
  const between = largest && above ? Math.floor(largest.n + ((BUDGET_MS - largest.p50) * (above.n - largest.n)) / (above.p50 - largest.p50)) : null;
  return { largest, above, between };
}
const fitLine = (f) => `${f.largest ? f.largest.n : 'none'} (${f.largest ? `${f.largest.p50.toFixed(2)} ms` : ''}`
  + `${f.above ? `${f.largest ? '; ' : ''}N=${f.above.n} takes ${f.above.p50.toFixed(2)} ms` : ''}${f.between ? `; ~${f.between} by linear interpolation` : ''})`;
const fitsBy = Object.fromEntries(threadsList.map((t) => [t, fit(curve[t])]));
const bestThreads = threadsList.reduce((a, t) => ((fitsBy[t].largest?.n ?? 0) > (fitsBy[a].largest?.n ?? 0) ? t : a), most);
for (const t of threadsList) {
  const per = curve[t].at(-1), v = variantCurve[t]?.at(-1);
  console.log(`  ${t} thread(s): ${(per.p50 / per.n).toFixed(4)} ms per character at N=${per.n}${v ? `; variant ${(v.p50 / v.n).toFixed(4)}` : ''}`);
}


// ---- 3. the crowd page, drawing ------------------------------------------------------------------
const drawn = [];
if (crowds.length) console.log(`\nthe crowd page (?view=crowd&n=N, five models, autoplay, ${most} threads), drawing with software WebGL`);
for (const n of crowds) {
  const page = await browser.newPage({ viewport: { width: 960, height: 540 } });
  await page.goto(`${url}?view=crowd&n=${n}&backend=wasm&threads=${most}`);
  await page.waitForFunction(() => window.oneRig);
  await page.evaluate(() => window.oneRig.ready);
  const f = await page.evaluate(async () => {
    const r = window.oneRig, st = r.view.stage;
    await new Promise((res) => setTimeout(res, 1000));
    const d = st.rendered, s = (await r.stats()).framesStepped, t = performance.now();
    await new Promise((res) => setTimeout(res, 5000));
    const sec = (performance.now() - t) / 1000, stats = await r.stats();
    return { drawn: (st.rendered - d) / sec, stepped: (stats.framesStepped - s) / sec, p50: stats.msPerStep.p50, calls: st.renderer.info.render.calls };
  });
  drawn.push({ n, ...f });
  console.log(`  N=${n}: ${f.drawn.toFixed(1)} frames drawn/s, ${f.stepped.toFixed(1)} simulated/s (of 60), step p50 ${f.p50.toFixed(2)} ms (five runs), ${f.calls} draw calls`);
  await page.close();
}
await browser.close();
await server.close();

// ---- 4. the plot ---------------------------------------------------------------------------------
const data = join(tmpdir(), `bench-browser-${process.pid}.json`);
writeFileSync(data, JSON.stringify({ model, curve, variant: variant ? variantCurve : {}, variantName: variantFile.replace(/.*\//, ''), budget: BUDGET_MS, load: load() }));
const PLOT = `
import json, sys
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
d = json.load(open(sys.argv[1]))
from matplotlib.ticker import ScalarFormatter
fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
for t, pts in d["curve"].items():
    ax.plot([p["n"] for p in pts], [p["p50"] for p in pts], marker="o", label=f"float32, {t} thread{'s' if t != '1' else ''}")
for t, pts in d["variant"].items():
    ax.plot([p["n"] for p in pts], [p["p50"] for p in pts], marker="s", ls=":", label=f"{d['variantName']}, {t} thread{'s' if t != '1' else ''}")
ax.axhline(d["budget"], color="grey", ls="--", lw=1)
ax.axhline(1000 / 60, color="grey", ls=":", lw=1)
ax.text(1, d["budget"] * 0.85, "8 ms: half a 60 Hz frame", color="grey", fontsize=8)
ax.text(1, 1000 / 60 * 1.06, "16.7 ms: a 60 Hz frame", color="grey", fontsize=8)
ax.set_xscale("log", base=2); ax.set_yscale("log")
ns = [p["n"] for p in next(iter(d["curve"].values()))]
ax.set_xticks(ns); ax.xaxis.set_major_formatter(ScalarFormatter()); ax.yaxis.set_major_formatter(ScalarFormatter())
ax.set_xlabel("characters N (one batched session run)"); ax.set_ylabel("ms per step")
ax.set_title(f"{d['model']} in Chromium, wasm (plain build); load average at the end {d['load']}", fontsize=9)
ax.grid(True, which="both", alpha=0.3); ax.legend()
fig.tight_layout(); fig.savefig(sys.argv[2])
`;
try {
  execFileSync('python3', ['-c', PLOT, data, plotFile], { stdio: 'inherit' });
  console.log(`\nplot: ${plotFile}`);
} catch (e) {
  console.log(`\nplot: not written (${e.message.split('\n')[0]})`);
}

console.log(`load average (1, 5, 15 min) at end: ${load()}`);
for (const t of threadsList) {
  console.log(`  step within ${BUDGET_MS} ms, ${t} thread(s): N = ${fitLine(fitsBy[t])}`);
  if (variant) console.log(`  step within ${BUDGET_MS} ms, ${t} thread(s), ${variantFile.replace(/.*\//, '')}: N = ${fitLine(fit(variantCurve[t]))}`);
}
console.log(`N characters at 60 Hz: ${fitsBy[bestThreads].largest?.n ?? 0} (the largest N measured whose step fits ${BUDGET_MS} ms; ${bestThreads} thread(s))`);
console.log(`browser / node = ${(med.plain / med.node).toFixed(2)}x`);
