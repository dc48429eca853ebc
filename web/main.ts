/**
 * The demo page: a OneRigView filling the window, a lil-gui panel, live readouts (backend,
 * ms per step, frame rate, contact accuracy), per-hand distance curves (uPlot) and the MoE
 * gating weights. Exposes the view's API as window.oneRig (see README).
 *
 * URL parameters (all optional): view=all|single|crowd, n=N (the crowd's size: N characters of
 * the default view's models on a grid, drawn instanced, autoplay on; 1..MAX_CROWD), rig=R2, technique=fe|fc-cat|fs, mogen=moe|lstm,
 * start=reference|cold|warm-frozen|warm-tuned, compare=none|cold|warm-frozen|warm-tuned|reference,
 * backend=auto|wasm|webgpu, threads=N (wasm threads; default: up to 4 when cross-origin isolated),
 * wasmbuild=plain|jsep (the onnxruntime-web build of the wasm backend; benchmarks compare them),
 * graphfirst=0 (the first frames wait for onnxruntime instead of stepping on the graph
 * interpreter while it starts: runtime/graph.ts; benchmarks compare them),
 * body=mesh|mannequin (a rig imported with its own skinned mesh, e.g. the robot, is drawn as that
 * mesh or as a capsule mannequin; default mesh),
 * quality=auto|full|light (drawing: MSAA and a 2048² shadow map, or neither; auto = light on
 * software WebGL, scene.ts softwareGL),
 * autoplay=1, paused=1, render=0 (no drawing: for benchmarks), faults=1 (the worker honours the
 * e2e suite's fault requests: a test hook, see protocol.ts FaultRequest).
 *
 * Errors show as toasts (role="alert"); a character whose model stopped running keeps its
 * caption, marked failed; one whose model did not load leaves the stage.
 */
import { simOptions } from './boot'; // first: it starts the worker (its graph has no three.js)
import { pageMark } from './app/sim';
import GUI from 'lil-gui';
import uPlot from 'uplot';
import 'uplot/dist/uPlot.min.css';
import type { ModelEntry, Start } from './core/manifest';
import type { Body, Vec3 } from './app/view';
import type { BackendChoice, HandName } from './runtime/protocol';

// the rendering code (three.js and the view, most of the page's script) after the worker is off
const [{ BODIES, OneRigView }, { HAND_COLORS }] = await Promise.all([import('./app/view'), import('./render/targets')]);
pageMark('view');

const params = new URLSearchParams(location.search);
const $ = <T extends HTMLElement>(sel: string) => document.querySelector(sel) as T;
const stageEl = $('#stage'), loading = $('#loading'), toasts = $('#toasts');

function toast(message: string, kind: 'error' | 'notice' = 'notice') {
  const el = document.createElement('div');
  el.className = `toast ${kind}`;
  el.textContent = message;
  el.setAttribute('role', kind === 'error' ? 'alert' : 'status');
  toasts.append(el);
  if (kind === 'notice') setTimeout(() => el.remove(), 8000);
  else el.addEventListener('click', () => el.remove());
}

const body: Body = BODIES.includes(params.get('body') as Body) ? (params.get('body') as Body) : 'mesh';
if (params.has('body') && params.get('body') !== body) toast(`body must be mesh or mannequin, not ${JSON.stringify(params.get('body'))}: showing the mesh`, 'error');
if (params.has('quality') && !['auto', 'full', 'light'].includes(params.get('quality')!)) toast(`quality must be auto, full or light, not ${JSON.stringify(params.get('quality'))}: drawing at auto`, 'error');
const view = new OneRigView(stageEl, {
  ...simOptions, // the worker's (boot.ts started it before this script had loaded)
  body,
  preserveDrawingBuffer: true,
  ...(['full', 'light'].includes(params.get('quality') ?? '') ? { quality: params.get('quality') as 'full' | 'light' } : {}),
});
view.on('error', (e) => {
  toast(e.message, 'error');
  if (e.id) markFailed(document.querySelector<HTMLElement>(`#captions .caption[data-id="${e.id}"]`), e.message);
});

