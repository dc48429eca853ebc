/**
 * The demo page in Chromium: loads clean, a click places a target that the hand reaches,
 * the screenshot is not blank, and the WebGPU path agrees with wasm (or falls back to it).
 */
import { writeFileSync } from 'node:fs';
import { join } from 'node:path';
import type { Browser, Page } from 'playwright-core';
import { PNG } from 'pngjs';
import { afterAll, beforeAll, describe, expect, it } from 'vitest';
import { offgridPoint, rng } from '../../web/core/autoplay';
import type { RigEntry } from '../../web/core/manifest';
import { ARTIFACTS, contrast, launch, openDemo, useSite, watch, WEBGPU_ARGS } from './browser';

/* eslint-disable @typescript-eslint/no-explicit-any */
type Vec3 = [number, number, number];
const site = useSite('/');

/** A reachable point in front of character `id`'s chest, on its left side, world space. */
async function frontPoint(page: Page, id: string): Promise<Vec3> {
  return page.evaluate((cid) => {
    const r = (window as any).oneRig;
    const [left] = r.handPositions(cid) as Vec3[];
    const root = r.view.rootPosition(cid) as Vec3;
    return [left[0] + 0.05, left[1] + 0.25, root[2] + 0.45] as Vec3;
  }, id);
}

describe('demo page', () => {
  it('loads with no console errors, places a target by click, and the drawn hand reaches it', async () => {
    const page = await site.browser.newPage({ viewport: { width: 1280, height: 720 } });
    const problems = watch(page);
    await openDemo(page, `${site.url}?view=single&rig=R1&start=reference&compare=none&backend=wasm&paused=1`);
    const chars = await page.evaluate(() => (window as any).oneRig.characters());
    expect(chars).toEqual([{ id: 'c0', rig: 'R1', model: 'R1-fe-moe-E1' }]);
    await page.evaluate(() => (window as any).oneRig.step(10));

    // click where a point in front of the character appears on screen
    const want = await frontPoint(page, 'c0');
    const before = await page.evaluate(() => (window as any).oneRig.targets('c0')) as Vec3[];
    const [sx, sy] = await page.evaluate((p) => (window as any).oneRig.screenOf(p), want);
    await page.mouse.click(sx, sy);
    const dist = (a: Vec3, b: Vec3) => Math.hypot(a[0] - b[0], a[1] - b[1], a[2] - b[2]);
    await expect.poll(async () => {
      const now = await page.evaluate(() => (window as any).oneRig.targets('c0')) as Vec3[];
      return Math.max(dist(now[0], before[0]), dist(now[1], before[1]));
    }, { timeout: 10_000 }).toBeGreaterThan(0.05);
    const [lt, rt] = await page.evaluate(() => (window as any).oneRig.targets('c0')) as Vec3[];
    const moved = dist(lt, before[0]) > 0.05 ? 'left' : 'right';
    expect(moved, 'a click on the character\'s left side moves the left hand').toBe('left');
    const target = moved === 'left' ? lt : rt;
    // the click ray hits the reach cylinder around the projected point, on the same side
    expect(Math.abs(target[0] - want[0]) < 0.5 && Math.abs(target[1] - want[1]) < 0.3, `target ${target} for click at ${want}`).toBe(true);

    // 3 s of simulated time: the drawn hand (what handPositions reports: the skeleton on screen,
    // its arm bent to the hand the model placed) reaches the target, within the contact radius
    const hand = () => page.evaluate(async () => {
      await (window as any).oneRig.step(5);
      return (window as any).oneRig.handPositions('c0');
    }) as Promise<Vec3[]>;
    const start = dist((await hand())[moved === 'left' ? 0 : 1], target);
    let best = start;
    for (let k = 0; k < 36; k++) best = Math.min(best, dist((await hand())[moved === 'left' ? 0 : 1], target));
    expect(best, `closest drawn ${moved} hand distance to the clicked target in 3 s (from ${start})`).toBeLessThan(0.1);

    await page.evaluate(() => (window as any).oneRig.resume());
    await page.waitForTimeout(1500);
    const shot = await page.screenshot();
    writeFileSync(join(ARTIFACTS, 'demo.png'), shot);
    const png = PNG.sync.read(shot);
    expect(contrast(png.data, 97), 'screenshot has contrast (not blank)').toBeGreaterThan(60);
    const stats = await page.evaluate(() => (window as any).oneRig.stats());
    expect(stats.backend).toBe('wasm');
    expect(stats.framesStepped).toBeGreaterThan(120);
    expect(problems).toEqual([]);
    await page.close();
  });

  it('the default view\'s six characters reach off-grid targets with the drawn hand', async () => {
    // targets off the training grid: random points of each rig's reach volume (its manifest
    // cylinder: between and on both radii, any height of it, front +-90 degrees; seeded), for
    // the nearer hand, 150 frames each, the hand sent home between targets; a hit is the drawn
    // hand (handPositions) within the rig's contact radius
    const page = await site.browser.newPage({ viewport: { width: 960, height: 540 } });
    const problems = watch(page);
    await openDemo(page, `${site.url}?backend=wasm&paused=1`);
    // the targets, root space, drawn here (Node) with the page's own sampler
    const catalog = await page.evaluate(() => {
      const v = (window as any).oneRig.view;
      return (window as any).oneRig.characters().map((c: { id: string; rig: string }) => (
        { ...c, reach: v.catalog.rigs.get(c.rig).entry.reach, root: v.rootPosition(c.id) }));
    }) as { id: string; rig: string; reach: RigEntry['reach']; root: Vec3 }[];
    const rand = rng(2021), p = [0, 0, 0];
    const plan = Array.from({ length: 16 }, () => catalog.map((c) => {
      offgridPoint(c.reach, rand, p);
      return { id: c.id, rig: c.rig, hand: p[0] >= 0 ? 'left' : 'right', p: [c.root[0] + p[0], c.root[1] + p[1], c.root[2] + p[2]],
        radius: c.reach.contact_radius };
    }));
    const res = await page.evaluate(async (rounds) => {
      const r = (window as any).oneRig;
      const out: Record<string, { model: string; hits: number; targets: number }> = {};
      for (const c of r.characters()) out[c.rig] = { model: c.model, hits: 0, targets: 0 };
      for (const goals of rounds) {
        const hit = goals.map(() => false);
        for (const g of goals) await r.setTarget(g.id, g.hand, g.p);
        for (let f = 0; f < 150; f += 2) {
          await r.step(2);
          goals.forEach((g, i) => {
            const h = r.handPositions(g.id)[g.hand === 'left' ? 0 : 1];
            if (Math.hypot(h[0] - g.p[0], h[1] - g.p[1], h[2] - g.p[2]) < g.radius) hit[i] = true;
          });
        }
        for (const [i, g] of goals.entries()) {
          out[g.rig].targets++;
          out[g.rig].hits += Number(hit[i]);
          await r.setTarget(g.id, g.hand, null);
        }
        await r.step(60);
      }
      return out;
    }, plan);
    console.log('off-grid targets reached by the drawn hand:', JSON.stringify(res));
    expect(Object.keys(res).sort()).toEqual(['R1', 'R2', 'R3', 'R4', 'R5', 'robot']);
    // 80 % on every training rig (docs/training.md, "Reaching with the hand you see"); the E4
    // default view reached 14-16 of 16 on each when this was written. The robot's data is
    // harder (a quarter of its targets are out of its reach; docs/characters.md): its floor is
    // below the 11 of 16 it reached when this was written (its test clips: reactive 0.425, the data 0.493)
    const floor: Record<string, number> = { R1: 0.8, R2: 0.8, R3: 0.8, R4: 0.8, R5: 0.8, robot: 0.5 };
    for (const [rig, v] of Object.entries(res)) {
      expect(v.hits / v.targets, `${rig} (${v.model}): ${v.hits} of ${v.targets} off-grid targets`).toBeGreaterThanOrEqual(floor[rig]);
    }
    expect(problems).toEqual([]);
    await page.close();
  });

  it('single view: without a start, a rig runs the default view\'s model for it; an explicit start still wins', async () => {
    const page = await site.browser.newPage({ viewport: { width: 900, height: 600 } });
    const problems = watch(page);
    const shipped = (await (await fetch(`${site.url}models/manifest.json`)).json()).default_view as string[];
    const r3 = shipped.find((id) => id.startsWith('R3-fe-moe-'));
    expect(r3, 'the default view has an R3 FE-MoE model').toBeDefined();
    await openDemo(page, `${site.url}?view=single&rig=R3&compare=none&backend=wasm&paused=1`);
    expect(await page.evaluate(() => (window as any).oneRig.characters())).toEqual([{ id: 'c0', rig: 'R3', model: r3 }]);
    expect(problems).toEqual([]);
    await page.close();
    const chosen = await site.browser.newPage({ viewport: { width: 900, height: 600 } });
    await openDemo(chosen, `${site.url}?view=single&rig=R3&start=warm-frozen&compare=none&backend=wasm&paused=1`);
    expect(await chosen.evaluate(() => (window as any).oneRig.characters())).toEqual([{ id: 'c0', rig: 'R3', model: 'R3-fe-moe-E3' }]);
    await chosen.close();
  });

  it('falls back to wasm when WebGPU is asked for but unavailable', async () => {
    const page = await site.browser.newPage();
    const problems = watch(page);
    await openDemo(page, `${site.url}?view=single&rig=R1&start=reference&compare=none&backend=webgpu&paused=1`);
    const stats = await page.evaluate(() => (window as any).oneRig.stats());
    expect(stats.backend).toBe('wasm');
    expect(stats.build).toBe('plain');
    expect((await page.evaluate(() => (window as any).oneRig.notices())).join(' ')).toContain('WebGPU is not available');
    expect(problems).toEqual([]);
    await page.close();
  });
});

