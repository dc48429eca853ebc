/**
 * Which onnxruntime-web build the worker runs on, loaded on first use (a dynamic import, so a
 * page never fetches the build it does not use):
 *   plain  `onnxruntime-web/wasm`: the wasm-only build (ort.wasm.min.mjs, then
 *          ort-wasm-simd-threaded.mjs/.wasm, 15 MB), the runtime Node's package runs too.
 *          The wasm backend uses it.
 *   jsep   `onnxruntime-web`: the WebGPU-capable build (ort.min.mjs, then
 *          ort-wasm-simd-threaded.jsep.mjs/.wasm, 30 MB). Loaded only for the WebGPU backend
 *          (when the browser offers an adapter), or for wasm when asked (InitRequest.wasmBuild:
 *          the benchmark's comparison with the build the page used to load for everything).
 * Both read their .mjs/.wasm from `wasmPaths` (the app serves them at ort/, vite.config.ts).
 *
 * A build's wasm is fetched, compiled and its threads started by its first session; warmUp()
 * makes that session a trivial one, so it happens while the models are still downloading.
 */
import type { OrtModule } from './session';

export type OrtBuild = 'plain' | 'jsep';

export interface OrtConfig {
  /** folder of the .mjs/.wasm files ("" = next to the bundle) */
  wasmPaths: string;
  numThreads: number;
}

const loaded = new Map<OrtBuild, Promise<OrtModule>>();

/** The build, imported once and configured (env is per build: each is a module of its own). */
export function loadOrt(build: OrtBuild, config: OrtConfig): Promise<OrtModule> {
  let m = loaded.get(build);
  if (!m) {
    m = (build === 'plain' ? import('onnxruntime-web/wasm') : import('onnxruntime-web')).then((ort) => {
      if (config.wasmPaths) ort.env.wasm.wasmPaths = config.wasmPaths;
      ort.env.wasm.numThreads = Math.max(1, config.numThreads);
      ort.env.logLevel = 'error';
      return ort;
    });
    loaded.set(build, m);
    m.catch(() => loaded.delete(build)); // a failed load (e.g. offline) is tried again next time
  }
  return m;
}

/** The wasm binary a build's runtime instantiates (in wasmPaths). */
export const WASM_FILE: Record<OrtBuild, string> = { plain: 'ort-wasm-simd-threaded.wasm', jsep: 'ort-wasm-simd-threaded.jsep.wasm' };

/**
 * Download a build's wasm now and give it to the build's runtime when it starts (env.wasm.wasmBinary:
 * onnxruntime then compiles these bytes instead of fetching): for a start that is put off (the
 * worker's graph interpreter steps the first frames), so the download is not put off with it.
 * A failed download leaves the runtime to fetch the file itself.
 */
export async function prefetchWasm(ort: OrtModule, build: OrtBuild, wasmPaths: string): Promise<void> {
  try {
    const res = await fetch(new URL(WASM_FILE[build], new URL(wasmPaths || './', globalThis.location?.href)).href);
    if (res.ok) ort.env.wasm.wasmBinary = new Uint8Array(await res.arrayBuffer());
  } catch {
    // the runtime's own fetch will say what is wrong
  }
}

/** y = x + 1 on a [1, 1] float tensor, opset 17 (made with onnx.helper): the cheapest session there is. */
export const ADD_ONE = 'CAg6UgoQCgF4CgNvbmUSAXkiA0FkZBIDYWRkKg8IARABIgQAAIA/QgNvbmVaEwoBeBIOCgwIARIICgIIAQoCCAFiEwoBeRIOCgwIARIICgIIAQoCCAFCBAoAEBE=';

/** Start the build's runtime (wasm, threads; the GPU device for webgpu) with a trivial session. */
export async function warmUp(ort: OrtModule, executionProvider: string): Promise<void> {
  const bytes = Uint8Array.from(atob(ADD_ONE), (c) => c.charCodeAt(0));
  const s = await ort.InferenceSession.create(bytes, { executionProviders: [executionProvider] });
  await s.release();
}
