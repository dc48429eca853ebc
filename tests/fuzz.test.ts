/**
 * Property-based fuzzing of the TypeScript loaders (fast-check) on damaged copies of the real
 * files: the five bundled rigs and the shipped manifest, as text (parseRigText,
 * parseManifestText: what a fetched or opened file goes through) and as decoded data (parseRig,
 * parseManifest: what callers that already hold objects hand over, NaN, Infinity and cyclic
 * objects included), and the default view's first model file at the byte level (parseGraph and
 * one step: the worker's graph interpreter, web/runtime/graph.ts). The contract for every input:
 *   - accepted: the result is usable as the runtime uses it, with finite numbers throughout
 *     (a rig's rest pose and bone lengths; for a manifest, every model's rollout buffers, drawn
 *     bones, hand targets and autoplay targets), or
 *   - rejected with the project's own error (RigError, ManifestError, GraphError) whose message is one line
 *     starting with the file's name,
 * and nothing else: no other exception, no NaN, no input slower than SLOW_MS.
 *
 * Fast profile (`npm test`): FAST_RUNS inputs per loader, seed 2021, so every run of the suite
 * tries the same inputs (as the Python profile's derandomize does). Long profile: `npm run
 * fuzz:long` (FUZZ_RUNS=10000, FUZZ_SEED=2021 unless set), whose counts docs/hardening.md gives.
 * FUZZ_SEED=<integer> tries other inputs, or replays a run (fast-check prints the seed of a failure).
 */
import { readdirSync, readFileSync } from 'node:fs';
import { join } from 'node:path';
import { fileURLToPath } from 'node:url';
import fc from 'fast-check';
import { describe, expect, it } from 'vitest';
import { Autoplay } from '../web/core/autoplay';
import { type Catalog, ManifestError, parseManifest, parseManifestText } from '../web/core/manifest';
import { DrawnHands, PoseToBones } from '../web/core/pose';
import { Rollout } from '../web/core/rollout';
import { parseRig, parseRigText, type Rig, RigError } from '../web/rig';
import { GraphError, graphRunner, parseGraph, runGraph } from '../web/runtime/graph';
import { type Damaged, damagedBytes, damagedText, mutated } from './fuzz/mutate';

const ROOT = fileURLToPath(new URL('..', import.meta.url));
const RIG_DIR = join(ROOT, 'training', 'onerig', 'rigs');
const RIG_FILES = readdirSync(RIG_DIR).filter((f) => /^R\d+\.json$/.test(f)).sort();
const MANIFEST = join(ROOT, 'public', 'models', 'manifest.json');

const FAST_RUNS = 100;
const RUNS = Number(process.env.FUZZ_RUNS ?? FAST_RUNS);
const SEED = Number(process.env.FUZZ_SEED ?? 2021);
if (!Number.isSafeInteger(SEED)) throw new Error(`FUZZ_SEED must be an integer, not ${JSON.stringify(process.env.FUZZ_SEED)}`);
const SLOW_MS = 2000;

const read = (p: string) => readFileSync(p, 'utf8');
const rigTexts = RIG_FILES.map((f) => read(join(RIG_DIR, f)));
const manifestText = read(MANIFEST);
/** the default view's first model: the file the graph interpreter runs first on the page */
const stepCatalog = parseManifestText(manifestText, 'manifest.json');
const stepModel = stepCatalog.models.get(stepCatalog.manifest.default_view[0])!;
const stepBytes = new Uint8Array(readFileSync(join(ROOT, 'public', 'models', stepModel.file)));

type Outcome = 'accepted' | 'rejected';

// ---- the oracle: what "a valid result" means -------------------------------------------------

function finite(what: string, values: ArrayLike<number>): void {
  for (let i = 0; i < values.length; i++) {
    if (!Number.isFinite(values[i])) throw new Error(`accepted, but ${what}[${i}] is ${values[i]}`);
  }
}

