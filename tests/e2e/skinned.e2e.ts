/**
 * The bundled robot drawn as its own skinned mesh (web/render/skinned.ts) in Chromium: the mesh
 * is on screen (a screenshot that is not blank and differs from the mannequin's where the
 * character stands), and the file's hand bones are where the page reports the drawn hands
 * (window.oneRig handPositions), within 1 cm, at rest and while it reaches. The widget's `body`
 * attribute does the same toggle, and a bad value is its inline error.
 */
import { writeFileSync } from 'node:fs';
import { join } from 'node:path';
import type { Page } from 'playwright-core';
import { PNG } from 'pngjs';
import { describe, expect, it } from 'vitest';
import { ARTIFACTS, badAttribute, contrast, openDemo, openHtml, useSite, watch } from './browser';

/* eslint-disable @typescript-eslint/no-explicit-any */
type Vec3 = [number, number, number];
const site = useSite('/');
const dist = (a: Vec3, b: Vec3) => Math.hypot(a[0] - b[0], a[1] - b[1], a[2] - b[2]);

async function shot(page: Page, name: string): Promise<PNG> {
  await page.evaluate(() => new Promise((r) => requestAnimationFrame(() => requestAnimationFrame(r)))); // drawn
  await page.waitForTimeout(300);
  const png = await page.locator('#stage canvas').screenshot();
  writeFileSync(join(ARTIFACTS, name), png);
  return PNG.sync.read(png);
}

/** Largest hand bone-to-reported-hand distance (m) of character c0, both hands. */
async function handGap(page: Page): Promise<number> {
  const { bones, hands } = await page.evaluate(() => {
    const r = (window as any).oneRig;
    return { bones: r.meshHands('c0') as Vec3[] | null, hands: r.handPositions('c0') as Vec3[] };
  });
  expect(bones, 'the robot draws its mesh').not.toBeNull();
  return Math.max(dist(bones![0], hands[0]), dist(bones![1], hands[1]));
}

describe('skinned robot', () => {
  it('draws its own mesh, toggles to the mannequin, and its hand bones follow the reported hands', async () => {
    const page = await site.browser.newPage({ viewport: { width: 900, height: 640 } });
    const problems = watch(page);
    await openDemo(page, `${site.url}?view=single&rig=robot&compare=none&backend=wasm&paused=1`);
    const chars = await page.evaluate(() => (window as any).oneRig.characters());
    expect(chars.map((c: { rig: string }) => c.rig)).toEqual(['robot']);
    expect(await page.evaluate(() => (window as any).oneRig.view.body)).toBe('mesh');

    await page.evaluate(() => (window as any).oneRig.step(10));
    expect(await handGap(page), 'hand bones vs reported hands at the start (m)').toBeLessThan(0.01);
    // reach for a point in front of the left shoulder: the hands move, the bones with them
    const start = await page.evaluate(() => (window as any).oneRig.handPositions('c0')) as Vec3[];
    const root = await page.evaluate(() => (window as any).oneRig.view.rootPosition('c0')) as Vec3;
    await page.evaluate((p) => (window as any).oneRig.setTarget('c0', 'left', p), [root[0] + 0.25, 1.15, root[2] + 0.45]);
    let worst = 0, moved = 0;
    for (let k = 0; k < 8; k++) {
      await page.evaluate(() => (window as any).oneRig.step(8));
      worst = Math.max(worst, await handGap(page));
      const now = await page.evaluate(() => (window as any).oneRig.handPositions('c0')) as Vec3[];
      moved = Math.max(moved, dist(now[0], start[0]));
    }
    expect(moved, 'the left hand moved toward its target (m)').toBeGreaterThan(0.05);
    expect(worst, 'largest hand bone to reported hand distance while reaching (m)').toBeLessThan(0.01);

    const mesh = await shot(page, 'skinned-robot.png');
    expect(contrast(mesh.data, 31), 'the mesh screenshot has contrast (not blank)').toBeGreaterThan(60);

    await page.evaluate(() => (window as any).oneRig.setBody('mannequin'));
    expect(await page.evaluate(() => (window as any).oneRig.meshHands('c0'))).toBeNull();
    expect(await page.evaluate(() => location.search)).toContain('body=mannequin');
    const mannequin = await shot(page, 'skinned-robot-mannequin.png');
    // the two bodies differ where the character stands: the middle third of the frame
    expect([mannequin.width, mannequin.height]).toEqual([mesh.width, mesh.height]);
    let differ = 0, n = 0;
    for (let y = Math.floor(mesh.height / 6); y < (5 * mesh.height) / 6; y += 3) {
      for (let x = Math.floor(mesh.width / 3); x < (2 * mesh.width) / 3; x += 3) {
        const i = 4 * (y * mesh.width + x);
        const d = Math.abs(mesh.data[i] - mannequin.data[i]) + Math.abs(mesh.data[i + 1] - mannequin.data[i + 1])
          + Math.abs(mesh.data[i + 2] - mannequin.data[i + 2]);
        differ += Number(d > 30);
        n++;
      }
    }
    expect(differ / n, 'share of pixels around the character that differ between mesh and mannequin').toBeGreaterThan(0.02);

    await page.evaluate(() => (window as any).oneRig.setBody('mesh'));
    expect(await handGap(page)).toBeLessThan(0.01);
    expect(problems).toEqual([]);
    await page.close();
  });

  it('the widget draws the robot as its mesh, body="mannequin" as the mannequin, and a bad body is an inline error', async () => {
    const page = await site.browser.newPage({ viewport: { width: 520, height: 520 } });
    const problems = watch(page);
    await openHtml(page, `${site.url}robot-widget.html`, `<!doctype html><html><head><meta charset="utf-8"><title>robot</title>
<script type="module" src="./one-rig-reach.js"></script></head><body>
<one-rig-reach id="w" rig="robot" style="width:400px;height:400px"></one-rig-reach></body></html>`);
    await page.evaluate(() => (document.getElementById('w') as any).ready);
    const state = () => page.evaluate(() => {
      const w = document.getElementById('w') as any; // its view: the body drawn and the file's hand bones (null: no mesh)
      return { model: w.model, body: w.view.body, bones: w.view.meshHands('c0') !== null };
    });
    expect(await state()).toEqual({ model: 'robot-fe-moe-E4', body: 'mesh', bones: true });
    await page.evaluate(async () => {
      const w = document.getElementById('w') as any;
      w.setAttribute('body', 'mannequin');
      await w.setTarget('left', null); // settles once the attributes so far are applied
    });
    expect(await state()).toEqual({ model: 'robot-fe-moe-E4', body: 'mannequin', bones: false });
    const err = await badAttribute(page, 'w', 'body', 'marble');
    expect(err.message).toMatch(/body must be one of mesh, mannequin, not "marble"/);
    expect(err.shown).toBe(true);
    await page.evaluate(async () => {
      const w = document.getElementById('w') as any;
      w.setAttribute('body', 'mesh');
      await w.setTarget('left', null);
    });
    expect(await state()).toEqual({ model: 'robot-fe-moe-E4', body: 'mesh', bones: true });
    expect(problems).toEqual([]);
    await page.close();
  });
});
