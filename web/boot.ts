/**
 * The demo page's first script: it starts the simulation worker and its init (the wasm runtime,
 * the manifest, the default view's models) from the URL's parameters, while the page's rendering
 * code (three.js, the view: most of the bundle) is still downloading and compiling. main.ts's
 * view then finds this init under way and shares it (app/sim.ts).
 */
import type { BackendChoice } from './runtime/protocol';
import { initSim, pageMark, type SimOptions, workerClient } from './app/sim';

pageMark('main');

const params = new URLSearchParams(location.search);
const base = new URL('./', document.baseURI);

/** what the page's worker runs with (URL parameters: see main.ts) */
export const simOptions: SimOptions = {
  modelsUrl: new URL('models/', base).href,
  ortUrl: new URL('ort/', base).href,
  backend: (params.get('backend') as BackendChoice) || 'auto',
  faults: params.get('faults') === '1',
  // the default and crowd views show the default view's models: the worker fetches them at once
  ...(params.get('view') === 'single' ? {} : { preload: 'default' as const }),
  ...(params.get('threads') ? { threads: Number(params.get('threads')) } : {}),
  ...(params.get('wasmbuild') === 'jsep' ? { wasmBuild: 'jsep' as const } : {}),
  ...(params.get('graphfirst') === '0' ? { graphFirst: false } : {}),
};

// a failure shows where the view awaits the same init (its error reaches the page there)
initSim(workerClient(), simOptions).catch(() => undefined);