function markFailed(caption: HTMLElement | null, message: string) {
  caption?.classList.add('failed');
  caption?.setAttribute('title', message);
}
const notices: string[] = [];
view.on('notice', (e) => {
  notices.push(e.message);
  toast(e.message);
});
// the files' progress, summed, written at most every 200 ms: every chunk of six parallel
// downloads would redraw the card ~150 times, each a composited frame the GPU must draw
// before the first pose's (a software rasteriser's frames cost 100+ ms)
const loads = new Map<string, { loaded: number; total: number }>();
let progressShown = 0;
view.on('progress', (p) => {
  loads.set(p.what, { loaded: p.loaded, total: p.total });
  const now = performance.now();
  if (now - progressShown < 200 && p.loaded !== p.total) return;
  progressShown = now;
  let loaded = 0, total = 0;
  for (const f of loads.values()) {
    loaded += f.loaded;
    total += f.total;
  }
  const files = loads.size === 1 ? p.what : `${loads.size} models`;
  loading.textContent = `Loading ${files}… ${total ? `${Math.round((100 * loaded) / total)} %` : `${Math.round(loaded / 1e3)} kB`}`;
});

// ---- panel --------------------------------------------------------------------------------
/** The largest crowd the panel and ?n= offer (the worker takes any batch; this bounds the page). */
const MAX_CROWD = 512;
function crowdSize(): number {
  const raw = params.get('n');
  if (raw === null) return 32;
  const n = Number(raw);
  if (Number.isInteger(n) && n >= 1 && n <= MAX_CROWD) return n;
  toast(`n must be an integer number of characters in 1..${MAX_CROWD}, not ${JSON.stringify(raw)}: showing 32`, 'error');
  return 32;
}

const VIEWS = ['all', 'single', 'crowd'];
const state = {
  view: VIEWS.includes(params.get('view') ?? '') ? params.get('view')! : 'all',
  n: crowdSize(),
  rig: params.get('rig') ?? 'R2',
  technique: params.get('technique') ?? 'fe',
  mogen: params.get('mogen') ?? 'moe',
  start: (params.get('start') ?? '') as Start, // none: the default view's start for the rig (refreshOptions)
  compare: params.get('compare') ?? 'cold',
  backend: (params.get('backend') as BackendChoice) || 'auto',
  hand: 'auto' as HandName | 'auto',
  autoplay: params.get('autoplay') === '1',
  paused: params.get('paused') === '1',
  speed: 1,
  trails: false,
  body,
  reset: () => void view.reset(),
  step: () => void view.step(1),
};

const gui = new GUI({ title: 'One Rig', container: $('#panel') });
const TECHNIQUES: Record<string, string> = { fe: 'FE (feature encoding)', 'fc-cat': 'FC-CAT (clustering)', fs: 'FS (feature selection)', 'fc-in': 'FC-IN' };
const STARTS: Record<string, string> = { reference: 'reference (E1)', cold: 'cold (E2)', 'warm-frozen': 'warm, frozen core (E3)', 'warm-tuned': 'warm, tuned (E4)' };

let models: ModelEntry[] = [];
const ctl: Record<string, ReturnType<GUI['add']>> = {};

function options(key: 'technique' | 'mogen' | 'start', filter: Partial<ModelEntry>) {
  const vals = new Set(models.filter((m) => Object.entries(filter).every(([k, v]) => (m as unknown as Record<string, unknown>)[k] === v)).map((m) => m[key] as string));
  return [...vals];
}

function chosenModel(start = state.start): ModelEntry | undefined {
  return models.find((m) => m.rig === state.rig && m.technique === state.technique && m.mogen === state.mogen && m.start === start);
}

/** The start of the default view's model for the chosen rig, technique and MoGen, if it is one of starts
 * (what the "all rigs" view runs for that rig; the widget's default start follows it the same way). */
function shippedStart(starts: string[]): string | undefined {
  const shipped = view.catalog!.manifest.default_view.map((id) => models.find((m) => m.id === id))
    .find((m) => m?.rig === state.rig && m.technique === state.technique && m.mogen === state.mogen);
  return shipped && starts.includes(shipped.start) ? shipped.start : undefined;
}

