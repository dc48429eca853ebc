/**
 * Bring your own character: `python -m onerig adapt` on a BVH file (R4's skeleton exported
 * under another name, tiny training budget) writes a user models folder; the preview server,
 * started after it and with no rebuild, lists the new rig next to the bundled six, and the
 * character loads and is driven by its model (its pose finite, its hand moving) once a target is
 * placed through window.oneRig.
 */
import { execFile } from 'node:child_process';
import { mkdtempSync, rmSync } from 'node:fs';
import { tmpdir } from 'node:os';
import { promisify } from 'node:util';
import { join } from 'node:path';
import type { Browser } from 'playwright-core';
import type { PreviewServer } from 'vite';
import { afterAll, beforeAll, describe, expect, it } from 'vitest';
import { ROOT, launch, openDemo, serve, watch } from './browser';

/* eslint-disable @typescript-eslint/no-explicit-any */
type Vec3 = [number, number, number];
let dir = '', url = '', server: PreviewServer | null = null, browser: Browser | null = null;

beforeAll(async () => {
  dir = mkdtempSync(join(tmpdir(), 'onerig-adapt-'));
  const py = process.env.PYTHON ?? 'python3';
  const env = { ...process.env, PYTHONPATH: join(ROOT, 'training') };
  const run = promisify(execFile); // not execFileSync: the test runner's worker must keep answering
  await run(py, ['-c', 'import sys; from onerig.rigs import load_rig; from onerig.rigs.exporters import export_bvh; '
    + 'export_bvh(load_rig("R4"), sys.argv[1])', join(dir, 'mine.bvh')], { env });
  const { stdout } = await run(py, ['-m', 'onerig', 'adapt', join(dir, 'mine.bvh'), '--profile', 'tiny', '--clips', '30',
    '--frames', '60', '--work', join(dir, 'work'), '--out', join(dir, 'user')], { env, maxBuffer: 1 << 24 });
  console.log(stdout);
  const s = await serve('/', join(dir, 'user'));
  server = s.server;
  url = s.url;
  browser = await launch();
}, 300_000);

afterAll(async () => {
  await browser?.close();
  await server?.close();
  if (dir) rmSync(dir, { recursive: true, force: true });
});

describe('an adapted rig', () => {
  it('appears next to the bundled rigs, loads, and moves its hand when given a target', async () => {
    const page = await browser!.newPage({ viewport: { width: 960, height: 540 } });
    const problems = watch(page);
    await openDemo(page, `${url}?backend=wasm&paused=1`);
    const chars = await page.evaluate(() => (window as any).oneRig.characters()) as { id: string; rig: string; model: string }[];
    expect(chars.map((c) => c.rig)).toEqual(['R1', 'R2', 'R3', 'R4', 'R5', 'robot', 'mine']);
    const me = chars.find((c) => c.rig === 'mine')!;
    expect(me.model).toBe('mine-fe-moe-E4');
    const res = await page.evaluate(async (id) => {
      const r = (window as any).oneRig;
      const [left] = r.handPositions(id) as Vec3[];
      const goal: Vec3 = [left[0] + 0.1, left[1] + 0.3, left[2] + 0.25];
      const dist = () => { const h = r.handPositions(id)[0]; return Math.hypot(h[0] - goal[0], h[1] - goal[1], h[2] - goal[2]); };
      const start = dist();
      await r.setTarget(id, 'left', goal);
      let closest = start;
      for (let f = 0; f < 150; f += 5) {
        await r.step(5);
        closest = Math.min(closest, dist());
      }
      const moved = Math.hypot(...r.handPositions(id)[0].map((v: number, k: number) => v - left[k]));
      return { start, closest, moved, finite: (r.pose(id).positions as number[][]).flat().every((v) => Number.isFinite(v)) };
    }, me.id);
    console.log('adapted rig, left hand to a target 0.4 m away:', JSON.stringify(res));
    expect(res.finite).toBe(true);
    // the tiny budget's autoencoder (2 epochs on 4 clips) does not reach yet: adapt's own table
    // reports its contact; here the character must be driven by its model (its hand moves)
    expect(res.moved).toBeGreaterThan(0.01);
    expect(problems).toEqual([]);
    await page.close();
  });
});