/** A parsed rig the runtime can draw: finite geometry, roles that resolve, limbs that bend. */
function checkRig(rig: Rig): void {
  if (rig.numJoints < 1 || rig.parents.length !== rig.numJoints) throw new Error('accepted, but the joint tables disagree');
  rig.parents.forEach((p, j) => {
    if (p >= j) throw new Error(`accepted, but joint ${j} has parent ${p}`);
  });
  finite('offsets', rig.offsets);
  finite('rest positions', rig.restPositions());
  finite('bone lengths', rig.boneLengths);
  finite('dof limits', rig.dofs.flatMap((d) => [d.lo, d.hi]));
  finite('height', [rig.height, rig.avgBoneLength]);
  void [rig.keyJoints, rig.selectedJoints, rig.spine];
  new PoseToBones(rig, { width: 12 * rig.numJoints, pos: { start: 0, stop: 3 * rig.numJoints },
    rot: { start: 3 * rig.numJoints, stop: 9 * rig.numJoints }, vel: { start: 9 * rig.numJoints, stop: 12 * rig.numJoints } });
}

/** Every model of a parsed manifest set up as the worker and the view set it up, all finite. */
function checkCatalog(cat: Catalog): void {
  for (const { rig } of cat.rigs.values()) checkRig(rig);
  const p = [0, 0, 0];
  for (const [id, model] of cat.models) {
    const { entry, rig } = cat.rigs.get(model.rig)!;
    const layout = cat.layouts.get(id)!;
    const r = new Rollout(model, layout, entry, 1);
    finite(`${id} start phase`, r.phase);
    finite(`${id} start pose`, r.pose);
    finite(`${id} home control`, r.control);
    const drawn = new DrawnHands(rig, layout, entry.key, 1);
    drawn.update(r.pose);
    finite(`${id} drawn hands`, drawn.hands);
    const auto = new Autoplay(entry.reach, model.fps, 1);
    for (let f = 0; f < 3 * model.fps; f += 7) {
      auto.tick(f, (h, t) => {
        if (t) {
          finite(`${id} autoplay target`, t);
          r.setHandTarget(0, h, t);
        } else r.homeHand(0, h);
      });
    }
    p[0] = entry.reach.centre[0] + 0.3; p[1] = entry.reach.centre[1]; p[2] = entry.reach.centre[2] + 0.3;
    r.setHandTarget(0, 0, p);
    finite(`${id} control after a target`, r.control);
    if (!(entry.reach.contact_radius > 0)) throw new Error(`accepted, but ${id}'s contact radius is ${entry.reach.contact_radius}`);
  }
}

// ---- the contract --------------------------------------------------------------------------------

/** Run one loader on one input: its outcome, or an Error naming what broke the contract. */
function classify(run: () => void, where: string): Outcome {
  const t0 = performance.now();
  let outcome: Outcome;
  try {
    run();
    outcome = 'accepted';
  } catch (e) {
    if (!(e instanceof RigError || e instanceof ManifestError || e instanceof GraphError)) {
      throw new Error(`not the project's error: ${e instanceof Error ? `${e.name}: ${e.message}` : String(e)}`.slice(0, 500));
    }
    if (/[\n\r\u2028\u2029]/.test(e.message)) throw new Error(`a message of several lines: ${e.message.slice(0, 300)}`);
    if (!e.message.startsWith(`${where}: `)) throw new Error(`a message that does not name ${where}: ${e.message.slice(0, 300)}`);
    if (e.message.length > 1000) throw new Error(`a message of ${e.message.length} characters: ${e.message.slice(0, 300)}`);
    outcome = 'rejected';
  }
  const ms = performance.now() - t0;
  if (ms > SLOW_MS) throw new Error(`took ${ms.toFixed(0)} ms`);
  return outcome;
}

interface Loader {
  name: string;
  input: fc.Arbitrary<Damaged<unknown>>;
  run: (x: Damaged<unknown>) => Outcome;
}

