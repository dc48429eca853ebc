/**
 * The page under faults and bad values (docs/hardening.md, "The page under faults and bad
 * values"). Faults are injected with request routing: a model file that 404s, a corrupt ONNX
 * file (the manifest routed to name its size and sha256, so it reaches onnxruntime), a file
 * whose bytes do not match the manifest's sha256, and a run that throws mid-way (the worker's
 * fault request, honoured only with the demo page's ?faults=1). Each shows on the page and
 * comes as an `error` event naming the character; the other characters keep running, and no
 * promise or spinner waits forever.
 */
import { createHash } from 'node:crypto';
import { readFileSync } from 'node:fs';
import { join } from 'node:path';
import { fileURLToPath } from 'node:url';
import type { Page, Route } from 'playwright-core';
import { describe, expect, it } from 'vitest';
import { openDemo, openHtml, useSite } from './browser';

/* eslint-disable @typescript-eslint/no-explicit-any */
const site = useSite('/');

const CORRUPT = Buffer.alloc(4096, 0x5a); // not an ONNX graph
// the default view's model of each rig (the faults hit R2-R4's, the run fault R5's)
const MANIFEST = JSON.parse(readFileSync(join(fileURLToPath(new URL('../..', import.meta.url)), 'public', 'models', 'manifest.json'), 'utf8'));
const DV: Record<string, string> = Object.fromEntries((MANIFEST.default_view as string[]).map((id) => [id.split('-')[0], id]));
const SHA_R4 = (MANIFEST.models as { id: string; sha256: string }[]).find((m) => m.id === DV.R4)!.sha256.slice(0, 12);
const sha256 = (b: Buffer) => createHash('sha256').update(b).digest('hex');

/** The routes of the faults: R2's file 404s, R3's is corrupt (and the manifest says so), R4's has one byte changed. */
async function injectFaults(page: Page): Promise<void> {
  await page.route('**/models/manifest.json', async (route: Route) => {
    const response = await route.fetch();
    const json = await response.json();
    const m = json.models.find((x: { id: string }) => x.id === DV.R3);
    Object.assign(m, { bytes: CORRUPT.length, sha256: sha256(CORRUPT) });
    await route.fulfill({ response, json });
  });
  await page.route(`**/models/${DV.R2}.onnx`, (route) => route.fulfill({ status: 404, body: 'not here' }));
  await page.route(`**/models/${DV.R3}.onnx`, (route) => route.fulfill({ status: 200, body: CORRUPT, contentType: 'application/octet-stream' }));
  await page.route(`**/models/${DV.R4}.onnx`, async (route) => {
    const response = await route.fetch();
    const body = await response.body();
    body[body.length >> 1] ^= 0xff;
    await route.fulfill({ response, body });
  });
}

/** Drawn poses of characters after n more frames (a target in front of each, so they move). */
const posesAfter = (page: Page, ids: string[], n: number) => page.evaluate(async ([cids, frames]) => {
  const r = (window as any).oneRig;
  await r.step(frames);
  return (cids as string[]).map((id) => r.pose(id).positions.flat() as number[]);
}, [ids, n] as const);

const moved = (a: number[], b: number[]) => Math.max(...a.map((v, i) => Math.abs(v - b[i])));

