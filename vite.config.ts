import { readdirSync, readFileSync } from 'node:fs';
import type { IncomingMessage, ServerResponse } from 'node:http';
import { join } from 'node:path';
import { fileURLToPath } from 'node:url';
import { defaultClientConditions, type Plugin } from 'vite';
import { defineConfig } from 'vitest/config';
import { parseRigText } from './web/rig';

const ROOT = fileURLToPath(new URL('.', import.meta.url));
/** The one source of truth for rig files: the Python package's data directory. */
const RIG_DIR = join(ROOT, 'training', 'onerig', 'rigs');

const CROSS_ORIGIN_ISOLATION = {
  // onnxruntime-web's threaded WASM needs SharedArrayBuffer, which needs isolation.
  'Cross-Origin-Opener-Policy': 'same-origin',
  'Cross-Origin-Embedder-Policy': 'require-corp',
};

function rigFiles(): Map<string, string> {
  const names = readdirSync(RIG_DIR)
    .filter((f) => /^R\d+\.json$/.test(f)) // the bundled rigs R1.json, R2.json, ...
    .map((f) => f.slice(0, -'.json'.length))
    .sort((a, b) => a.localeCompare(b, 'en', { numeric: true }));
  const files = new Map<string, string>();
  for (const name of names) {
    const where = `training/onerig/rigs/${name}.json`;
    const text = readFileSync(join(RIG_DIR, `${name}.json`), 'utf8');
    parseRigText(text, where); // a malformed rig fails the build with its one-line message
    files.set(`rigs/${name}.json`, text);
  }
  files.set('rigs/index.json', JSON.stringify(names) + '\n');
  return files;
}

/**
 * Serves training/onerig/rigs/*.json as rigs/NAME.json plus rigs/index.json (the list of
 * names) in dev, and emits the same files into the build, so no copy lives in public/.
 */