function refreshOptions() {
  const techs = options('technique', { rig: state.rig });
  if (!techs.includes(state.technique)) state.technique = techs[0];
  const mogens = options('mogen', { rig: state.rig, technique: state.technique as ModelEntry['technique'] });
  if (!mogens.includes(state.mogen)) state.mogen = mogens[0];
  const starts = options('start', { rig: state.rig, technique: state.technique as ModelEntry['technique'], mogen: state.mogen as ModelEntry['mogen'] });
  if (!starts.includes(state.start)) state.start = (shippedStart(starts) ?? (starts.includes('warm-frozen') ? 'warm-frozen' : starts[0])) as Start;
  ctl.technique.options(Object.fromEntries(techs.map((t) => [TECHNIQUES[t] ?? t, t]))).setValue(state.technique);
  ctl.mogen.options(mogens).setValue(state.mogen);
  ctl.start.options(Object.fromEntries(starts.map((s) => [STARTS[s] ?? s, s]))).setValue(state.start);
  const cmp = ['none', ...options('start', { rig: state.rig, technique: 'fe', mogen: 'moe' }).filter((s) => s !== state.start)];
  if (!cmp.includes(state.compare)) state.compare = cmp.includes('cold') ? 'cold' : 'none';
  ctl.compare.options(Object.fromEntries(cmp.map((s) => [s === 'none' ? 'none' : `FE-MoE ${STARTS[s] ?? s}`, s]))).setValue(state.compare);
  for (const k of ['rig', 'technique', 'mogen', 'start', 'compare']) ctl[k].enable(state.view === 'single');
  ctl.n.enable(state.view === 'crowd');
}

let applying = Promise.resolve();
function apply() {
  applying = applying.then(async () => {
    refreshOptions();
    let ids: string[];
    const crowd = state.view === 'crowd';
    if (state.view === 'all') {
      ids = view.catalog!.manifest.default_view;
    } else if (crowd) { // the default view's rigs in turn, each with its own autoplay targets
      const all = view.catalog!.manifest.default_view;
      ids = Array.from({ length: state.n }, (_, k) => all[k % all.length]);
      if (!state.autoplay) {
        state.autoplay = true;
        gui.controllersRecursive().forEach((c) => c.updateDisplay());
      }
    } else {
      const main = chosenModel();
      ids = main ? [main.id] : [];
      if (state.compare !== 'none') {
        const other = models.find((m) => m.rig === state.rig && m.technique === 'fe' && m.mogen === 'moe' && m.start === state.compare);
        if (other && other.id !== main?.id) ids = [other.id, ...ids];
      }
    }
    await view.setModels(ids, { layout: crowd ? 'grid' : 'row' });
    if (crowd) await view.autoplay(true);
    view.linkTargets = state.view === 'single'; // a cold and a warm model reach for the same targets
    buildCaptions(crowd);
    resetPlots();
    writeQuery();
  }).catch((e) => toast(String(e.message ?? e), 'error'));
  return applying;
}

/** The page's options in its URL (what a reload or a shared link shows again). */
function writeQuery() {
  const crowd = state.view === 'crowd';
  const q = new URLSearchParams({ view: state.view, ...(state.view === 'single' ? { rig: state.rig, technique: state.technique, mogen: state.mogen, start: state.start, compare: state.compare } : {}),
    ...(crowd ? { n: String(state.n) } : {}), ...(state.body !== 'mesh' ? { body: state.body } : {}) });
  history.replaceState(null, '', `?${q}`);
}

// ---- readouts ------------------------------------------------------------------------------
const readout = $('#readout');
const badge = $('#backend');
let fpsFrames = 0, fpsT0 = performance.now(), fps = 0;
view.on('render', () => { // frames drawn (the stage draws on demand: none while paused and untouched)
  fpsFrames++;
  const now = performance.now();
  if (now - fpsT0 > 500) {
    fps = (1000 * fpsFrames) / (now - fpsT0);
    fpsFrames = 0;
    fpsT0 = now;
  }
});

/** One caption per character (name, start, MoE gating bars); none for a crowd. */
function buildCaptions(crowd = false) {
  const caps = $('#captions');
  caps.replaceChildren();
  if (crowd) return;
  for (const c of view.characters()) {
    const m = view.catalog!.models.get(c.model)!;
    const el = document.createElement('div');
    el.className = 'caption';
    el.dataset.id = c.id;
    el.innerHTML = `<b>${m.rig}</b> <span>${(TECHNIQUES[m.technique] ?? m.technique).split(' ')[0]}-${m.mogen.toUpperCase()}</span> <span class="start ${m.start}">${m.start}</span><div class="bars"></div>`;
    if (c.error) markFailed(el, c.error);
    caps.append(el);
  }
}

