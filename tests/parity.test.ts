/**
 * The bridge between training/ and web/: the shipped manifest validates, every model it names
 * is there, and onnxruntime-web (wasm, in Node) reproduces the PyTorch reference: one step
 * within the per-output tolerances of its fixture, and the TypeScript closed loop (web/core
 * rollout) within 1 mm of the Python closed loop over 300 frames. Fixtures are written by
 * `python -m onerig export`; a missing one fails the suite.
 */
import { existsSync, readFileSync } from 'node:fs';
import { join } from 'node:path';
import { fileURLToPath } from 'node:url';
import Ajv2020 from 'ajv/dist/2020';
import * as ort from 'onnxruntime-web';
import { beforeAll, describe, expect, it } from 'vitest';
import { parseManifest, span, type Catalog } from '../web/core/manifest';
import { Rollout, type StepInputs } from '../web/core/rollout';
import { stepRunner } from '../web/runtime/session';

const ROOT = fileURLToPath(new URL('..', import.meta.url));
const MODELS = join(ROOT, 'public', 'models');
const FIXTURES = join(ROOT, 'tests', 'fixtures');
const readJson = (path: string) => JSON.parse(readFileSync(path, 'utf8'));

ort.env.wasm.numThreads = 1;
ort.env.logLevel = 'error';

const manifestJson = readJson(join(MODELS, 'manifest.json'));
const catalog: Catalog = parseManifest(manifestJson, 'public/models/manifest.json');
const models = [...catalog.models.values()];

function maxAbsDiff(a: ArrayLike<number>, b: ArrayLike<number>): number {
  expect(a.length).toBe(b.length);
  let m = 0;
  for (let i = 0; i < a.length; i++) m = Math.max(m, Math.abs(a[i] - b[i]));
  return Number.isNaN(m) ? Infinity : m;
}

describe('manifest', () => {
  it('validates against schemas/manifest.schema.json', () => {
    const ajv = new Ajv2020({ allErrors: true, strict: false });
    const validate = ajv.compile(readJson(join(ROOT, 'schemas', 'manifest.schema.json')));
    const ok = validate(manifestJson);
    expect(ok, ajv.errorsText(validate.errors)).toBe(true);
  });

  it('rejects a manifest that breaks the schema', () => {
    const ajv = new Ajv2020({ strict: false });
    const validate = ajv.compile(readJson(join(ROOT, 'schemas', 'manifest.schema.json')));
    const bad = structuredClone(manifestJson);
    delete bad.models[0].layout;
    expect(validate(bad)).toBe(false);
    expect(() => parseManifest({ ...manifestJson, version: 99 }, 'm.json')).toThrow(/^m\.json: version 99/);
  });

  it('names files and fixtures that all exist', () => {
    for (const m of models) {
      expect(existsSync(join(MODELS, m.file)), `${m.file} named in the manifest is missing`).toBe(true);
      expect(existsSync(join(FIXTURES, 'steps', `${m.id}.json`)), `step fixture of ${m.id} missing`).toBe(true);
      expect(existsSync(join(FIXTURES, 'rollouts', `${m.id}.json`)), `rollout fixture of ${m.id} missing`).toBe(true);
    }
    for (const rig of catalog.rigs.keys()) {
      expect(existsSync(join(FIXTURES, `features-${rig}.json`)), `feature fixture of ${rig} missing`).toBe(true);
    }
  });
});

const sessions = new Map<string, ort.InferenceSession>();
beforeAll(async () => {
  for (const m of models) {
    sessions.set(m.id, await ort.InferenceSession.create(readFileSync(join(MODELS, m.file)), {
      executionProviders: ['wasm'],
    }));
  }
}, 120_000);

const pushedBy = new Map<string, number>(); // model -> the largest push of its closed loop (m)

describe.each(models.map((m) => [m.id, m] as const))('%s', (id, model) => {
  it('one step matches PyTorch within the fixture tolerances', async () => {
    const fx = readJson(join(FIXTURES, 'steps', `${id}.json`));
    const f32 = (name: string) => Float32Array.from(fx.inputs[name].data as number[]);
    const x: StepInputs = { batch: fx.inputs.phase.shape[0], phase: f32('phase'), pose: f32('pose'), control: f32('control') };
    if (model.state) {
      x.h = f32('h');
      x.c = f32('c');
    }
    const out = (await stepRunner(ort, sessions.get(id)!, model)(x)) as unknown as Record<string, ArrayLike<number>>;
    for (const [name, tol] of Object.entries(fx.tolerance as Record<string, number>)) {
      const err = maxAbsDiff(out[name], fx.outputs[name].data);
      expect(err, `${name}: max abs diff ${err}`).toBeLessThanOrEqual(tol);
    }
  });

  it('closed loop over 300 frames: hands and feet within 1 mm of the Python rollout', async () => {
    const fx = readJson(join(FIXTURES, 'rollouts', `${id}.json`));
    const rig = catalog.rigs.get(model.rig)!.entry;
    const roll = new Rollout(model, catalog.layouts.get(id)!, rig, 1);
    roll.phase.set(fx.phase);
    roll.pose.set(fx.pose);
    const run = stepRunner(ort, sessions.get(id)!, model);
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
    pushedBy.set(id, pushed);
    expect(span(roll.layout.order.targets)).toBe(fx.targets[0].data.length);
  });
});

describe('the aim integral in the parity rollouts', () => {
  it('pushes a stalled hand in some of them, so the comparison above covers it', () => {
    const withIt = models.filter((m) => m.aim_integral);
    expect(withIt.length, 'models stepping with the integral').toBeGreaterThan(0);
    expect(pushedBy.size, 'every closed loop ran').toBe(models.length);
    expect(withIt.filter((m) => (pushedBy.get(m.id) ?? 0) > 0.01).length).toBeGreaterThan(0);
  });
});
