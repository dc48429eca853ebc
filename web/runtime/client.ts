/**
 * The page's side of the worker protocol: request() returns a promise settled by the reply
 * with the same id; pushed messages (frame, progress, notice, error) go to listeners. Frame
 * buffers are handed back to the worker after the listeners ran (see RecycleMessage). A worker
 * that fails to start or dies (its `error` event) settles every request still waiting with that
 * error, so no caller waits for a reply that will never come.
 */
import type {
  ErrorMessage, FrameMessage, NoticeMessage, ProgressMessage, RecycleMessage, Replies, RequestBody, WorkerMessage,
} from './protocol';

type Pushed = FrameMessage | ProgressMessage | NoticeMessage | ErrorMessage;
type Listener<T extends Pushed['type']> = (m: Extract<Pushed, { type: T }>) => void;

export class SimClient {
  private nextId = 1;
  private readonly waiting = new Map<number, { resolve: (v: unknown) => void; reject: (e: Error) => void }>();
  private readonly listeners = new Map<string, Set<(m: never) => void>>();
  /** notices and errors pushed while nothing listened for their type, kept for the first listener */
  private readonly early = new Map<string, Pushed[]>();
  /** the recycle message and its transfer list, reused for every frame (postMessage copies them) */
  private readonly recycle: RecycleMessage = { type: 'recycle', buffers: [] };
  private readonly recycleTransfer: Transferable[] = [];

  constructor(readonly worker: Worker) {
    worker.onmessage = (e: MessageEvent<WorkerMessage>) => this.receive(e.data);
    worker.onerror = (e) => {
      const message = `worker: ${e.message || 'failed to start'}`;
      this.emit({ type: 'error', message });
      this.settleAll(new Error(message));
    };
  }

  /** Send a request; the promise is typed by its reply (Replies). */
  request<R extends RequestBody>(r: R): Promise<Replies[R['type']]> {
    const id = this.nextId++;
    return new Promise<Replies[R['type']]>((resolve, reject) => {
      this.waiting.set(id, { resolve: resolve as (v: unknown) => void, reject });
      this.worker.postMessage({ ...r, id });
    });
  }

  on<T extends Pushed['type']>(type: T, fn: Listener<T>): () => void {
    let set = this.listeners.get(type);
    if (!set) this.listeners.set(type, (set = new Set()));
    set.add(fn as (m: never) => void);
    // notices and errors that came before anyone listened (the worker starts before the page's
    // views exist: boot.ts) go to the first listener of their type, a microtask later: that
    // listener is often a view, whose own listeners are added just after it is made
    const early = this.early.get(type);
    if (early) {
      this.early.delete(type);
      queueMicrotask(() => {
        for (const m of early) (fn as (x: Pushed) => void)(m);
      });
    }
    return () => set!.delete(fn as (m: never) => void);
  }

  terminate(): void {
    this.worker.terminate();
    this.settleAll(new Error('worker terminated'));
  }

  private settleAll(e: Error): void {
    for (const w of this.waiting.values()) w.reject(e);
    this.waiting.clear();
  }

  private emit(m: Pushed): void {
    const set = this.listeners.get(m.type);
    if (set?.size) for (const fn of set) (fn as (x: Pushed) => void)(m);
    else if (m.type === 'notice' || m.type === 'error') {
      const kept = this.early.get(m.type) ?? [];
      if (kept.length < 32) kept.push(m); // bounded: a page that never listens keeps only the first
      this.early.set(m.type, kept);
    }
  }

  private receive(m: WorkerMessage): void {
    if (m.type === 'reply') {
      const w = this.waiting.get(m.id);
      if (!w) return;
      this.waiting.delete(m.id);
      if (m.ok) w.resolve(m.result);
      else w.reject(new Error(m.error));
      return;
    }
    this.emit(m);
    if (m.type === 'frame') {
      const { buffers } = this.recycle, transfer = this.recycleTransfer;
      buffers.length = transfer.length = m.groups.length;
      for (let k = 0; k < m.groups.length; k++) {
        buffers[k] = m.groups[k].data;
        transfer[k] = m.groups[k].data.buffer;
      }
      this.worker.postMessage(this.recycle, transfer);
      buffers.length = transfer.length = 0; // hold no detached buffers
    }
  }
}
