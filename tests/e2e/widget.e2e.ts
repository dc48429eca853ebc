/**
 * The <one-rig-reach> widget and the built site: two widgets on a page, live attribute
 * changes, one ready event per load (model-change for a later swap), inline errors, no leaks
 * over add/remove cycles, a strict CSP, and dist/ served from a sub-path with no 404s or
 * console errors.
 */
import type { Page } from 'playwright-core';
import { describe, expect, it } from 'vitest';
import { badAttribute, openHtml as openAt, useSite, watch } from './browser';

/* eslint-disable @typescript-eslint/no-explicit-any */
const site = useSite('/some/sub/path/');

// the events of every widget from the start, in the capture phase (they do not bubble)
const TWO = `<!doctype html><html><head><meta charset="utf-8"><title>two widgets</title>
<script>window.events = []; for (const t of ['ready', 'model-change']) document.addEventListener(t,
  (e) => events.push(t + ' ' + e.target.id + ' ' + e.detail.model), true);</script>
<script type="module" src="./one-rig-reach.js"></script></head><body>
<one-rig-reach id="a" rig="R1" start="reference" style="width:360px"></one-rig-reach>
<one-rig-reach id="b" rig="R4" start="warm-frozen" style="width:360px"></one-rig-reach>
</body></html>`;

/** Serve `html` at `path` under the site (optionally with headers), then open it. */
const openHtml = (page: Page, path: string, html: string, headers: Record<string, string> = {}) =>
  openAt(page, `${site.url}${path}`, html, headers);

const readyAll = (page: Page) => page.evaluate(() => Promise.all([...document.querySelectorAll('one-rig-reach')].map((e: any) => e.ready)));

describe('<one-rig-reach>', () => {
  it('two widgets animate, each ready once; changing rig on one leaves the other alone; bad attributes fail inline', async () => {
    const page = await site.browser.newPage({ viewport: { width: 800, height: 700 } });
    const problems = watch(page);
    await openHtml(page, 'two.html', TWO);
    await readyAll(page);
    expect(await page.evaluate(() => ['a', 'b'].map((id) => (document.getElementById(id) as any).model))).toEqual(['R1-fe-moe-E1', 'R4-fe-moe-E3']);
    // rig and start set at start-up: one load, one ready event each
    expect((await page.evaluate(() => (window as any).events)).sort()).toEqual(['ready a R1-fe-moe-E1', 'ready b R4-fe-moe-E3']);
    // both animate: a target moves each hand
    const moved = await page.evaluate(async () => {
      const out: number[] = [];
      for (const id of ['a', 'b']) {
        const el = document.getElementById(id) as any;
        const before = el.handPositions()[0];
        await el.setTarget('left', [0.4, 1.3, 0.5]);
        await new Promise((r) => setTimeout(r, 1500));
        const after = el.handPositions()[0];
        out.push(Math.hypot(after[0] - before[0], after[1] - before[1], after[2] - before[2]));
      }
      return out;
    });
    expect(moved[0]).toBeGreaterThan(0.01);
    expect(moved[1]).toBeGreaterThan(0.01);
    // swap b's rig: its own event, not a second ready; a keeps its model and keeps animating;
    // an attribute that swaps nothing (autoplay) sends neither
    const aPose = await page.evaluate(() => (document.getElementById('a') as any).pose().positions.length);
    await page.evaluate(async () => {
      const b = document.getElementById('b') as any;
      const done = new Promise((r) => b.addEventListener('model-change', r, { once: true }));
      b.setAttribute('rig', 'R5');
      await done;
      b.setAttribute('autoplay', '');
      await b.setTarget('left', null); // settles once the attributes so far are applied
    });
    expect((await page.evaluate(() => (window as any).events)).slice(2)).toEqual(['model-change b R5-fe-moe-E3']);
    expect(await page.evaluate(() => ['a', 'b'].map((id) => (document.getElementById(id) as any).model))).toEqual(['R1-fe-moe-E1', 'R5-fe-moe-E3']);
    expect(await page.evaluate(() => (document.getElementById('a') as any).pose().positions.length)).toBe(aPose);
    // an invalid attribute: inline error in the shadow root and an error event, the page lives on
    const err = await badAttribute(page, 'a', 'start', 'lukewarm');
    expect(err.message).toMatch(/start must be one of/);
    expect(err.shown).toBe(true);
    expect(err.text).toContain('lukewarm');
    expect(problems).toEqual([]);
    await page.close();
  });

  it('frees its characters and sessions when removed (20 add/remove cycles)', async () => {
    const page = await site.browser.newPage({ viewport: { width: 600, height: 500 } });
    const problems = watch(page);
    await openHtml(page, 'cycles.html', '<!doctype html><html><head><meta charset="utf-8"><title>cycles</title>'
      + '<script type="module" src="./one-rig-reach.js"></script></head><body></body></html>');
    const stats = await page.evaluate(async () => {
      await customElements.whenDefined('one-rig-reach');
      const keep = document.createElement('one-rig-reach') as any;
      keep.setAttribute('rig', 'R1');
      document.body.append(keep);
      await keep.ready;
      for (let i = 0; i < 20; i++) {
        const el = document.createElement('one-rig-reach') as any;
        el.setAttribute('rig', ['R2', 'R3', 'R4', 'R5'][i % 4]);
        document.body.append(el);
        await el.ready;
        el.remove();
      }
      await new Promise((r) => setTimeout(r, 1000));
      return keep.stats();
    });
    expect(stats.groups).toBe(1);
    expect(stats.characters).toBe(1);
    expect(stats.sessions).toBe(1);
    expect(problems).toEqual([]);
    await page.close();
  });

  it('runs under a strict Content-Security-Policy', async () => {
    const page = await site.browser.newPage({ viewport: { width: 600, height: 500 } });
    const problems = watch(page);
    const csp = "default-src 'self'; script-src 'self' 'wasm-unsafe-eval'; style-src 'self'; worker-src 'self'; img-src 'self' data: blob:; connect-src 'self'";
    const violations: string[] = [];
    page.on('console', (m) => {
      if (/Content Security Policy/i.test(m.text())) violations.push(m.text());
    });
    await openHtml(page, 'csp.html', '<!doctype html><html><head><meta charset="utf-8"><title>csp</title>'
      + '<script type="module" src="./one-rig-reach.js"></script></head><body>'
      + '<one-rig-reach rig="R2" start="warm-frozen" autoplay></one-rig-reach></body></html>',
    { 'Content-Security-Policy': csp });
    await readyAll(page);
    const s = await page.evaluate(async () => {
      await new Promise((r) => setTimeout(r, 1500));
      return (document.querySelector('one-rig-reach') as any).stats();
    });
    expect(s.framesStepped).toBeGreaterThan(10);
    expect(violations).toEqual([]);
    expect(problems).toEqual([]);
    await page.close();
  });
});

describe('dist/ from a sub-path', () => {
  it.each(['index.html', 'docs.html', 'embed.html?rig=R3&start=warm-frozen&autoplay=1'])('%s loads with no 404s and no console errors', async (path) => {
    const page = await site.browser.newPage({ viewport: { width: 900, height: 700 } });
    const problems = watch(page);
    await page.goto(`${site.url}${path}`);
    if (path === 'index.html') {
      await page.waitForFunction(() => (window as any).oneRig);
      await page.evaluate(() => (window as any).oneRig.ready);
    } else {
      await page.waitForFunction(() => document.querySelector('one-rig-reach'));
      await readyAll(page);
    }
    await page.waitForTimeout(500);
    expect(problems).toEqual([]);
    await page.close();
  });
});
