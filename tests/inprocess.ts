/**
 * The simulation worker run in this process: the page's end of it (a Worker stand-in for
 * SimClient) and the worker's `self`, joined by message queues. A message is copied when posted,
 * its transfer list moved, as postMessage does (the worker reuses its objects). Stub `self` with
 * `workerSelf` (vi.stubGlobal) before importing web/runtime/worker.
 */
import { readFileSync } from 'node:fs';
import { join } from 'node:path';

type Message = { data: unknown };

export const page = {
  onmessage: null as ((e: Message) => void) | null,
  onerror: null as ((e: unknown) => void) | null,
  postMessage(m: unknown, transfer: Transferable[] = []) {
    const copy = structuredClone(m, { transfer });
    queueMicrotask(() => workerSelf.onmessage?.({ data: copy }));
  },
  terminate() {},
};

export const workerSelf = {
  onmessage: null as ((e: Message) => void) | null,
  postMessage(m: unknown, transfer: Transferable[] = []) {
    const copy = structuredClone(m, { transfer });
    queueMicrotask(() => page.onmessage?.({ data: copy }));
  },
};

/**
 * Stub `self` (workerSelf) and `fetch` for the in-process worker: URLs under `url` are answered
 * with the files of the folder `dir`, anything else goes to the real fetch.
 */
export function serveModels(url: string, dir: string, stub: (name: string, value: unknown) => void): void {
  const realFetch = globalThis.fetch;
  stub('self', workerSelf);
  stub('fetch', async (u: string | URL, init?: RequestInit) => {
    const s = String(u);
    if (!s.startsWith(url)) return realFetch(u, init);
    return new Response(readFileSync(join(dir, s.slice(url.length))));
  });
}

/** Import the simulation worker into this process (after the stubs) and a client of it. */
export async function inProcessClient(): Promise<import('../web/runtime/client').SimClient> {
  await import('../web/runtime/worker');
  const { SimClient } = await import('../web/runtime/client');
  return new SimClient(page as unknown as Worker);
}
