/**
 * The API reports the hands the page draws. Every model of the shipped manifest stands in one
 * OneRigView (the stage stubbed: no WebGL in Node; the mannequins and gizmos are the real
 * three.js objects), driven by the real simulation worker run in this process (onnxruntime-web,
 * wasm). Over a short closed loop reaching for targets in front of each character, at every
 * frame: handPositions (and pose at the hands) equal the world positions of the drawn hand
 * meshes, and the worker's hand distances and contact events are those of the drawn hands.
 */
import { readFileSync } from 'node:fs';
import { join } from 'node:path';
import { fileURLToPath } from 'node:url';
import { Object3D, Scene, Vector3 } from 'three';
import { afterAll, beforeAll, describe, expect, it, vi } from 'vitest';
import type { OneRigView as View } from '../web/app/view';
import { parseManifest } from '../web/core/manifest';
import type { SimClient as Client } from '../web/runtime/client';
import { page, serveModels } from './inprocess';

/** render callbacks the view registers on its stage; the test calls them to draw a frame */
const stage = vi.hoisted(() => ({ renders: [] as ((dt: number, time: number) => void)[] }));

vi.mock('../web/render/scene', async (importActual) => {
  const actual = await importActual<typeof import('../web/render/scene')>();
  return {
    ...actual,
    createStage: () => ({
      scene: new Scene(),
      onFrame: (fn: (dt: number, time: number) => void) => {
        stage.renders.push(fn);
        return () => stage.renders.splice(stage.renders.indexOf(fn), 1);
      },
      start() {}, stop() {}, dispose() {}, frame() {}, invalidate() {}, willRender: true, sun: { castShadow: true },
    }),
  };
});

const ROOT = fileURLToPath(new URL('..', import.meta.url));
const MODELS = join(ROOT, 'public', 'models');
const MODELS_URL = 'http://models.test/';
const catalog = parseManifest(JSON.parse(readFileSync(join(MODELS, 'manifest.json'), 'utf8')), 'manifest.json');
const ids = [...catalog.models.keys()];
const FRAMES = 60;
const TOL = 1e-5; // m

type Vec3 = [number, number, number];

let view: View;

beforeAll(async () => {
  serveModels(MODELS_URL, MODELS, vi.stubGlobal);
  await import('../web/runtime/worker');
  const { OneRigView } = await import('../web/app/view');
  const { SimClient } = await import('../web/runtime/client');
  const client: Client = new SimClient(page as unknown as Worker);
  view = new OneRigView({} as HTMLElement, {
    modelsUrl: MODELS_URL, ortUrl: '', backend: 'wasm', threads: 1, interactive: false, client,
  });
  await view.ready;
  await view.pause(); // frames only when stepped
  await view.setModels(ids);
}, 300_000);

afterAll(async () => {
  await view?.dispose();
  vi.unstubAllGlobals();
});

const dist = (a: ArrayLike<number>, b: ArrayLike<number>) => Math.hypot(a[0] - b[0], a[1] - b[1], a[2] - b[2]);
const median = (xs: number[]) => [...xs].sort((a, b) => a - b)[Math.floor(xs.length / 2)];