function rigsPlugin(): Plugin {
  return {
    name: 'onerig-rigs',
    configureServer(server) {
      server.watcher.add(RIG_DIR);
      const reload = (file: string) => {
        if (file.startsWith(RIG_DIR) && file.endsWith('.json')) server.ws.send({ type: 'full-reload' });
      };
      for (const event of ['add', 'change', 'unlink']) server.watcher.on(event, reload);
      server.middlewares.use((req, res, next) => {
        const path = (req.url ?? '').split('?')[0].replace(/^\//, '');
        if (!/^rigs\/[^/]+\.json$/.test(path)) return next();
        let body: string | undefined;
        try {
          body = rigFiles().get(path);
        } catch (e) {
          res.statusCode = 500;
          res.end(String(e instanceof Error ? e.message : e));
          return;
        }
        if (body === undefined) {
          res.statusCode = 404; // not the SPA fallback: a missing rig is an error
          res.end(`${path}: no such rig`);
          return;
        }
        res.setHeader('Content-Type', 'application/json');
        res.setHeader('Cache-Control', 'no-cache');
        res.end(body);
      });
    },
    generateBundle() {
      for (const [fileName, source] of rigFiles()) this.emitFile({ type: 'asset', fileName, source });
    },
  };
}

/**
 * onnxruntime-web's runtime files, served by the app itself at ort/ (no CDN; works offline):
 * the plain wasm build's (the wasm backend) and the JSEP build's (WebGPU only); the worker loads
 * one build or the other (web/runtime/ort.ts), so a page on wasm fetches only the first pair.
 */
const ORT_DIR = join(ROOT, 'node_modules', 'onnxruntime-web', 'dist');
const ORT_FILES = ['ort-wasm-simd-threaded.wasm', 'ort-wasm-simd-threaded.mjs', 'ort-wasm-simd-threaded.jsep.wasm', 'ort-wasm-simd-threaded.jsep.mjs'];

function ortPlugin(): Plugin {
  return {
    name: 'onerig-ort',
    configureServer(server) {
      server.middlewares.use((req, res, next) => {
        const path = (req.url ?? '').split('?')[0];
        const name = path.slice(path.lastIndexOf('/') + 1);
        if (!/\/ort\//.test(path) || !ORT_FILES.includes(name)) return next();
        res.setHeader('Content-Type', name.endsWith('.wasm') ? 'application/wasm' : 'text/javascript');
        // wasm threads start workers from the .mjs: under COEP a worker script needs it too
        for (const [k, v] of Object.entries(CROSS_ORIGIN_ISOLATION)) res.setHeader(k, v);
        res.end(readFileSync(join(ORT_DIR, name)));
      });
    },
    generateBundle() {
      for (const name of ORT_FILES) {
        this.emitFile({ type: 'asset', fileName: `ort/${name}`, source: readFileSync(join(ORT_DIR, name)) });
      }
    },
  };
}

/** Where `python -m onerig adapt` writes adapted rigs (gitignored; absent on a fresh clone);
 * ONERIG_USER_MODELS points elsewhere (the browser tests: a folder of their own). */
const USER_MODELS = process.env.ONERIG_USER_MODELS ?? join(ROOT, 'public', 'models', 'user');

/**
 * Serves public/models/user/ live in dev and in preview, so a rig adapted after the build shows
 * up without rebuilding; no manifest is 204 (the page: "no adapted rigs"), another missing file
 * a 404, never the SPA fallback. A static build copies the folder as it was (public/), and a static
 * host serves whatever is copied there later.
 */
function userModelsPlugin(): Plugin {
  const serve = (server: { middlewares: { use: (f: (req: IncomingMessage, res: ServerResponse, next: () => void) => void) => void } }) => {
    server.middlewares.use((req, res, next) => {
      const m = /\/models\/user\/([\w.-]+)$/.exec((req.url ?? '').split('?')[0]);
      if (!m) return next();
      let body: Buffer;
      try {
        body = readFileSync(join(USER_MODELS, m[1]));
      } catch {
        // no adapted rigs yet: the page asks for the manifest on every load, so its absence is
        // 204 No Content (not an error in the console); any other missing file is a 404
        res.statusCode = m[1] === 'manifest.json' ? 204 : 404;
        res.end(res.statusCode === 404 ? `models/user/${m[1]}: not there` : undefined);
        return;
      }
      res.setHeader('Content-Type', m[1].endsWith('.json') ? 'application/json' : 'application/octet-stream');
      res.setHeader('Cache-Control', 'no-cache');
      for (const [k, v] of Object.entries(CROSS_ORIGIN_ISOLATION)) res.setHeader(k, v);
      res.end(body);
    });
  };
  return { name: 'onerig-user-models', configureServer: serve, configurePreviewServer: serve };
}

export default defineConfig({
  root: ROOT,
  base: './',
  publicDir: 'public',
  plugins: [rigsPlugin(), ortPlugin(), userModelsPlugin()],
  // the unbundled onnxruntime-web: it loads its .mjs/.wasm from ort/ (ortPlugin), which wasm
  // threads need (their workers start from the .mjs) and which keeps one copy in dist/
  resolve: { conditions: ['onnxruntime-web-use-extern-wasm', ...defaultClientConditions] },
  worker: { format: 'es' },
  optimizeDeps: {
    entries: ['index.html', 'docs.html', 'embed.html'],
    exclude: ['onnxruntime-web'],
  },
  server: {
    headers: CROSS_ORIGIN_ISOLATION,
    // Generated training outputs can be large; the page never imports them.
    watch: {
      ignored: [...['.venv', 'data', 'runs', 'artifacts', 'dist'].map((d) => join(ROOT, d, '**')),
        '**/__pycache__/**'],
    },
  },
  preview: { headers: CROSS_ORIGIN_ISOLATION },
  build: {
    outDir: 'dist', emptyOutDir: true, target: 'es2022',
    rollupOptions: {
      // the demo, the docs page, the iframe embed page, and the widget as its own module
      input: { index: 'index.html', docs: 'docs.html', embed: 'embed.html', 'one-rig-reach': 'web/widget/one-rig-reach.ts' },
      output: { entryFileNames: (c) => (c.name === 'one-rig-reach' ? 'one-rig-reach.js' : 'assets/[name]-[hash].js') },
      preserveEntrySignatures: 'exports-only',
    },
  },
  test: {
    include: ['tests/**/*.test.ts'],
    environment: 'node',
    // Node has one build of onnxruntime-web (the package's node entry, plain wasm): the worker's
    // import of the browser's plain build resolves to it
    alias: [{ find: /^onnxruntime-web\/wasm$/, replacement: 'onnxruntime-web' }],
  },
});
