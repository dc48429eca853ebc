/**
 * The bridge between training/ and web/: the shipped manifest validates, every model it names
 * is there, and onnxruntime-web (wasm, in Node) reproduces the PyTorch reference: one step
 * within the per-output tolerances of its fixture, and the TypeScript closed loop (web/core
 * rollout) within 1 mm of the Python closed loop over 300 frames. Fixtures are written by
 * `python -m onerig export`; a missing one fails the suite.
 */
import { existsSync, readFileSync } from 'node:fs';
import { join } from 'node:path';
import Ajv2020 from 'ajv/dist/2020';
import * as ort from 'onnxruntime-web';
import { beforeAll, describe, expect, it } from 'vitest';
import { parseManifest, span } from '../web/core/manifest';
import { Rollout } from '../web/core/rollout';
import { stepRunner } from '../web/runtime/session';
import { catalog, checkClosedLoop, checkStep, FIXTURES, manifestJson, MODELS, readJson, ROOT } from './reference';

ort.env.wasm.numThreads = 1;
ort.env.logLevel = 'error';

const models = [...catalog.models.values()];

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
    await checkStep(model, stepRunner(ort, sessions.get(id)!, model));
  });

  it('closed loop over 300 frames: hands and feet within 1 mm of the Python rollout', async () => {
    pushedBy.set(id, await checkClosedLoop(model, stepRunner(ort, sessions.get(id)!, model)));
    const roll = new Rollout(model, catalog.layouts.get(id)!, catalog.rigs.get(model.rig)!.entry, 1);
    expect(span(roll.layout.order.targets)).toBe(readJson(join(FIXTURES, 'rollouts', `${id}.json`)).targets[0].data.length);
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