describe('WebGPU (software adapter)', () => {
  let gpu: Browser;
  beforeAll(async () => {
    gpu = await launch(WEBGPU_ARGS);
  });
  afterAll(async () => gpu?.close());

  it('runs a short rollout whose poses agree with wasm within 1e-3 m', async () => {
    const run = async (b: Browser, backend: string) => {
      const page = await b.newPage({ viewport: { width: 640, height: 400 } });
      await openDemo(page, `${site.url}?view=single&rig=R1&start=reference&compare=none&backend=${backend}&paused=1`);
      const { backend: used, build } = await page.evaluate(() => (window as any).oneRig.stats());
      const poses = await page.evaluate(async () => {
        const r = (window as any).oneRig;
        await r.reset();
        await r.setTarget('c0', 'left', [0.35, 1.2, 0.45]);
        const out: number[][][] = [];
        for (let k = 0; k < 3; k++) {
          await r.step(2);
          out.push(r.pose('c0').positions);
        }
        return out;
      });
      await page.close();
      return { used, build, poses };
    };
    const a = await run(gpu, 'webgpu');
    const b = await run(site.browser, 'wasm');
    expect(a.used).toBe('webgpu');
    expect(b.used).toBe('wasm');
    // each on its own onnxruntime-web build: WebGPU on the JSEP one, wasm on the plain wasm one
    expect([a.build, b.build]).toEqual(['jsep', 'plain']);
    let worst = 0;
    a.poses.forEach((frame, f) => frame.forEach((p, j) => {
      const q = b.poses[f][j];
      worst = Math.max(worst, Math.hypot(p[0] - q[0], p[1] - q[1], p[2] - q[2]));
    }));
    expect(worst, 'largest joint difference webgpu vs wasm (m)').toBeLessThan(1e-3);
  });
});