/** A parsed step graph runs one step of the model's start frame (two characters), as the worker
 * first runs it: its outputs as wide as the manifest says. A file damaged into another valid
 * graph may compute anything (its weights are the file's; the worker checks the file's sha256
 * first), so finite outputs are not asked for. */
function checkGraph(bytes: Uint8Array, where: string): void {
  const graph = parseGraph(bytes, where);
  graphRunner(graph, stepModel); // its inputs are the model's
  const r = new Rollout(stepModel, stepCatalog.layouts.get(stepModel.id)!, stepCatalog.rigs.get(stepModel.rig)!.entry, 2);
  const t = (data: Float32Array) => ({ float: true, data, dims: [2, data.length / 2] });
  const out = runGraph(graph, { phase: t(r.phase), pose: t(r.pose), control: t(r.control) });
  const pose = out.next_pose;
  if (!pose || pose.data.length !== r.pose.length) throw new Error(`accepted, but next_pose has ${pose?.data.length} values, not ${r.pose.length}`);
}

const rigWhere = 'R.json', manifestWhere = 'manifest.json', graphWhere = 'step.onnx';
const LOADERS: Loader[] = [
  {
    name: 'rig file (parseRigText)',
    input: fc.oneof(...rigTexts.map((t) => damagedText(JSON.parse(t)))),
    run: ({ value }) => classify(() => checkRig(parseRigText(value as string, rigWhere)), rigWhere),
  },
  {
    name: 'rig data (parseRig)',
    input: fc.oneof(...rigTexts.map((t) => mutated(JSON.parse(t), true))),
    run: ({ value }) => classify(() => checkRig(parseRig(value, rigWhere)), rigWhere),
  },
  {
    name: 'manifest file (parseManifestText)',
    input: damagedText(JSON.parse(manifestText)),
    run: ({ value }) => classify(() => checkCatalog(parseManifestText(value as string, manifestWhere)), manifestWhere),
  },
  {
    name: 'manifest data (parseManifest)',
    input: mutated(JSON.parse(manifestText), true),
    run: ({ value }) => classify(() => checkCatalog(parseManifest(value, manifestWhere)), manifestWhere),
  },
  {
    name: 'step graph (parseGraph, one step)',
    input: damagedBytes(stepBytes),
    run: ({ value }) => classify(() => checkGraph(value as Uint8Array, graphWhere), graphWhere),
  },
];

const counts: Record<string, { tried: number; accepted: number; rejected: number; other: number; ms: number }> = {};

