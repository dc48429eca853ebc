/**
 * 10,000-frame closed loop of every shipped model (onnxruntime-web, wasm, in Node; the page's
 * own Rollout and drawn pose): targets anywhere in the rig's reach volume (random radius between
 * and on both radii, height of the cylinder, front +-90 degrees, seeded), one hand at a time,
 * held 60-150 frames, alternating with home. Every frame the pose is finite, the root stays
 * under the character, and the drawn hand (what the page shows) is within its arm's reach of
 * the drawn shoulder. The hand the model places is checked against the shoulder it places with
 * SLACK: the decoded positions do not keep bone lengths, and some shipped models stretch the
 * arm by up to 0.63 m (FC-CAT E3 on R3, measured with this test), so the bound only catches a
 * model that drifts off or explodes. Reported: the random targets the drawn hand touched, and
 * the stretch.
 */
import { readFileSync } from 'node:fs';
import { join } from 'node:path';
import { fileURLToPath } from 'node:url';
import * as ort from 'onnxruntime-web';
import { beforeAll, describe, expect, it } from 'vitest';
import { offgridPoint, rng } from '../web/core/autoplay';
import { parseManifest } from '../web/core/manifest';
import { PoseToBones } from '../web/core/pose';
import { Rollout } from '../web/core/rollout';
import { stepRunner } from '../web/runtime/session';

const ROOT = fileURLToPath(new URL('..', import.meta.url));
const MODELS = join(ROOT, 'public', 'models');
const FRAMES = 10_000;
const SLACK = 0.75; // m beyond the arm's chain length (see above)

ort.env.wasm.numThreads = 1;
ort.env.logLevel = 'error';

const catalog = parseManifest(JSON.parse(readFileSync(join(MODELS, 'manifest.json'), 'utf8')), 'manifest.json');
const models = [...catalog.models.values()];
const sessions = new Map<string, ort.InferenceSession>();

beforeAll(async () => {
  for (const m of models) {
    sessions.set(m.id, await ort.InferenceSession.create(readFileSync(join(MODELS, m.file)), { executionProviders: ['wasm'] }));
  }
}, 120_000);

describe.each(models.map((m) => [m.id, m] as const))('%s', (id, model) => {
  it(`stays finite and within arm's reach over ${FRAMES} frames`, async () => {
    const { rig, entry } = catalog.rigs.get(model.rig)!;
    const layout = catalog.layouts.get(id)!;
    const roll = new Rollout(model, layout, entry, 1);
    const run = stepRunner(ort, sessions.get(id)!, model);
    const bones = new PoseToBones(rig, layout.pose);
    const j = rig.numJoints, pos = new Float64Array(3 * j), rot = new Float64Array(9 * j);
    const chain = (from: string, to: string) => {
      let n = 0;
      for (let i = rig.role(to); i !== rig.role(from); i = rig.parents[i]) {
        n += Math.hypot(rig.offsets[3 * i], rig.offsets[3 * i + 1], rig.offsets[3 * i + 2]);
      }
      return n;
    };
    const arms = (['left', 'right'] as const).map((s) => ({
      shoulder: rig.role(`${s}_upper_arm`), hand: rig.role(`${s}_hand`), length: chain(`${s}_upper_arm`, `${s}_hand`),
    }));
    const r = entry.reach, rand = rng(2021), goal = new Float64Array(3);
    const hand = new Float64Array(3), po = layout.pose.pos.start;
    let next = 0, out = false, worst = 0, worstRoot = 0, touched = 0, spawned = 0, active: 0 | 1 = 0, touching = false;
    let short = 0;
    for (let f = 0; f < FRAMES; f++) {
      if (f === next) {
        out = !out;
        roll.homeHand(0, 0);
        roll.homeHand(0, 1);
        if (out) {
          offgridPoint(r, rand, goal);
          active = goal[0] >= 0 ? 0 : 1; // the nearer hand (+X is the character's left)
          roll.setHandTarget(0, active, goal);
          spawned++;
          touching = false;
        }
        next = f + 60 + Math.floor(rand() * 91);
      }
      await roll.step(run);
      // onnxruntime's wasm run resolves on microtasks: let the event loop poll now and then, or
      // the test runner's own messages to this worker wait past their 60 s timeout
      if (f % 200 === 0) await new Promise((resolve) => setImmediate(resolve));
      let sum = 0;
      for (let i = 0; i < roll.pose.length; i++) sum += roll.pose[i];
      expect(Number.isFinite(sum), `frame ${f}: the pose is not finite`).toBe(true);
      bones.run(roll.pose, 0, pos, rot);
      for (const [k, arm] of arms.entries()) {
        roll.keyPosition(0, k, hand);
        const s = 3 * arm.shoulder, ms = po + s, p = roll.pose;
        const d = Math.hypot(hand[0] - p[ms], hand[1] - p[ms + 1], hand[2] - p[ms + 2]);
        worst = Math.max(worst, d - arm.length);
        const h = 3 * arm.hand;
        short = Math.max(short, Math.hypot(pos[h] - hand[0], pos[h + 1] - hand[1], pos[h + 2] - hand[2]));
        const drawn = Math.hypot(pos[h] - pos[s], pos[h + 1] - pos[s + 1], pos[h + 2] - pos[s + 2]);
        expect(drawn, `frame ${f}: the drawn arm is longer than the rig's`).toBeLessThanOrEqual(arm.length + 1e-4);
      }
      worstRoot = Math.max(worstRoot, Math.hypot(pos[0], pos[2]));
      if (out && !touching) {
        const o = layout.control.targetPos.start + 3 * active, h = 3 * arms[active].hand;
        const c = roll.control;
        if (Math.hypot(pos[h] - c[o], pos[h + 1] - c[o + 1], pos[h + 2] - c[o + 2]) < r.contact_radius) {
          touched++;
          touching = true;
        }
      }
    }
    expect(worst, `the model's hand went ${worst.toFixed(3)} m beyond its arm's reach`).toBeLessThan(SLACK);
    expect(worstRoot, 'the root left the character (m, horizontal)').toBeLessThan(0.5);
    // reported, not a bound: how many of the random targets the drawn hand touched
    console.log(`${id}: ${touched} of ${spawned} random targets touched; the model's hand at most ${worst.toFixed(3)} m `
      + `beyond its arm's length from its shoulder; the drawn hand at most ${short.toFixed(3)} m from the model's`);
  }, 300_000);
});
