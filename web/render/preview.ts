/**
 * Dev-only look check: every bundled rig at rest, side by side, with its two reach targets.
 * Open /web/render/preview.html on the dev server. Query flags:
 *   ?anim    swing the arms (a toy FK on the rest offsets) to watch update() follow a pose
 *   ?trails  show hand-path trails (with ?anim)
 *   ?drag    drag handles on the middle character's targets
 *   ?focus=R2  frame one rig close up
 * Sets document.body.dataset.ready = "1" once the first frame is drawn (for screenshots).
 */
import { Group, Matrix3, Vector3 } from 'three';
import { parseManifest } from '../core/manifest';
import { parseRig, type Rig } from '../rig';
import { Mannequin } from './mannequin';
import { createStage, placements } from './scene';
import { TargetGizmos } from './targets';

const COLORS = ['#c9ced6', '#d8c9b6', '#bccbc0', '#cbc2d6', '#d7c3bf'];
const SPACING = 1.6;

const flags = new URLSearchParams(location.search);
const status = document.querySelector<HTMLDivElement>('#status')!;

async function fetchJson(url: string): Promise<unknown> {
  const res = await fetch(url);
  if (!res.ok) throw new Error(`${url}: HTTP ${res.status}`);
  return res.json();
}

/** The dev server serves the rigs at the site root (rigs/NAME.json); this page is 2 deep. */
async function loadRigs(): Promise<Rig[]> {
  const base = new URL('../../rigs/', location.href);
  const names = (await fetchJson(new URL('index.json', base).href)) as string[];
  return Promise.all(names.map(async (n) => parseRig(await fetchJson(new URL(`${n}.json`, base).href), `rigs/${n}.json`)));
}

/** Each rig's contact radius from the exported manifest (served at the site root, models/). */
async function contactRadii(): Promise<Map<string, number>> {
  const catalog = parseManifest(await fetchJson(new URL('../../models/manifest.json', location.href).href), 'models/manifest.json');
  return new Map([...catalog.rigs].map(([name, r]) => [name, r.entry.reach.contact_radius]));
}

interface Character {
  rig: Rig;
  placement: Group;
  body: Mannequin;
  targets: TargetGizmos;
  pos: Float32Array;
  rot: Float32Array;
  label: HTMLDivElement;
}

function restPose(rig: Rig): { pos: Float32Array; rot: Float32Array } {
  const pos = Float32Array.from(rig.restPositions());
  const rot = new Float32Array(rig.numJoints * 9);
  for (let j = 0; j < rig.numJoints; j++) rot[9 * j] = rot[9 * j + 4] = rot[9 * j + 8] = 1;
  return { pos, rot };
}

/** Toy FK for the preview only: local rotations (J*9 row-major) -> root-space pos/rot. */
function fk(rig: Rig, local: Float32Array, pos: Float32Array, rot: Float32Array): void {
  const G = new Matrix3(), L = new Matrix3(), P = new Matrix3(), o = new Vector3();
  for (let j = 0; j < rig.numJoints; j++) {
    const p = rig.parents[j];
    L.fromArray(local, 9 * j).transpose(); // fromArray reads column-major; ours are row-major
    o.set(rig.offsets[3 * j], rig.offsets[3 * j + 1], rig.offsets[3 * j + 2]);
    if (p < 0) {
      G.copy(L);
      pos.set([o.x, o.y, o.z], 3 * j);
    } else {
      P.fromArray(rot, 9 * p).transpose();
      o.applyMatrix3(P);
      pos.set([pos[3 * p] + o.x, pos[3 * p + 1] + o.y, pos[3 * p + 2] + o.z], 3 * j);
      G.multiplyMatrices(P, L);
    }
    G.transpose().toArray(rot, 9 * j); // back to row-major
  }
}

function rotX(a: number, out: Float32Array, j: number): void {
  const c = Math.cos(a), s = Math.sin(a);
  out.set([1, 0, 0, 0, c, -s, 0, s, c], 9 * j);
}