describe(`fuzzed loaders (${RUNS} inputs each, seed ${SEED})`, () => {
  it('the real files are accepted', () => {
    for (const t of rigTexts) expect(() => checkRig(parseRigText(t, rigWhere))).not.toThrow();
    expect(() => checkCatalog(parseManifestText(manifestText, manifestWhere))).not.toThrow();
    expect(() => checkGraph(stepBytes, graphWhere)).not.toThrow();
  });

  for (const loader of LOADERS) {
    it(`${loader.name}: a usable result or the project's error, nothing else`, async () => {
      const c = (counts[loader.name] = { tried: 0, accepted: 0, rejected: 0, other: 0, ms: 0 });
      const t0 = performance.now();
      let shrinking = false;
      try {
        let n = 0;
        await fc.assert(fc.asyncProperty(loader.input, async (x) => {
          // a turn of the event loop now and then: a long profile's minute of inputs would
          // otherwise hold up the test runner's own messages (it times out on them)
          if (++n % 50 === 0) await new Promise((r) => setImmediate(r));
          try {
            const outcome = loader.run(x);
            if (!shrinking) {
              c.tried++;
              c[outcome]++;
            }
          } catch (e) {
            if (!shrinking) {
              c.tried++;
              c.other++;
            }
            shrinking = true; // from here on fast-check looks for the smallest such input
            throw e;
          }
        }), { numRuns: RUNS, seed: SEED, endOnFailure: false });
      } finally {
        c.ms = performance.now() - t0;
      }
      expect(c.other).toBe(0);
      expect(c.tried).toBe(RUNS);
    }, Math.max(30_000, RUNS * 20));
  }

  // what the fuzzing found in the loaders as they were, kept as plain cases
  const rig = () => JSON.parse(rigTexts[0]), manifest = () => JSON.parse(manifestText);
  const cyclic = rig();
  cyclic.joints[6].parent = cyclic.joints[6];
  const found: [string, () => unknown, RegExp][] = [
    ['a value holding itself in a rig', () => parseRig(cyclic, rigWhere), /^R\.json: joint 'mixamorig:HeadTop_End' has invalid parent \{'name': /],
    ['a long name in a message', () => parseRig({ ...rig(), version: 'v'.repeat(5000) }, rigWhere), /^R\.json: unsupported version 'v+\.\.\. \(expected 1\)$/],
    // the JSON engine quotes the text near its error: a carriage return there stays on one line
    ['a carriage return near a JSON error', () => parseRigText('{"format":\ronerig.rig"}', rigWhere), /^R\.json: not readable JSON \([^\r\n]*\\r[^\r\n]*\)$/],
    ['deep nesting in a rig', () => parseRig({ ...rig(), version: JSON.parse('['.repeat(1e5) + ']'.repeat(1e5)) }, rigWhere),
      /^R\.json: unsupported version \[{9}\.\.\.\]{9} \(expected 1\)$/],
    ['an offset too large to add up', () => {
      const d = rig();
      d.joints[1].offset = [1e300, 0, 0];
      return parseRig(d, rigWhere);
    }, /^R\.json: joint 'mixamorig:Spine' offset is more than 10000 m$/],
    ['a string in a start pose', () => {
      const d = manifest();
      d.rigs.R5.start.pose[0] = ':';
      return parseManifest(d, manifestWhere);
    }, /^manifest\.json: rigs\.R5: start\.pose must have 384 values of at most 10000$/],
    ['1e999 (Infinity) in a start pose', () => parseManifestText(manifestText.replace(/"pose": \[\s*0\.0/, '"pose": [1e999'), manifestWhere),
      /^manifest\.json: rigs\.R1: start\.pose must have 372 values/],
    ['a cycle in a manifest', () => {
      const d = manifest();
      d.format = d;
      return parseManifest(d, manifestWhere);
    }, /^manifest\.json: format is a cyclic or too deeply nested value, expected "onerig\.manifest"$/],
    ['a model that is not an object', () => {
      const d = manifest();
      d.models[3] = null;
      return parseManifest(d, manifestWhere);
    }, /^manifest\.json: models\[3\]: not an object$/],
    ['a model file outside models/', () => {
      const d = manifest();
      d.models[0].file = '../../secret.onnx';
      return parseManifest(d, manifestWhere);
    }, /^manifest\.json: models\[0\] \(R1-fc-cat-rbf-moe-E1\): file must be a plain \.onnx file name$/],
  ];
  for (const [what, run, message] of found) {
    it(`refuses ${what} with one line`, () => {
      expect(run).toThrow(message);
      expect(() => classify(run, what.includes('manifest') || what.includes('model') || what.includes('start pose') ? manifestWhere : rigWhere)).not.toThrow();
    });
  }

  it('counts', () => {
    const rows = Object.entries(counts).map(([n, c]) => `| ${n} | ${c.tried} | ${c.accepted} | ${c.rejected} | ${c.other} | ${(c.ms / 1000).toFixed(1)} s |`);
    console.log(['| loader | inputs | accepted | rejected (project error) | anything else | time |', '| --- | ---: | ---: | ---: | ---: | ---: |', ...rows].join('\n'));
    // every loader is exercised on both sides of the contract
    for (const [n, c] of Object.entries(counts)) expect(c.rejected, `${n}: rejected inputs`).toBeGreaterThan(0);
  });
});
