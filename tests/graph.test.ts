/**
 * The plain-TypeScript ONNX interpreter (web/runtime/graph.ts) that steps a character's first
 * frames while onnxruntime's wasm starts: on every shipped model it runs, the same PyTorch
 * fixtures and tolerances as onnxruntime (parity.test.ts): one step, and the 300-frame closed
 * loop within 1 mm; it declines the recurrent model and whatever else it does not run with its
 * own error; and mutated or truncated files give that error or a graph, never anything else.
 */
import { readFileSync } from 'node:fs';
import { join } from 'node:path';
import fc from 'fast-check';
import { describe, expect, it } from 'vitest';
import { GraphError, graphRunner, parseGraph, runGraph } from '../web/runtime/graph';
import { catalog, checkClosedLoop, checkStep, MODELS } from './reference';

const models = [...catalog.models.values()];
const bytesOf = (file: string) => new Uint8Array(readFileSync(join(MODELS, file)));

describe('graph interpreter', () => {
  it('runs every shipped model but the recurrent one, which it declines with its own error', () => {
    const declined = models.filter((m) => {
      try {
        graphRunner(parseGraph(bytesOf(m.file), m.file), m);
        return false;
      } catch (e) {
        expect(e).toBeInstanceOf(GraphError);
        expect((e as Error).message).toMatch(new RegExp(`^${m.file}: `));
        return true;
      }
    });
    expect(declined.map((m) => m.id)).toEqual(models.filter((m) => m.state).map((m) => m.id));
    expect(declined.length).toBe(1);
  });

  describe.each(models.filter((m) => !m.state).map((m) => [m.id, m] as const))('%s', (_id, model) => {
    const run = () => graphRunner(parseGraph(bytesOf(model.file), model.file), model);
    it('one step matches PyTorch within the fixture tolerances', async () => {
      await checkStep(model, run());
    });
    it('closed loop over 300 frames: hands and feet within 1 mm of the Python rollout', async () => {
      await checkClosedLoop(model, run());
    });
  });

  it('names the file and the problem for what it cannot run', () => {
    const m = models.find((x) => x.id === catalog.manifest.default_view[0])!;
    const bytes = bytesOf(m.file);
    expect(() => parseGraph(bytes.subarray(0, 1000), 'cut.onnx')).toThrow(/^cut\.onnx: not an ONNX model \(field past the end/);
    expect(() => parseGraph(new TextEncoder().encode('<!doctype html><html>'), 'page.onnx')).toThrow(GraphError);
    expect(() => parseGraph(new Uint8Array(0), 'empty.onnx')).toThrow(/^empty\.onnx: not an ONNX model \(no graph/);
    const lstm = models.find((x) => x.state)!;
    expect(() => parseGraph(bytesOf(lstm.file), lstm.file)).toThrow(/operator LSTM is not one this runs/);
  });

  it('folds the constant part: the dequantised weights are made once, not per run', () => {
    const m = models.find((x) => x.id === catalog.manifest.default_view[0])!;
    const g = parseGraph(bytesOf(m.file), m.file);
    expect(g.nodes.some((n) => n.op === 'Cast')).toBe(false); // int8 -> float casts all folded
    expect(g.nodes.filter((n) => n.op === 'Gemm' || n.op === 'MatMul').length).toBeGreaterThan(10);
    const x = (w: number) => ({ float: true, data: new Float32Array(2 * w), dims: [2, w] });
    const inputs = Object.fromEntries(m.inputs.map((t) => [t.name, x(t.shape[t.shape.length - 1] as number)]));
    const out = runGraph(g, inputs);
    expect(out.next_pose.dims).toEqual([2, m.inputs.find((t) => t.name === 'pose')!.shape[1]]);
    expect(Array.from(out.gating.data).every(Number.isFinite)).toBe(true);
  });

  it('a mutated or truncated model file: a graph or GraphError, nothing else', () => {
    const m = models.find((x) => x.id === catalog.manifest.default_view[0])!;
    const bytes = bytesOf(m.file);
    let rejected = 0, parsed = 0;
    fc.assert(fc.property(
      fc.array(fc.tuple(fc.nat(bytes.length - 1), fc.integer({ min: 0, max: 255 })), { minLength: 1, maxLength: 8 }),
      fc.option(fc.nat(bytes.length), { nil: undefined }),
      (edits, cut) => {
        const b = bytes.slice(0, cut);
        for (const [i, v] of edits) if (i < b.length) b[i] = v;
        try {
          parseGraph(b, 'fuzzed.onnx');
          parsed++;
        } catch (e) {
          if (!(e instanceof GraphError)) throw e;
          expect((e as Error).message.startsWith('fuzzed.onnx: ')).toBe(true);
          rejected++;
        }
      },
    ), { numRuns: 60, seed: 2021 });
    expect(rejected + parsed).toBe(60);
    expect(rejected).toBeGreaterThan(0);
  });
});