describe('the demo page under faults', () => {
  it('a 404, a corrupt file, a sha256 mismatch and a run that throws each stop only their own character; bad values get a clear error', async () => {
    const page = await site.browser.newPage({ viewport: { width: 1100, height: 620 } });
    const pageErrors: string[] = [];
    page.on('pageerror', (e) => pageErrors.push(e.message));
    await injectFaults(page);
    await openDemo(page, `${site.url}?view=single&rig=R1&start=reference&compare=none&backend=wasm&paused=1&faults=1`);
    await page.evaluate(() => {
      (window as any).errors = [];
      (window as any).oneRig.on('error', (e: unknown) => (window as any).errors.push(e));
    });
    await page.keyboard.press('v'); // the panel's "all rigs" view: R1 .. R5 and the robot, as a visitor switches to it
    await expect.poll(() => page.evaluate(() => (window as any).oneRig.characters().map((c: any) => c.model)), { timeout: 60_000 })
      .toEqual(['R1-fe-moe-E1', DV.R5, DV.robot]);
    const errors = await page.evaluate(() => (window as any).errors) as { id?: string; message: string }[];
    console.log('errors of the default view:', JSON.stringify(errors));
    expect(errors.map((e) => e.id)).toEqual(['c1', 'c2', 'c3']);
    expect(errors[0].message).toMatch(new RegExp(`^${DV.R2}\\.onnx: HTTP 404 from http://\\S+/models/${DV.R2}\\.onnx$`));
    expect(errors[1].message).toMatch(new RegExp(`^${DV.R3}\\.onnx: session failed: `));
    expect(errors[2].message).toMatch(new RegExp(`^${DV.R4}\\.onnx: sha256 [0-9a-f]{12}… does not match the manifest's ${SHA_R4}…$`));
    // on the page: one alert per fault, nothing left loading
    const toasts = page.locator('#toasts .toast.error');
    await expect.poll(() => toasts.count()).toBe(3);
    for (const [i, e] of errors.entries()) {
      expect(await toasts.nth(i).textContent()).toBe(e.message);
      expect(await toasts.nth(i).isVisible()).toBe(true);
    }
    expect(await page.locator('#loading').isHidden()).toBe(true);

    // R1 and R5 run: targets in front of them, and their poses move
    await page.evaluate(async () => {
      const r = (window as any).oneRig;
      for (const c of r.characters()) {
        const [x, , z] = r.view.rootPosition(c.id);
        await r.setTarget(c.id, 'left', [x + 0.3, 1.2, z + 0.4]);
      }
    });
    const a = await posesAfter(page, ['c0', 'c4'], 1), b = await posesAfter(page, ['c0', 'c4'], 10);
    expect(moved(a[0], b[0])).toBeGreaterThan(0.005);
    expect(moved(a[1], b[1])).toBeGreaterThan(0.005);

    // a run that throws mid-way (the test hook): R5 stops where it is, R1 runs on
    const t0 = Date.now();
    await page.evaluate((model) => (window as any).oneRig.view.client.request({ type: 'fault', model, after: 3 }), DV.R5);
    const c = await posesAfter(page, ['c0', 'c4'], 10);
    const d = await posesAfter(page, ['c0', 'c4'], 10);
    expect(Date.now() - t0, 'the steps after the fault return').toBeLessThan(20_000);
    const last = (await page.evaluate(() => (window as any).errors.at(-1))) as { id: string; message: string };
    expect(last).toEqual({ id: 'c4', message: `${DV.R5}.onnx: run failed: a fault from the test hook` });
    expect(moved(c[0], d[0]), 'R1 keeps moving').toBeGreaterThan(0.001);
    expect(moved(c[1], d[1]), 'R5 stands where it stopped').toBe(0);
    expect([...c, ...d].flat().every(Number.isFinite)).toBe(true);
    expect(await page.evaluate(() => (window as any).oneRig.characters()[1].error)).toBe(last.message);
    expect(await page.locator('#captions .caption.failed').getAttribute('data-id')).toBe('c4');
    await expect.poll(() => toasts.count()).toBe(4);

    // bad values through window.oneRig, on the same page (R1 still runs)
    const res = await page.evaluate(async () => {
      const r = (window as any).oneRig;
      const refusal = async (f: () => unknown) => {
        const t = performance.now();
        try {
          await f();
          return { ok: true, ms: performance.now() - t };
        } catch (e) {
          return { message: (e as Error).message, ms: performance.now() - t };
        }
      };
      const frame0 = (await r.stats()).framesStepped;
      const out: Record<string, { ok?: boolean; message?: string; ms: number }> = {
        nan: await refusal(() => r.setTarget('c0', 'left', [NaN, 1, 0.4])),
        infinity: await refusal(() => r.setTarget('c0', 'right', [0, Infinity, 0.4])),
        huge: await refusal(() => r.setTarget('c0', 'left', [1e9, 1, 0.4])),
        id: await refusal(() => r.setTarget('c7', 'left', [0.3, 1, 0.4])),
        hand: await refusal(() => r.setTarget('c0', 'middle', [0.3, 1, 0.4])),
        pose: await refusal(() => r.pose('nobody')),
        stepNegative: await refusal(() => r.step(-1)),
        stepHuge: await refusal(() => r.step(1e9)),
        seed: await refusal(() => r.autoplay(true, 'x')),
      };
      // still alive: a good target and 5 frames, exactly
      await r.setTarget('c0', 'left', [0.3, 1.2, 0.45]);
      await r.step(5);
      const frame1 = (await r.stats()).framesStepped;
      return { out, frames: frame1 - frame0, pose: r.pose('c0').positions.flat(), targets: r.targets('c0').flat() };
    });
    const { out } = res;
    expect(out.nan.message).toMatch(/^target must be \[x, y, z\] in metres, within 10 m of character c0/);
    expect(out.infinity.message).toMatch(/^target must be/);
    expect(out.huge.message).toMatch(/^target must be/);
    expect(out.id.message).toBe('unknown character "c7"; characters are c0, c4, c5');
    expect(out.hand.message).toBe('hand must be "left" or "right", not "middle"');
    expect(out.pose.message).toMatch(/^unknown character "nobody"/);
    expect(out.stepNegative.message).toBe('step(n): n must be an integer number of frames in 0..600 (10 s), not -1');
    expect(out.stepHuge.message).toBe('step(n): n must be an integer number of frames in 0..600 (10 s), not 1000000000');
    expect(out.stepHuge.ms, 'step(1e9) answers at once').toBeLessThan(1000);
    expect(out.seed.message).toMatch(/integer seed/);
    expect(res.frames).toBe(5);
    expect(res.pose.every(Number.isFinite)).toBe(true);
    expect(res.targets.slice(0, 3).map((v: number) => Math.round(v * 100) / 100)).toEqual([0.3, 1.2, 0.45]);
    expect(pageErrors).toEqual([]);
    await page.close();
  });
});

