/**
 * The simulation worker run in this process: the page's end of it (a Worker stand-in for
 * SimClient) and the worker's `self`, joined by message queues. A message is copied when posted,
 * its transfer list moved, as postMessage does (the worker reuses its objects). Stub `self` with
 * `workerSelf` (vi.stubGlobal) before importing web/runtime/worker.
 */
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