async function main(): Promise<void> {
  const [rigs, radii] = await Promise.all([loadRigs(), contactRadii()]);
  const container = document.querySelector<HTMLDivElement>('#stage')!;
  const stage = createStage(container, { preserveDrawingBuffer: true });
  const xs = placements(rigs.length, SPACING);

  const chars: Character[] = rigs.map((rig, i) => {
    const placement = new Group();
    placement.name = rig.name;
    placement.position.x = xs[i];
    stage.scene.add(placement);
    const body = new Mannequin(rig, { color: COLORS[i % COLORS.length] });
    placement.add(body.group);
    const { pos, rot } = restPose(rig);
    body.update(pos, rot);
    const targets = new TargetGizmos({ contactRadius: radii.get(rig.name) });
    placement.add(targets.group);
    // targets ahead of each shoulder, at chest height
    const H = rig.height;
    for (const h of [0, 1] as const) {
      const s = rig.role(h === 0 ? 'left_upper_arm' : 'right_upper_arm');
      targets.setTarget(h, [pos[3 * s] + (h === 0 ? 0.12 : -0.12) * H, pos[3 * s + 1] - 0.1 * H, 0.3 * H]);
    }
    const label = document.createElement('div');
    label.className = 'label';
    label.innerHTML = `${rig.name}<small>${rig.numJoints} joints · ${rig.height.toFixed(2)} m</small>`;
    document.body.appendChild(label);
    return { rig, placement, body, targets, pos, rot, label };
  });

  stage.camera.position.set(0, 2.6, 8.5);
  const focus = chars.find((c) => c.rig.name === flags.get('focus'));
  if (focus) stage.camera.position.set(focus.placement.position.x + 1.2, 1.8, 3);
  stage.frame(focus ? [focus.body.group] : chars.map((c) => c.placement), 1.0);

  if (flags.has('drag')) {
    const mid = chars[Math.floor(chars.length / 2)];
    mid.targets.attachDrag(stage.camera, stage.renderer.domElement, stage.controls, (hand, p) => {
      status.textContent = `${mid.rig.name} ${hand === 0 ? 'left' : 'right'} target ${p.toArray().map((v) => v.toFixed(2)).join(', ')}`;
    });
  }

  const anim = flags.has('anim');
  for (const c of chars) c.targets.setTrailVisible(flags.has('trails'));
  const locals = chars.map((c) => restPose(c.rig).rot);
  const w = new Vector3();
  const handJoints = chars.map((c) => c.rig.keyJoints.slice(0, 2));
  stage.onFrame((_dt, t) => {
    chars.forEach((c, i) => {
      if (anim) {
        const rig = c.rig, L = locals[i];
        rotX(-1.1 - 0.5 * Math.sin(t * 1.3 + i), L, rig.role('left_upper_arm'));
        rotX(-0.6 - 0.6 * Math.sin(t * 1.7 + i), L, rig.role('left_forearm'));
        rotX(-0.4 + 0.4 * Math.sin(t * 1.1 + i), L, rig.role('right_upper_arm'));
        rotX(-0.9, L, rig.role('right_forearm'));
        fk(rig, L, c.pos, c.rot);
        c.body.update(c.pos, c.rot);
        for (const h of [0, 1] as const) {
          const j = handJoints[i][h];
          const hp = c.pos.subarray(3 * j, 3 * j + 3);
          c.targets.pushTrail(h, hp);
          if (radii.has(c.rig.name)) c.targets.updateContact(h, hp);
        }
      }
      c.targets.update(t);
      // label under the feet
      w.set(0, 0, 0.35).applyMatrix4(c.placement.matrixWorld).project(stage.camera);
      c.label.style.left = `${((w.x + 1) / 2) * container.clientWidth}px`;
      c.label.style.top = `${((1 - w.y) / 2) * container.clientHeight + 6}px`;
    });
  });
  stage.start();
  requestAnimationFrame(() => requestAnimationFrame(() => {
    status.textContent = `${rigs.length} rigs at rest`;
    document.body.dataset.ready = '1';
  }));
}

main().catch((e) => {
  status.textContent = e instanceof Error ? e.message : String(e);
  status.classList.add('error');
  console.error(e);
});