describe('<one-rig-reach> under faults', () => {
  it('a widget whose model 404s shows it and sends an error event; the widget beside it runs; a later good rig loads it', async () => {
    const page = await site.browser.newPage({ viewport: { width: 800, height: 400 } });
    await page.route(`**/models/${DV.R3}.onnx`, (route) => route.fulfill({ status: 404, body: 'not here' }));
    await openHtml(page, `${site.url}widgets.html`, '<!doctype html><html><head><meta charset="utf-8"><title>faults</title>'
      + '<script type="module" src="./one-rig-reach.js"></script></head><body></body></html>');
    const res = await page.evaluate(async () => {
      await customElements.whenDefined('one-rig-reach');
      const log: string[] = [];
      const make = (id: string, rig: string) => {
        const el = document.createElement('one-rig-reach') as any;
        el.id = id;
        el.setAttribute('rig', rig);
        el.setAttribute('autoplay', '');
        el.style.width = '360px';
        for (const type of ['ready', 'model-change', 'error']) {
          el.addEventListener(type, (e: CustomEvent) => log.push(`${id} ${type} ${e.detail.model ?? e.detail.message}`));
        }
        document.body.append(el);
        return el;
      };
      const good = make('good', 'R1'), bad = make('bad', 'R3');
      await good.ready;
      const t = performance.now();
      while (!log.some((l) => l.startsWith('bad error')) && performance.now() - t < 30_000) await new Promise((r) => setTimeout(r, 50));
      const box = bad.shadowRoot.querySelector('.error');
      let target = '';
      try {
        await bad.setTarget('left', [0.3, 1, 0.4]);
      } catch (e) {
        target = (e as Error).message;
      }
      let fault = ''; // the worker's fault hook is off on a page that did not ask for it
      try {
        await good.view.client.request({ type: 'fault', model: 'R1-fe-moe-E1', after: 0 });
      } catch (e) {
        fault = (e as Error).message;
      }
      const s0 = (await good.stats()).framesStepped;
      await new Promise((r) => setTimeout(r, 1000));
      const s1 = (await good.stats()).framesStepped;
      return { log, shown: !box.hidden, text: box.textContent, target, fault, stepped: s1 - s0, model: bad.model };
    });
    // one event each, whichever came first
    expect(res.log).toHaveLength(2);
    expect(res.log).toContain('good ready R1-fe-moe-E1');
    expect(res.log.find((x) => x.startsWith('bad '))).toMatch(new RegExp(`^bad error ${DV.R3}\\.onnx: HTTP 404 from http://\\S+/models/${DV.R3}\\.onnx$`));
    expect(res.shown).toBe(true);
    expect(res.text).toMatch(new RegExp(`^one-rig-reach: ${DV.R3}\\.onnx: HTTP 404 from `));
    expect(res.target).toMatch(new RegExp(`^one-rig-reach: no character loaded \\(${DV.R3}\\.onnx: HTTP 404 from .*\\)$`));
    expect(res.model).toBe('');
    expect(res.fault).toMatch(/^fault is a test hook/);
    expect(res.stepped, 'the good widget runs on').toBeGreaterThan(10);
    // another rig on the failed widget loads: its first load, so its ready event
    const after = await page.evaluate(async () => {
      const bad = document.getElementById('bad') as any;
      const done = new Promise((r) => bad.addEventListener('ready', r, { once: true }));
      bad.setAttribute('rig', 'R4');
      await done;
      return { model: bad.model, hidden: bad.shadowRoot.querySelector('.error').hidden };
    });
    expect(after).toEqual({ model: DV.R4, hidden: true });
    await page.close();
  });
});