describe('the API reports the drawn hands', () => {
  it(`for every model, at each of ${FRAMES} frames of reaching`, async () => {
    const chars = view.characters();
    expect(chars.map((c) => c.model)).toEqual(ids);
    // the drawn hand meshes of each character (its placement group holds its mannequin)
    const roots = view.stage.scene.children;
    expect(roots.length).toBe(chars.length);
    const hands = chars.map((c, i) => {
      expect(roots[i].position.toArray()).toEqual(view.rootPosition(c.id));
      const mannequin = roots[i].children.find((o) => o.name.startsWith('mannequin:'))!;
      return [mannequin.getObjectByName('left_hand')!, mannequin.getObjectByName('right_hand')!] as [Object3D, Object3D];
    });
    // targets in front of each character, from its rig's reach cylinder (root space = world - placement)
    const setTargets = async (height: number, side: number) => {
      for (const c of chars) {
        const { reach } = view.slotInfo(c.id).entry, root = view.rootPosition(c.id);
        const r = reach.radii[0], y = reach.height[0] + height * (reach.height[1] - reach.height[0]);
        const at = (x: number): Vec3 => [root[0] + reach.centre[0] + x * r, y, root[2] + reach.centre[2] + Math.sqrt(1 - x * x) * r];
        await view.setTarget(c.id, 'left', at(side));
        await view.setTarget(c.id, 'right', at(-side));
      }
    };
    const events = new Map<string, number>(); // `${id} ${hand} ${frame}` -> count
    const off = view.on('contact', (e) => {
      const k = `${e.id} ${e.hand} ${e.frame}`;
      events.set(k, (events.get(k) ?? 0) + 1);
    });
    const gaps = chars.map(() => [] as number[]); // per character: |reported - drawn| of both hands, every frame
    const poseGaps = chars.map(() => 0); // pose() at the hands vs handPositions()
    const distGaps = chars.map(() => 0); // the worker's hand distances vs the drawn hands'
    const missed: string[] = [];
    const inside = chars.map(() => [false, false]);
    const v = new Vector3();
    let frame = 0;
    for (let t = 0; t <= FRAMES; t++) {
      if (t === 1) await setTargets(0.5, 0.35);
      if (t === FRAMES / 2) await setTargets(0.75, 0.15);
      if (t > 0) frame = await view.step(1);
      for (const draw of stage.renders) draw(1 / 60, t / 60); // one rendered frame: the view draws
      chars.forEach((c, i) => {
        const reported = view.handPositions(c.id), pose = view.pose(c.id), targets = view.targets(c.id);
        const { entry, dist: d } = view.slotInfo(c.id);
        for (const h of [0, 1] as const) {
          const drawn = hands[i][h].getWorldPosition(v).toArray();
          gaps[i].push(dist(reported[h], drawn));
          poseGaps[i] = Math.max(poseGaps[i], dist(pose.positions[entry.key[h]], reported[h]));
          if (t === 0) continue; // the worker's distances and contacts come with frames
          const want = dist(drawn, targets[h]);
          distGaps[i] = Math.max(distGaps[i], Math.abs(d[h] - want));
          const now = want < entry.reach.contact_radius, edge = Math.abs(want - entry.reach.contact_radius) < TOL;
          const hand = h === 0 ? 'left' : 'right', fired = events.get(`${c.id} ${hand} ${frame}`) ?? 0;
          if (!edge && fired !== (now && !inside[i][h] ? 1 : 0)) missed.push(`${c.model} ${hand} frame ${frame}: ${fired} contact events, drawn hand ${want.toFixed(3)} m from its target`);
          inside[i][h] = now;
        }
      });
    }
    off();
    const fmt = (i: number) => `${chars[i].model}: median ${median(gaps[i]).toExponential(2)} m, max ${Math.max(...gaps[i]).toExponential(2)} m`;
    const over = (g: number[]) => chars.map((c, i) => [c.model, g[i]] as const).filter(([, x]) => x > TOL)
      .map(([m, x]) => `${m}: ${x.toExponential(2)} m`);
    expect.soft(chars.map((_, i) => i).filter((i) => Math.max(...gaps[i]) > TOL).map(fmt), 'handPositions vs the drawn hand meshes').toEqual([]);
    expect.soft(over(poseGaps), 'pose() at the hands vs handPositions').toEqual([]);
    expect.soft(over(distGaps), 'worker hand distances vs the drawn hands').toEqual([]);
    expect.soft(missed.slice(0, 20), `contact events vs the drawn hands (${missed.length} frames wrong)`).toEqual([]);
    // the loop reached: some drawn hands touched their targets
    expect([...events.values()].reduce((a, b) => a + b, 0)).toBeGreaterThan(0);
  }, 300_000);
});
