/** Placeholder demo page: lists the bundled rigs, computed from their rig files. */
import { parseRig, type Rig, RigError } from './rig';

async function fetchJson(url: string): Promise<unknown> {
  const res = await fetch(url);
  if (!res.ok) {
    const detail = (await res.text()).split('\n')[0].slice(0, 300); // the dev server's one-line reason
    throw new Error(`${url}: HTTP ${res.status}${detail ? ` (${detail})` : ''}`);
  }
  try {
    return await res.json();
  } catch (e) {
    throw new RigError(`${url}: not readable JSON (${e instanceof Error ? e.message : e})`);
  }
}

async function loadRigs(): Promise<Rig[]> {
  const names = await fetchJson('rigs/index.json');
  if (!Array.isArray(names) || !names.every((n) => typeof n === 'string')) {
    throw new Error('rigs/index.json: expected a list of rig names');
  }
  return Promise.all(names.map(async (n) => parseRig(await fetchJson(`rigs/${n}.json`), `rigs/${n}.json`)));
}

function cell(row: HTMLTableRowElement, text: string, cls?: string): void {
  const td = row.insertCell();
  td.textContent = text;
  if (cls) td.className = cls;
}

async function main(): Promise<void> {
  const status = document.querySelector<HTMLParagraphElement>('#status')!;
  const table = document.querySelector<HTMLTableElement>('#rigs')!;
  try {
    const rigs = await loadRigs();
    const body = table.tBodies[0];
    for (const rig of rigs) {
      const row = body.insertRow();
      cell(row, rig.name, 'name');
      cell(row, String(rig.numJoints), 'num');
      cell(row, String(rig.numDof), 'num');
      cell(row, rig.avgBoneLength.toFixed(3), 'num');
      cell(row, rig.height.toFixed(3), 'num');
      cell(row, rig.description);
    }
    status.textContent = `${rigs.length} rigs, parsed and validated in the browser by web/rig.ts.`;
    table.hidden = false;
  } catch (e) {
    status.textContent = e instanceof Error ? e.message : String(e);
    status.classList.add('error');
  }
}

void main();