function updateCaptions() {
  for (const el of document.querySelectorAll<HTMLElement>('#captions .caption')) {
    const id = el.dataset.id!;
    let info;
    try {
      info = view.slotInfo(id);
    } catch {
      continue;
    }
    const [x, y] = view.screenOf(view.rootPosition(id));
    el.style.transform = `translate(calc(${x.toFixed(1)}px - 50%), ${(y + 8).toFixed(1)}px)`;
    const bars = el.querySelector('.bars')!;
    const g = info.gating;
    if (info.model.mogen !== 'moe') {
      bars.textContent = '';
      continue;
    }
    if (bars.childElementCount !== g.length) bars.replaceChildren(...Array.from(g, () => document.createElement('i')));
    Array.from(bars.children).forEach((b, k) => ((b as HTMLElement).style.height = `${Math.round(4 + 22 * g[k])}px`));
    bars.setAttribute('title', `MoE gating: ${Array.from(g, (v) => v.toFixed(2)).join(' ')}`);
  }
}

// per-hand distance-to-target curves of the first character, last 5 s (uPlot)
const PLOT_N = 300;
const plotData: [number[], number[], number[]] = [[], [], []];
let plot: uPlot | null = null;
function resetPlots() {
  plotData[0].length = plotData[1].length = plotData[2].length = 0;
  const el = $('#plot');
  plot?.destroy();
  plot = new uPlot({
    width: el.clientWidth || 300, height: 84, legend: { show: true }, cursor: { show: false },
    scales: { x: { time: false }, y: { range: [0, 1] } },
    axes: [{ show: false }, { size: 36, stroke: '#8a909a', grid: { stroke: 'rgba(128,128,128,0.15)' } }],
    series: [{}, { label: 'left hand (m)', stroke: HAND_COLORS[0], width: 2 }, { label: 'right hand (m)', stroke: HAND_COLORS[1], width: 2 }],
  }, plotData, el);
}

let lastReadout = 0;
view.on('frame', ({ frame, stats }) => {
  const chars = view.characters();
  if (chars.length) {
    const first = chars[chars.length - 1].id;
    const d = view.slotInfo(first).dist;
    plotData[0].push(frame);
    plotData[1].push(d[0]);
    plotData[2].push(d[1]);
    if (plotData[0].length > PLOT_N) for (const a of plotData) a.shift();
  }
  const now = performance.now();
  if (now - lastReadout > 250) {
    lastReadout = now;
    plot?.setData(plotData);
    badge.textContent = stats.backend ?? '…';
    badge.className = `badge ${stats.backend ?? ''}`;
    const acc = stats.contactAccuracy === null ? '–' : `${Math.round(100 * stats.contactAccuracy)} %`;
    readout.innerHTML = `<span>step <b>${stats.msPerStep.p50.toFixed(2)}</b> / ${stats.msPerStep.p95.toFixed(2)} ms (p50/p95)</span>`
      + `<span><b>${fps.toFixed(0)}</b> fps</span><span>frame ${stats.framesStepped}</span><span>contact <b>${acc}</b></span>`
      + `<span>${stats.characters} characters</span>`;
  }
});
view.on('render', () => updateCaptions());

// ---- keyboard -----------------------------------------------------------------------------
addEventListener('keydown', (e) => {
  if ((e.target as HTMLElement)?.closest?.('input, select, textarea')) return;
  const k = e.key.toLowerCase();
  const set = (key: keyof typeof state, v: unknown) => {
    (state as Record<string, unknown>)[key] = v;
    gui.controllersRecursive().forEach((c) => c.updateDisplay());
  };
  if (k === 'l') set('hand', 'left');
  else if (k === 'r' && !e.shiftKey) set('hand', 'right');
  else if (k === 'a') set('hand', 'auto');
  else if (k === ' ') {
    e.preventDefault();
    set('paused', !state.paused);
    void (state.paused ? view.pause() : view.resume());
  } else if (k === 'n') void view.step(1);
  else if (k === 'backspace' || (k === 'r' && e.shiftKey)) void view.reset();
  else if (k === 'p') {
    set('autoplay', !state.autoplay);
    void view.autoplay(state.autoplay);
  } else if (k === 't') {
    set('trails', !state.trails);
    view.setTrails(state.trails);
  } else if (k === 'v') {
    set('view', state.view === 'all' ? 'single' : 'all');
    void apply();
  } else if (/^[1-9]$/.test(k)) {
    const rigs = [...view.catalog!.rigs.keys()];
    const r = rigs[Number(k) - 1];
    if (r) {
      set('rig', r);
      set('view', 'single');
      void apply();
    }
  }
  view.hand = state.hand;
});

