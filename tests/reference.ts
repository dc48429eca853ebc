/**
 * The PyTorch reference's fixtures (tests/fixtures/steps, tests/fixtures/rollouts, written by
 * `python -m onerig export`) checked against any RunStep: onnxruntime's (parity.test.ts) and the
 * plain-TypeScript graph interpreter's (graph.test.ts) are held to the same tolerances.
 */
import { readFileSync } from 'node:fs';
import { join } from 'node:path';
import { fileURLToPath } from 'node:url';
import { expect } from 'vitest';
import { parseManifest, type Catalog, type ModelEntry } from '../web/core/manifest';
import { Rollout, type RunStep, type StepInputs } from '../web/core/rollout';

export const ROOT = fileURLToPath(new URL('..', import.meta.url));
export const MODELS = join(ROOT, 'public', 'models');
export const FIXTURES = join(ROOT, 'tests', 'fixtures');
export const readJson = (path: string) => JSON.parse(readFileSync(path, 'utf8'));
export const manifestJson = readJson(join(MODELS, 'manifest.json'));
export const catalog: Catalog = parseManifest(manifestJson, 'public/models/manifest.json');

export function maxAbsDiff(a: ArrayLike<number>, b: ArrayLike<number>): number {
  expect(a.length).toBe(b.length);
  let m = 0;
  for (let i = 0; i < a.length; i++) m = Math.max(m, Math.abs(a[i] - b[i]));
  return Number.isNaN(m) ? Infinity : m;
}

/** One step of the model's step fixture: every output within its tolerance. */
export async function checkStep(model: ModelEntry, run: RunStep): Promise<void> {
  const fx = readJson(join(FIXTURES, 'steps', `${model.id}.json`));
  const f32 = (name: string) => Float32Array.from(fx.inputs[name].data as number[]);
  const x: StepInputs = { batch: fx.inputs.phase.shape[0], phase: f32('phase'), pose: f32('pose'), control: f32('control') };
  if (model.state) {
    x.h = f32('h');
    x.c = f32('c');
  }
  const out = (await run(x)) as unknown as Record<string, ArrayLike<number>>;
  for (const [name, tol] of Object.entries(fx.tolerance as Record<string, number>)) {
    const err = maxAbsDiff(out[name], fx.outputs[name].data);
    expect(err, `${name}: max abs diff ${err}`).toBeLessThanOrEqual(tol);
  }
}

/**
 * The model's rollout fixture replayed through web/core's Rollout: the hands and feet within the
 * fixture's tolerance (1 mm) of the Python closed loop on every frame, the aim integral's push
 * too. Returns the largest push (m).
 */
export async function checkClosedLoop(model: ModelEntry, run: RunStep): Promise<number> {
  const fx = readJson(join(FIXTURES, 'rollouts', `${model.id}.json`));
  const rig = catalog.rigs.get(model.rig)!.entry;
  const roll = new Rollout(model, catalog.layouts.get(model.id)!, rig, 1);
  roll.phase.set(fx.phase);
  roll.pose.set(fx.pose);
  const changes: { frame: number; data: number[] }[] = fx.targets;
  const expected: number[][] = fx.key_positions;
  const got = new Float64Array(12);
  let worst = 0, worstFrame = 0, worstPush = 0, pushed = 0;
  let next = 0;
  // the hands' aim integral (web/core/aim.ts) against onerig.eval.aim: the push of every step
  const pushes: number[][] = fx.aim_push_m;
  expect(pushes.length, 'the fixture has the push of every step iff the model has the integral')
    .toBe(model.aim_integral ? fx.frames : 0);
  for (let t = 0; t < fx.frames; t++) {
    // frame t's targets drive the step from frame t to t + 1, as in onerig.eval.closed_loop
    while (next < changes.length && changes[next].frame <= t) roll.setTargets(0, changes[next++].data);
    if (t > 0) {
      for (let k = 0; k < 4; k++) roll.keyPosition(0, k, got, 3 * k);
      const err = maxAbsDiff(got, expected[t]);
      if (err > worst) [worst, worstFrame] = [err, t];
    }
    if (t + 1 < fx.frames) {
      await roll.step(run);
      if (roll.aim) {
        for (let k = 0; k < 2; k++) {
          const p = roll.aim.push, len = Math.hypot(p[3 * k], p[3 * k + 1], p[3 * k + 2]);
          worstPush = Math.max(worstPush, Math.abs(len - pushes[t][k]));
          pushed = Math.max(pushed, len);
        }
      }
    }
  }
  expect(worst, `worst key-joint difference ${worst.toExponential(2)} m at frame ${worstFrame}`)
    .toBeLessThanOrEqual(fx.tolerance_m);
  expect(worstPush, `worst push difference ${worstPush.toExponential(2)} m`).toBeLessThanOrEqual(fx.tolerance_m);
  return pushed;
}
