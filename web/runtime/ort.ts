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
