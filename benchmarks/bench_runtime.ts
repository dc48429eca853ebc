/**
 * ms per simulation step on onnxruntime-web (wasm backend, Node), for every shipped model at
 * 1 and 64 characters, through the same Rollout and step runner as the browser worker.
 *
 *   npx vite-node benchmarks/bench_runtime.ts [--threads N] [--steps N] [--models id,id]
 *
 * Split vs fused: the shipped graphs are fused (one run per step). A split into a per-rig
 * adapter and a shared core would be three runs per step (encode, core, decode) with the same
 * arithmetic; the added cost is two extra session runs, measured here as the run overhead of
 * the smallest possible step (batch 1) times two, against the fused step itself.
 */
import { readFileSync } from 'node:fs';
import { join } from 'node:path';
import { fileURLToPath } from 'node:url';
import * as ort from 'onnxruntime-web';
import { parseManifest } from '../web/core/manifest';
import { Rollout } from '../web/core/rollout';
import { ADD_ONE } from '../web/runtime/ort';
import { stepRunner } from '../web/runtime/session';

const ROOT = fileURLToPath(new URL('..', import.meta.url));
const arg = (name: string, dflt: string) => {
  const i = process.argv.indexOf(`--${name}`);
  return i > 0 ? process.argv[i + 1] : dflt;
};
const threads = Number(arg('threads', '1'));
const steps = Number(arg('steps', '300'));
ort.env.wasm.numThreads = threads;
ort.env.logLevel = 'error';

const catalog = parseManifest(JSON.parse(readFileSync(join(ROOT, 'public/models/manifest.json'), 'utf8')));
const only = arg('models', '').split(',').filter(Boolean);
const models = [...catalog.models.values()].filter((m) => !only.length || only.includes(m.id));

function pct(xs: number[], q: number) {
  const s = [...xs].sort((a, b) => a - b);
  return s[Math.min(s.length - 1, Math.floor(q * s.length))];
}

async function timeSteps(run: (r: Rollout) => Promise<void>, roll: Rollout, n: number) {
  for (let i = 0; i < 30; i++) await run(roll); // warm-up
  const ms: number[] = [];
  for (let i = 0; i < n; i++) {
    const t = performance.now();
    await run(roll);
    ms.push(performance.now() - t);
  }
  return { p50: pct(ms, 0.5), p95: pct(ms, 0.95) };
}

// the fixed cost of one session run: a graph that only adds 1 to a [1, 1] tensor (ADD_ONE)

async function runOverhead(): Promise<number | null> {
  try {
    const s = await ort.InferenceSession.create(Buffer.from(ADD_ONE, 'base64'));
    const feeds = { x: new ort.Tensor('float32', new Float32Array(1), [1, 1]) };
    for (let i = 0; i < 50; i++) await s.run(feeds);
    const ms: number[] = [];
    for (let i = 0; i < 500; i++) {
      const t = performance.now();
      await s.run(feeds);
      ms.push(performance.now() - t);
    }
    return pct(ms, 0.5);
  } catch {
    return null;
  }
}

console.log(`onnxruntime-web ${ort.env.versions.web} wasm, ${threads} thread(s), ${steps} timed steps each, Node ${process.version}`);
console.log('model                      | B=1 p50 | B=1 p95 | B=64 p50 | B=64 p95 | ms per character at 64');
for (const m of models) {
  const session = await ort.InferenceSession.create(readFileSync(join(ROOT, 'public/models', m.file)), { executionProviders: ['wasm'] });
  const run = stepRunner(ort, session, m);
  const rig = catalog.rigs.get(m.rig)!.entry, layout = catalog.layouts.get(m.id)!;
  const r1 = await timeSteps((r) => r.step(run), new Rollout(m, layout, rig, 1), steps);
  const r64 = await timeSteps((r) => r.step(run), new Rollout(m, layout, rig, 64), Math.max(30, steps / 4));
  console.log(`${m.id.padEnd(26)} | ${r1.p50.toFixed(3).padStart(7)} | ${r1.p95.toFixed(3).padStart(7)} | `
    + `${r64.p50.toFixed(3).padStart(8)} | ${r64.p95.toFixed(3).padStart(8)} | ${(r64.p50 / 64).toFixed(4)}`);
  await session.release();
}
const overhead = await runOverhead();
if (overhead !== null) {
  console.log(`session run overhead (trivial graph, p50): ${overhead.toFixed(4)} ms; a split step (3 runs) would add ~${(2 * overhead).toFixed(3)} ms per step`);
}
