// The benchmarks' browser: Debian's Chromium (CHROMIUM=... overrides) through playwright-core,
// with the flags of the browser tests (tests/e2e/browser.ts): no sandbox, no background
// networking, software WebGL (SwiftShader) where there is no GPU.
import { execFileSync } from 'node:child_process';
import { chromium } from 'playwright-core';

export const CHROMIUM_ARGS = ['--no-sandbox', '--disable-quic', '--no-first-run', '--disable-background-networking',
  '--disable-component-update', '--disable-sync', '--use-angle=swiftshader', '--enable-unsafe-swiftshader'];

export function launchChromium(extra = []) {
  const executablePath = process.env.CHROMIUM
    ?? execFileSync('sh', ['-c', 'command -v chromium || command -v chromium-browser'], { encoding: 'utf8' }).trim();
  return chromium.launch({ executablePath, args: [...CHROMIUM_ARGS, ...extra] });
}
