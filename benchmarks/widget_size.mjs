// Widget bundle size: the widget module and every chunk it imports (statically, as its worker,
// or dynamically: the worker imports one onnxruntime-web build, web/runtime/ort.ts), raw and
// gzip, with three.js's own share measured by bundling three alone. The JSEP build's chunk
// (ort.min-*.js) is loaded only for WebGPU: the totals are of a page on wasm, that chunk apart.
//
//   npm run build && node benchmarks/widget_size.mjs
import { readFileSync } from 'node:fs';
import { dirname, join } from 'node:path';
import { fileURLToPath } from 'node:url';
import { gzipSync } from 'node:zlib';
import { build, defaultClientConditions } from 'vite';

const ROOT = join(dirname(fileURLToPath(import.meta.url)), '..');
const DIST = join(ROOT, 'dist');
const gz = (b) => gzipSync(b, { level: 9 }).length;
const seen = new Map();
function walk(file) {
  if (seen.has(file)) return;
  const code = readFileSync(join(DIST, file));
  seen.set(file, code);
  const text = code.toString();
  for (const m of text.matchAll(/(?:import|from)\s*\(?\s*["']([^"']+\.js)["']|new URL\(["']([^"']+\.js)["']/g)) {
    const rel = m[1] ?? m[2];
    walk(join(dirname(file), rel).replace(/^\.\//, ''));
  }
  for (const m of text.matchAll(/["'](assets\/worker-[\w-]+\.js)["']/g)) walk(m[1]);
}
walk('one-rig-reach.js');
const webgpuOnly = (file) => /(^|\/)ort\.min-[\w-]+\.js$/.test(file);
let raw = 0, zipped = 0;
for (const [file, code] of seen) {
  const only = webgpuOnly(file);
  if (!only) {
    raw += code.length;
    zipped += gz(code);
  }
  console.log(`${file.padEnd(40)} ${(code.length / 1e3).toFixed(1).padStart(8)} kB  ${(gz(code) / 1e3).toFixed(1).padStart(7)} kB gzip${only ? '  (WebGPU only)' : ''}`);
}
// the same widget bundled with three.js left out: what it adds on a page that has three.js
const out = await build({
  logLevel: 'silent', root: ROOT, configFile: false, worker: { format: 'es' },
  resolve: { conditions: ['onnxruntime-web-use-extern-wasm', ...defaultClientConditions] },
  build: {
    write: false, minify: true, target: 'es2022',
    lib: { entry: join(ROOT, 'web', 'widget', 'one-rig-reach.ts'), formats: ['es'] },
    rollupOptions: { external: [/^three(\/|$)/] },
  },
});
let beyond = 0;
for (const o of [out].flat().flatMap((r) => r.output)) {
  const code = Buffer.from(o.type === 'chunk' ? o.code : o.source);
  if (!/\.(m?js)$/.test(o.fileName)) continue;
  const only = webgpuOnly(o.fileName);
  if (!only) beyond += gz(code);
  console.log(`  without three: ${o.fileName.padEnd(34)} ${(gz(code) / 1e3).toFixed(1).padStart(7)} kB gzip${only ? '  (WebGPU only)' : ''}`);
}
console.log(`widget total on wasm: ${(raw / 1e3).toFixed(1)} kB, ${(zipped / 1e3).toFixed(1)} kB gzip (excluding onnxruntime's .wasm and the models)`);
console.log(`beyond three.js: ${(beyond / 1e3).toFixed(1)} kB gzip (the widget, the render layer, the runtime and its worker with onnxruntime-web's plain build's JS)`);
