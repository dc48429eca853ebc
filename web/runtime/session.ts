/**
 * onnxruntime-web glue shared by the worker and the Node tests: one InferenceSession per
 * model, wrapped as the rollout's RunStep. Runs are serialised per session (a second call
 * waits for the first), which onnxruntime-web requires.
 */
import type * as Ort from 'onnxruntime-web';
import type { ModelEntry } from '../core/manifest';
import type { RunStep, StepInputs, StepOutputs } from '../core/rollout';

export type OrtModule = typeof Ort;

export class SessionError extends Error {
  constructor(message: string) {
    super(message);
    this.name = 'SessionError';
  }
}

/** The feeds of one rollout's inputs: ort.Tensors over its own fixed buffers (no copy). */
interface Feeds {
  batch: number;
  phase: Float32Array;
  pose: Float32Array;
  control: Float32Array;
  h: Float32Array | undefined;
  c: Float32Array | undefined;
  feeds: Record<string, Ort.Tensor>;
}

/**
 * The step runner of one session. Input tensors wrap the rollout's own buffers (no copy), and
 * are made once per rollout: a rollout passes the same StepInputs (same typed arrays) every
 * frame, so its feeds are kept (by that object, checked against its arrays) and reused.
 */
export function stepRunner(ort: OrtModule, session: Ort.InferenceSession, model: ModelEntry): RunStep {
  const width = (name: string) => {
    const spec = model.inputs.find((t) => t.name === name);
    return spec ? (spec.shape[spec.shape.length - 1] as number) : 0;
  };
  const wPhase = width('phase'), wPose = width('pose'), wControl = width('control');
  const layers = model.state?.layers ?? 0, hidden = model.state?.hidden ?? 0;
  const made = new WeakMap<StepInputs, Feeds>(); // one entry per rollout (several groups may share a session)
  const feedsOf = (x: StepInputs): Record<string, Ort.Tensor> => {
    const f = made.get(x);
    if (f && f.batch === x.batch && f.phase === x.phase && f.pose === x.pose && f.control === x.control && f.h === x.h && f.c === x.c) return f.feeds;
    const b = x.batch;
    const feeds: Record<string, Ort.Tensor> = {
      phase: new ort.Tensor('float32', x.phase, [b, wPhase]),
      pose: new ort.Tensor('float32', x.pose, [b, wPose]),
      control: new ort.Tensor('float32', x.control, [b, wControl]),
    };
    if (model.state && x.h && x.c) {
      feeds.h = new ort.Tensor('float32', x.h, [layers, b, hidden]);
      feeds.c = new ort.Tensor('float32', x.c, [layers, b, hidden]);
    }
    made.set(x, { batch: b, phase: x.phase, pose: x.pose, control: x.control, h: x.h, c: x.c, feeds });
    return feeds;
  };
  let queue: Promise<unknown> = Promise.resolve();
  const runOnce = async (x: StepInputs): Promise<StepOutputs> => {
    const feeds = feedsOf(x);
    let r: Ort.InferenceSession.OnnxValueMapType;
    try {
      r = await session.run(feeds);
    } catch (e) {
      throw new SessionError(`${model.file}: run failed: ${(e as Error).message ?? e}`);
    }
    const out = (n: string) => {
      const t = r[n];
      if (!t) throw new SessionError(`${model.file}: output "${n}" missing`);
      return t.data as Float32Array;
    };
    return {
      next_phase: out('next_phase'), next_pose: out('next_pose'), next_cost: out('next_cost'), gating: out('gating'),
      ...(model.state ? { h_next: out('h_next'), c_next: out('c_next') } : {}),
    };
  };
  return (x) => {
    const p = queue.then(() => runOnce(x));
    queue = p.catch(() => undefined);
    return p;
  };
}
