/**
 * Shared setup of the browser tests: the built app (dist/) served by `vite preview` on
 * 127.0.0.1 and Debian's Chromium driven by playwright-core (no downloaded browsers).
 */
import { execFileSync } from 'node:child_process';
import { mkdirSync } from 'node:fs';
import { join } from 'node:path';
import { fileURLToPath } from 'node:url';
import { chromium, type Browser, type Page } from 'playwright-core';
import { afterAll, beforeAll } from 'vitest';
import { preview, type PreviewServer } from 'vite';

export const ROOT = fileURLToPath(new URL('../..', import.meta.url));
export const ARTIFACTS = join(ROOT, 'test-results');
mkdirSync(ARTIFACTS, { recursive: true });

const BASE_ARGS = ['--no-sandbox', '--disable-quic', '--no-first-run', '--disable-background-networking',
  '--disable-component-update', '--disable-sync', '--use-angle=swiftshader', '--enable-unsafe-swiftshader'];
/** WebGPU on a software adapter (SwiftShader): correct but slow, for correctness only. */
export const WEBGPU_ARGS = ['--enable-unsafe-webgpu', '--enable-features=Vulkan', '--use-vulkan=swiftshader'];

export function chromiumPath(): string {
  const p = process.env.CHROMIUM ?? execFileSync('sh', ['-c', 'command -v chromium || command -v chromium-browser'], { encoding: 'utf8' }).trim();
  if (!p) throw new Error('Chromium not found: install it (apt-get install -y chromium) or set CHROMIUM');
  return p;
}

export async function launch(extra: string[] = []): Promise<Browser> {
  return chromium.launch({ executablePath: chromiumPath(), args: [...BASE_ARGS, ...extra] });
}

/** Serve dist/ (built by the test script) at http://127.0.0.1:PORT/<basePath>, with the adapted
 * rigs of `userModels` (default: none, whatever this checkout's public/models/user/ holds). */
export async function serve(basePath = '/', userModels = join(ARTIFACTS, 'no-user-models')): Promise<{ server: PreviewServer; url: string }> {
  process.env.ONERIG_USER_MODELS = userModels; // read by vite.config.ts's user-models middleware
  const server = await preview({
    root: ROOT, base: basePath, logLevel: 'error',
    preview: { host: '127.0.0.1', port: 0, strictPort: false, open: false },
  });
  const address = server.httpServer.address();
  if (!address || typeof address === 'string') throw new Error('preview server has no port');
  return { server, url: `http://127.0.0.1:${address.port}${basePath}` };
}

/** Console errors, page errors and failed requests of a page, collected as they happen. */
/** Brightness range (max - min of the RGB mean) over every stride-th pixel of RGBA data: a blank frame is near 0. */
export function contrast(rgba: Uint8Array, stride: number): number {
  let min = 255, max = 0;
  for (let i = 0; i < rgba.length; i += 4 * stride) {
    const v = (rgba[i] + rgba[i + 1] + rgba[i + 2]) / 3;
    min = Math.min(min, v);
    max = Math.max(max, v);
  }
  return max - min;
}

export function watch(page: Page): string[] {
  const problems: string[] = [];
  page.on('console', (m) => {
    if (m.type() === 'error') problems.push(`console: ${m.text()}`);
  });
  page.on('pageerror', (e) => problems.push(`page error: ${e.message}`));
  page.on('requestfailed', (r) => problems.push(`request failed: ${r.url()} ${r.failure()?.errorText ?? ''}`));
  page.on('response', (r) => {
    if (r.status() >= 400) problems.push(`HTTP ${r.status()}: ${r.url()}`);
  });
  return problems;
}

/** Open the demo and wait for window.oneRig.ready. */
export async function openDemo(page: Page, url: string): Promise<void> {
  await page.goto(url);
  await page.waitForFunction(() => (window as unknown as { oneRig?: unknown }).oneRig, null, { timeout: 30_000 });
  await page.evaluate(() => (window as unknown as { oneRig: { ready: Promise<unknown> } }).oneRig.ready);
}

/** Serve `html` at `url` (optionally with headers), then open it. */
export async function openHtml(page: Page, url: string, html: string, headers: Record<string, string> = {}): Promise<void> {
  await page.route(url, (route) => route.fulfill({ status: 200, contentType: 'text/html', body: html, headers }));
  await page.goto(url);
}

/** Set a <one-rig-reach> attribute to a bad value: the message of the error event it fires and
 * its inline error box (shown, text). */
export function badAttribute(page: Page, id: string, name: string, value: string): Promise<{ message: string; shown: boolean; text: string }> {
  return page.evaluate(async ([i, n, v]) => {
    const w = document.getElementById(i) as HTMLElement & { shadowRoot: ShadowRoot };
    const ev = new Promise<string>((r) => w.addEventListener('error', (e) => r((e as unknown as CustomEvent<{ message: string }>).detail.message), { once: true }));
    w.setAttribute(n, v);
    const message = await ev;
    const box = w.shadowRoot.querySelector('.error') as HTMLElement;
    return { message, shown: !box.hidden, text: box.textContent ?? '' };
  }, [id, name, value]);
}

/** The built site served at `basePath` and one Chromium, for the tests of a file. */
export function useSite(basePath = '/'): { readonly url: string; readonly browser: Browser } {
  const site = { url: '', browser: null as unknown as Browser };
  let server: PreviewServer | null = null;
  beforeAll(async () => {
    const s = await serve(basePath);
    server = s.server;
    site.url = s.url;
    site.browser = await launch();
  });
  afterAll(async () => {
    await site.browser?.close();
    await server?.close();
  });
  return site;
}
