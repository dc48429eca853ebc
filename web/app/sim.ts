/**
 * The page's simulation worker, one per page, and its init, shared by every view on it (views
 * on one client with the same models share one init). Apart from view.ts, and without three.js,
 * so a page can start the worker before its rendering code has even loaded (web/boot.ts).
 */
import type { OrtBuild } from '../runtime/ort';
import { SimClient } from '../runtime/client';
import type { BackendChoice, Replies } from '../runtime/protocol';

/**
 * A start-up mark on the page's timeline (User Timing 'onerig:page:NAME', the first time only),
 * as the worker marks its own (worker.ts): 'main' (the demo's script runs), 'view' (three.js and
 * the view imported), 'stage' (the WebGL stage made), 'init' (the worker's init answered and its manifest parsed),
 * 'request' (the first characters asked for). benchmarks/bench_first_pose.mjs and the e2e run
 * read them; one-off, not per frame.
 */
export function pageMark(name: string): void {
  const full = `onerig:page:${name}`;
  if (performance.getEntriesByName(full, 'mark').length === 0) performance.mark(full);
}

export interface SimOptions {
  modelsUrl: string;
  ortUrl: string;
  backend?: BackendChoice;
  threads?: number;
  /** onnxruntime-web build of the wasm backend (protocol.ts, InitRequest.wasmBuild; default plain) */
  wasmBuild?: OrtBuild;
  /** false: no first frames on the graph interpreter (protocol.ts, InitRequest.graphFirst) */
  graphFirst?: boolean;
  /** test hook: let the worker honour `fault` requests (protocol.ts, FaultRequest) */
  faults?: boolean;
  /** 'default': the worker loads the default view's models as soon as it has the manifest
   * (protocol.ts, InitRequest.preload), before setModels asks for them */
  preload?: 'default';
}

let sharedClient: SimClient | null = null;
/** Per client: the models it was initialised with and that init. */
const inits = new WeakMap<SimClient, { modelsUrl: string; reply: Promise<Replies['init']> }>();

/** One worker per page unless told otherwise. */
export function workerClient(): SimClient {
  if (!sharedClient) {
    sharedClient = new SimClient(new Worker(new URL('../runtime/worker.ts', import.meta.url), { type: 'module' }));
  }
  return sharedClient;
}

/** The client's init with these models: the one under way or done, else a new one (a failed
 * init is tried again by the next call). */
export function initSim(client: SimClient, o: SimOptions): Promise<Replies['init']> {
  const init = inits.get(client);
  if (init?.modelsUrl === o.modelsUrl) return init.reply;
  const threads = o.threads ?? (globalThis.crossOriginIsolated ? Math.min(4, navigator.hardwareConcurrency || 1) : 1);
  const mine = {
    modelsUrl: o.modelsUrl,
    reply: client.request({
      type: 'init', modelsUrl: o.modelsUrl, ortUrl: o.ortUrl, backend: o.backend ?? 'auto', threads,
      faults: o.faults ?? false, ...(o.wasmBuild ? { wasmBuild: o.wasmBuild } : {}),
      ...(o.graphFirst === false ? { graphFirst: false } : {}),
      ...(o.preload ? { preload: o.preload } : {}),
    }),
  };
  inits.set(client, mine);
  mine.reply.catch(() => {
    if (inits.get(client) === mine) inits.delete(client);
  });
  return mine.reply;
}