// ---- start -----------------------------------------------------------------------------------
const api = {
  ready: view.ready.then(async () => {
    models = [...view.catalog!.models.values()];
    const rigs = [...view.catalog!.rigs.keys()];
    if (!rigs.includes(state.rig)) state.rig = rigs[0];
    ctl.view = gui.add(state, 'view', { 'all rigs': 'all', 'single rig': 'single', crowd: 'crowd' }).onChange(apply);
    ctl.n = gui.add(state, 'n', 1, MAX_CROWD, 1).name('crowd size').onFinishChange(apply);
    ctl.rig = gui.add(state, 'rig', rigs).onChange(apply);
    ctl.technique = gui.add(state, 'technique', []).onChange(apply);
    ctl.mogen = gui.add(state, 'mogen', []).name('MoGen').onChange(apply);
    ctl.start = gui.add(state, 'start', []).onChange(apply);
    ctl.compare = gui.add(state, 'compare', []).name('next to').onChange(apply);
    gui.add(state, 'hand', { auto: 'auto', left: 'left', right: 'right' }).name('click moves').onChange((h: HandName | 'auto') => (view.hand = h));
    gui.add(state, 'backend', { auto: 'auto', webgpu: 'webgpu', wasm: 'wasm' }).onChange((b: BackendChoice) =>
      view.backend(b).catch((e) => toast(String(e.message ?? e), 'error')));
    gui.add(state, 'autoplay').onChange((v: boolean) => view.autoplay(v));
    gui.add(state, 'paused').onChange((v: boolean) => (v ? view.pause() : view.resume()));
    gui.add(state, 'speed', 0.25, 2, 0.25).onChange((v: number) => view.speed(v));
    gui.add(state, 'trails').name('hand trails').onChange((v: boolean) => view.setTrails(v));
    gui.add(state, 'body', { 'its own mesh': 'mesh', mannequin: 'mannequin' }).name('imported character').onChange((b: Body) => {
      view.setBody(b);
      writeQuery();
    });
    gui.add(state, 'step').name('step one frame (N)');
    gui.add(state, 'reset').name('reset (⇧R)');
    if (window.innerWidth < 700) gui.close();
    view.hand = state.hand;
    if (state.paused) await view.pause(); // before any character exists: frame 0 is the start pose
    await apply();
    if (state.autoplay) await view.autoplay(true);
    if (params.get('render') === '0') view.stage.stop(); // benchmarks: time the simulation alone
    loading.hidden = true;
  }).catch((e) => {
    loading.textContent = String(e.message ?? e);
    loading.classList.add('error');
    throw e;
  }),
  characters: () => view.characters(),
  setTarget: (id: string, hand: HandName, p: Vec3) => view.setTarget(id, hand, p),
  handPositions: (id: string) => view.handPositions(id),
  /** the hand bones of a character's own mesh, world [left, right]; null when it draws no mesh */
  meshHands: (id: string) => view.meshHands(id),
  setBody: (b: Body) => {
    view.setBody(b);
    state.body = b;
    gui.controllersRecursive().forEach((c) => c.updateDisplay());
    writeQuery();
  },
  targets: (id: string) => view.targets(id),
  pose: (id: string) => view.pose(id),
  stats: () => view.stats(),
  on: (type: 'contact' | 'frame' | 'error' | 'notice', fn: (e: unknown) => void) => view.on(type, fn),
  pause: () => view.pause(),
  resume: () => view.resume(),
  step: (n = 1) => view.step(n),
  reset: () => view.reset(),
  autoplay: (on: boolean, seed?: number) => view.autoplay(on, seed),
  placeAt: (x: number, y: number) => view.placeAt(x, y),
  /** every notice shown so far (e.g. a WebGPU fallback) */
  notices: () => notices.slice(),
  screenOf: (p: Vec3) => view.screenOf(p),
  view,
};
(window as unknown as { oneRig: typeof api }).oneRig = api;
