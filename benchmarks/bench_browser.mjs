// ms per simulation step in Chromium (the demo's worker, wasm backend, rendering off), for one
// character of each given model; also the same model with 5 and 64 characters batched.
//
//   npm run build && node benchmarks/bench_browser.mjs [--threads N] [--models id,id] [--frames N]
//
// Starts `vite preview` on 127.0.0.1, opens the built demo paused with render=0, steps frames
// through window.oneRig.step and reads the worker's own step timings (stats().msPerStep, over
// its last 240 frames). Uses the system Chromium (CHROMIUM=... to override).
import { execFileSync } from 'node:child_process';
import { chromium } from 'playwright-core';
import { preview } from 'vite';

const arg = (n, d) => { const i = process.argv.indexOf(`--${n}`); return i > 0 ? process.argv[i + 1] : d; };
const threads = arg('threads', '1');
const frames = Number(arg('frames', '600'));
const models = arg('models', 'R1-fe-moe-E1,R1-fe-lstm-E1,R4-fe-moe-E3').split(',');
const exe = process.env.CHROMIUM ?? execFileSync('sh', ['-c', 'command -v chromium'], { encoding: 'utf8' }).trim();

const server = await preview({ logLevel: 'error', preview: { host: '127.0.0.1', port: 0 } });
const url = `http://127.0.0.1:${server.httpServer.address().port}/`;
const browser = await chromium.launch({ executablePath: exe, args: ['--no-sandbox', '--disable-quic', '--no-first-run',
  '--disable-background-networking', '--disable-component-update', '--disable-sync', '--use-angle=swiftshader', '--enable-unsafe-swiftshader'] });
const version = browser.version();
console.log(`Chromium ${version}, wasm backend, ${threads} thread(s), ${frames} frames per case (p50/p95 over the last 240)`);
console.log('model                      | characters | ms/step p50 | p95');
for (const id of models) {
  for (const count of [1, 5, 64]) {
    const page = await browser.newPage();
    await page.goto(`${url}?view=single&backend=wasm&paused=1&render=0&threads=${threads}`);
    await page.waitForFunction(() => window.oneRig);
    await page.evaluate(() => window.oneRig.ready);
    const s = await page.evaluate(async ([mid, n, f]) => {
      const r = window.oneRig;
      await r.view.setModels(Array(n).fill(mid));
      await r.step(f);
      return r.stats();
    }, [id, count, frames]);
    console.log(`${id.padEnd(26)} | ${String(count).padStart(10)} | ${s.msPerStep.p50.toFixed(3).padStart(11)} | ${s.msPerStep.p95.toFixed(3)}`);
    await page.close();
  }
}
await browser.close();
await server.close();
