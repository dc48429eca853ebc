/**
 * What an int8 version of a step graph (benchmarks/quantize_int8.py) costs and buys, in Node
 * (onnxruntime-web, the plain wasm build the page runs on; 1 thread), through the page's own
 * Rollout and drawn pose:
 *   speed    ms per batched step of N characters, float32 graph against the int8 one;
 *   quality  the same closed loop on both: C characters reach for off-grid targets (the e2e
 *            suite's sampler: anywhere in the rig's reach volume, seeded), the nearer hand,
 *            R rounds of HOLD frames then home; a target counts as reached when the drawn hand
 *            comes within the rig's contact radius while it is held. Also the drawn hands'
 *            distance between the two rollouts (same targets, same start), mean and p95.
 *
 *   PYTHONPATH=training python3 benchmarks/quantize_int8.py
 *   npx vite-node benchmarks/bench_int8.ts [--model ID] [--variant FILE] [--chars C] [--rounds R]
 */
import { readFileSync } from 'node:fs';
import { join } from 'node:path';
import { fileURLToPath } from 'node:url';
import * as ort from 'onnxruntime-web';
import { offgridPoint, rng } from '../web/core/autoplay';
import { parseManifest } from '../web/core/manifest';
import { DrawnHands } from '../web/core/pose';
import { Rollout } from '../web/core/rollout';
import { stepRunner } from '../web/runtime/session';

const ROOT = fileURLToPath(new URL('..', import.meta.url));
const arg = (name: string, dflt: string) => {
  const i = process.argv.indexOf(`--${name}`);
  return i > 0 ? process.argv[i + 1] : dflt;
};
const id = arg('model', 'R1-fe-moe-E1');
const variantFile = arg('variant', join(ROOT, 'runs-int8', `${id}-int8.onnx`));
const chars = Number(arg('chars', '32'));
const rounds = Number(arg('rounds', '8'));
const HOLD = 150, HOME = 60;
ort.env.wasm.numThreads = 1;
ort.env.logLevel = 'error';

const catalog = parseManifest(JSON.parse(readFileSync(join(ROOT, 'public/models/manifest.json'), 'utf8')));
const model = catalog.models.get(id);
if (!model) throw new Error(`--model ${id}: not in public/models/manifest.json`);
let variantBytes: Buffer;
try {
  variantBytes = readFileSync(variantFile);
} catch {
  throw new Error(`${variantFile}: not there (make it with: PYTHONPATH=training python3 benchmarks/quantize_int8.py ${id})`);
}
const { rig, entry } = catalog.rigs.get(model.rig)!;
const layout = catalog.layouts.get(id)!;
const graphs = {
  float32: await ort.InferenceSession.create(readFileSync(join(ROOT, 'public/models', model.file))),
  int8: await ort.InferenceSession.create(variantBytes),
};
const runs = { float32: stepRunner(ort, graphs.float32, model), int8: stepRunner(ort, graphs.int8, model) };
const median = (xs: number[]) => [...xs].sort((a, b) => a - b)[xs.length >> 1];

console.log(`${id}: float32 graph (${model.bytes} bytes) against ${variantFile.replace(/.*\//, '')} (${variantBytes.length} bytes); onnxruntime-web ${ort.env.versions.web} wasm, 1 thread, Node ${process.version}`);
console.log('N   | float32 ms/step | int8 ms/step | float32 / int8');
for (const n of [1, 32, 128, 256]) {
  const t: Record<string, number> = {};
  for (const k of ['float32', 'int8', 'float32', 'int8'] as const) { // twice each, alternating
    const r = new Rollout(model, layout, entry, n);
    for (let i = 0; i < 10; i++) await r.step(runs[k]);
    const ms: number[] = [];
    for (let i = 0; i < Math.max(20, Math.round(300 / Math.sqrt(n))); i++) {
      const s = performance.now();
      await r.step(runs[k]);
      ms.push(performance.now() - s);
    }
    t[k] = Math.min(t[k] ?? Infinity, median(ms));
  }
  console.log(`${String(n).padEnd(3)} | ${t.float32.toFixed(3).padStart(15)} | ${t.int8.toFixed(3).padStart(12)} | ${(t.float32 / t.int8).toFixed(2)}x`);
}

// the closed loop, both graphs side by side
const roll = { float32: new Rollout(model, layout, entry, chars), int8: new Rollout(model, layout, entry, chars) };
const drawn = { float32: new DrawnHands(rig, layout, entry.key, chars), int8: new DrawnHands(rig, layout, entry.key, chars) };
const reached = { float32: 0, int8: 0 };
const gaps: number[] = [];
let finite = true;
const rand = rng(2021), p = [0, 0, 0];
const radius = entry.reach.contact_radius;
for (let round = 0; round < rounds; round++) {
  const goals = Array.from({ length: chars }, () => {
    offgridPoint(entry.reach, rand, p);
    return { hand: (p[0] >= 0 ? 0 : 1) as 0 | 1, p: [p[0], p[1], p[2]] };
  });
  for (const k of ['float32', 'int8'] as const) goals.forEach((g, i) => roll[k].setHandTarget(i, g.hand, g.p));
  const hit = { float32: goals.map(() => false), int8: goals.map(() => false) };
  for (let f = 0; f < HOLD + HOME; f++) {
    if (f === HOLD) for (const k of ['float32', 'int8'] as const) goals.forEach((g, i) => roll[k].homeHand(i, g.hand));
    for (const k of ['float32', 'int8'] as const) {
      await roll[k].step(runs[k]);
      drawn[k].update(roll[k].pose);
      finite &&= roll[k].pose.every(Number.isFinite);
    }
    for (let i = 0; i < chars; i++) {
      const g = goals[i];
      for (const k of ['float32', 'int8'] as const) {
        const h = drawn[k].hands, o = 6 * i + 3 * g.hand;
        if (f < HOLD && Math.hypot(h[o] - g.p[0], h[o + 1] - g.p[1], h[o + 2] - g.p[2]) < radius) hit[k][i] = true;
      }
      for (let hand = 0; hand < 2; hand++) {
        const o = 6 * i + 3 * hand, a = drawn.float32.hands, b = drawn.int8.hands;
        gaps.push(Math.hypot(a[o] - b[o], a[o + 1] - b[o + 1], a[o + 2] - b[o + 2]));
      }
    }
  }
  for (const k of ['float32', 'int8'] as const) reached[k] += hit[k].filter(Boolean).length;
}
gaps.sort((a, b) => a - b);
const targets = rounds * chars;
console.log(`closed loop: ${chars} characters x ${rounds} off-grid targets (seed 2021), ${HOLD} frames held, ${HOME} home`);
console.log(`  reached by the drawn hand: float32 ${reached.float32} / ${targets} (${(100 * reached.float32 / targets).toFixed(1)} %), `
  + `int8 ${reached.int8} / ${targets} (${(100 * reached.int8 / targets).toFixed(1)} %)`);
console.log(`  drawn hands, int8 vs float32: mean ${(1000 * gaps.reduce((a, b) => a + b, 0) / gaps.length).toFixed(1)} mm, `
  + `p95 ${(1000 * gaps[Math.floor(0.95 * gaps.length)]).toFixed(1)} mm, max ${(1000 * gaps[gaps.length - 1]).toFixed(1)} mm; all finite: ${finite}`);
