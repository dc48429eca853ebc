/**
 * <one-rig-reach>: a live reaching character for any page, as one ES module.
 *
 *   <script type="module" src="https://HOST/PATH/one-rig-reach.js"></script>
 *   <one-rig-reach rig="R4" technique="fe" start="warm-frozen" autoplay></one-rig-reach>
 *
 * Attributes (all live): rig, technique (fe | fc-cat | fs), mogen (moe | lstm), start (reference |
 * cold | warm-frozen | warm-tuned; default: the start of the rig's model in the manifest's
 * default view, else reference on R1 and warm-frozen elsewhere), models (base URL of manifest.json and the .onnx files;
 * default: models/ next to this module), autoplay, interactive ("false" turns click-to-place
 * off), camera (front | three-quarter | side), background (a CSS colour or "transparent"), body
 * (mesh | mannequin: a rig imported with its own skinned mesh, e.g. rig="robot", is drawn as that
 * mesh or as a capsule mannequin; default mesh).
 * Methods: setTarget(hand, [x, y, z]), handPositions(), pose(), stats(); property `ready`. The hands
 * and pose are the ones drawn (the rig's skeleton under the predicted rotations).
 * Events: ready (once per load of the element, as <model-viewer>'s load: the first character is
 * placed and animating after it was connected; detail: {model}), model-change (a later attribute
 * change put another model in; detail: {model}), contact (a drawn hand touches its target;
 * detail: {hand, frame}), error (an attribute, a model file or a run failed; detail: {message};
 * the message also shows inside the element).
 *
 * Attribute changes made together (in one task, as the parser sets them) are applied once.
 *
 * Every widget on a page shares one worker, and the worker one session per model. A widget
 * off screen holds (no rendering, no stepping); a removed one frees its characters and any
 * session no one else uses. Styles live in a constructable stylesheet inside the shadow root
 * (nothing leaks in or out, and a strict CSP without 'unsafe-inline' allows it).
 */
import type { Start } from '../core/manifest';
import { BODIES, type Body, OneRigView, type Vec3 } from '../app/view';
import { workerClient } from '../app/sim';
import type { HandName } from '../runtime/protocol';

const BASE = import.meta.env.DEV ? new URL('./', document.baseURI) : new URL('./', import.meta.url);
const ATTRS = ['rig', 'technique', 'mogen', 'start', 'models', 'autoplay', 'interactive', 'camera', 'background', 'body'] as const;
const STARTS: readonly Start[] = ['reference', 'cold', 'warm-frozen', 'warm-tuned'];
const CAMERAS: Record<string, number> = { front: 0, 'three-quarter': Math.PI / 5, side: Math.PI / 2 };

const sheet = new CSSStyleSheet();
sheet.replaceSync(`
  :host { display: block; position: relative; width: 100%; aspect-ratio: 4 / 3; min-height: 200px;
    contain: content; border-radius: 10px; overflow: hidden; background: var(--one-rig-background, #eef0f3); }
  .stage { position: absolute; inset: 0; touch-action: none; }
  .stage canvas { display: block; width: 100%; height: 100%; }
  .error { position: absolute; left: 8px; right: 8px; bottom: 8px; padding: 6px 8px; border-radius: 6px;
    font: 12px/1.4 ui-monospace, monospace; color: #b3261e; background: rgba(255, 255, 255, 0.9); }
  .error[hidden] { display: none; }
  .label { position: absolute; left: 8px; top: 6px; font: 600 12px/1.4 system-ui, sans-serif; color: #5d636e; }
`);

export class OneRigReach extends HTMLElement {
  static observedAttributes = [...ATTRS];
  private view: OneRigView | null = null;
  private readonly stageEl: HTMLDivElement;
  private readonly errorEl: HTMLDivElement;
  private readonly labelEl: HTMLDivElement;
  private observer: IntersectionObserver | null = null;
  private pending: Promise<void> = Promise.resolve();
  /** an apply is queued and not started: further attribute changes ride along with it */
  private queued = false;
  /** the element's ready event has fired since it was connected */
  private loaded = false;
  private lastError = '';
  private readyResolve!: () => void;
  /** Resolves when the first character is loaded and animating. */
  readonly ready: Promise<void>;
  private modelsUrl = '';

  constructor() {
    super();
    const root = this.attachShadow({ mode: 'open' });
    root.adoptedStyleSheets = [sheet];
    this.stageEl = document.createElement('div');
    this.stageEl.className = 'stage';
    this.labelEl = document.createElement('div');
    this.labelEl.className = 'label';
    this.errorEl = document.createElement('div');
    this.errorEl.className = 'error';
    this.errorEl.hidden = true;
    this.errorEl.setAttribute('role', 'alert');
    root.append(this.stageEl, this.labelEl, this.errorEl);
    this.ready = new Promise((r) => (this.readyResolve = r));
  }

  connectedCallback(): void {
    this.observer = new IntersectionObserver((entries) => {
      const visible = entries.some((e) => e.isIntersecting);
      void this.view?.hold(!visible);
    });
    this.observer.observe(this);
    this.update();
  }

  disconnectedCallback(): void {
    this.observer?.disconnect();
    this.observer = null;
    this.loaded = false; // connected again, it loads again: a new ready event
    const v = this.view;
    this.view = null;
    this.pending = this.pending.then(() => v?.dispose());
  }

  attributeChangedCallback(): void {
    if (this.isConnected) this.update();
  }

  // ---- the element's API ------------------------------------------------------------------
  /** Move a hand's target (world metres; null: home). Rejects, rather than waits, if no character loaded. */
  async setTarget(hand: HandName, p: Vec3 | null): Promise<void> {
    await this.pending; // the attributes given so far are applied (or failed)
    if (!this.view?.characters().length) throw new Error(`one-rig-reach: no character loaded${this.lastError ? ` (${this.lastError})` : ''}`);
    return this.view.setTarget('c0', hand, p);
  }

  /** World positions of the drawn hands, [left, right]; null before the character is placed. */
  handPositions(): [Vec3, Vec3] | null {
    return this.view?.characters().length ? this.view.handPositions('c0') : null;
  }

  /** The drawn pose ({joints, positions, rotations}); null before the character is placed. */
  pose() {
    return this.view?.characters().length ? this.view.pose('c0') : null;
  }

  stats() {
    return this.view ? this.view.stats() : Promise.resolve(null);
  }

  /** The model id this widget shows ('' until loaded). */
  get model(): string {
    return this.view?.characters()[0]?.model ?? '';
  }

  // ---- internals ----------------------------------------------------------------------------
  private fail(message: string): void {
    this.lastError = message;
    this.errorEl.textContent = `one-rig-reach: ${message}`;
    this.errorEl.hidden = false;
    this.dispatchEvent(new CustomEvent('error', { detail: { message } }));
  }

  private update(): void {
    if (this.queued) return;
    this.queued = true;
    this.pending = this.pending.then(() => {
      this.queued = false;
      return this.apply();
    }).catch((e) => this.fail(String((e as Error).message ?? e)));
  }

  private async apply(): Promise<void> {
    if (!this.isConnected) return;
    const bg = this.getAttribute('background');
    this.style.setProperty('--one-rig-background', bg === 'transparent' ? 'transparent' : bg || '#eef0f3');
    const models = new URL(this.getAttribute('models') || 'models/', BASE).href;
    if (this.view && models !== this.modelsUrl) {
      await this.view.dispose();
      this.view = null;
    }
    if (!this.view) {
      this.modelsUrl = models;
      this.view = new OneRigView(this.stageEl, {
        modelsUrl: models, ortUrl: new URL('ort/', BASE).href, client: workerClient(),
        interactive: this.getAttribute('interactive') !== 'false',
      });
      this.view.on('contact', (e) => this.dispatchEvent(new CustomEvent('contact', { detail: { hand: e.hand, frame: e.frame } })));
      this.view.on('error', (e) => this.fail(e.message));
    }
    const view = this.view;
    await view.ready;
    const cat = view.catalog!;
    const rig = this.getAttribute('rig') || 'R1';
    if (!cat.rigs.has(rig)) throw new Error(`unknown rig "${rig}"; known: ${[...cat.rigs.keys()].join(', ')}`);
    const technique = this.getAttribute('technique') || 'fe';
    const mogen = this.getAttribute('mogen') || 'moe';
    const shipped = cat.manifest.default_view.map((id) => cat.models.get(id))
      .find((m) => m?.rig === rig && m.technique === technique && m.mogen === mogen);
    const start = this.getAttribute('start') || shipped?.start || (rig === 'R1' ? 'reference' : 'warm-frozen');
    if (!STARTS.includes(start as Start)) throw new Error(`start must be one of ${STARTS.join(', ')}, not "${start}"`);
    const camera = this.getAttribute('camera') || 'three-quarter';
    if (!(camera in CAMERAS)) throw new Error(`camera must be one of ${Object.keys(CAMERAS).join(', ')}, not "${camera}"`);
    const body = this.getAttribute('body') || 'mesh';
    if (!BODIES.includes(body as Body)) throw new Error(`body must be one of ${BODIES.join(', ')}, not "${body}"`);
    view.setBody(body as Body);
    const model = [...cat.models.values()].find((m) => m.rig === rig && m.technique === technique && m.mogen === mogen && m.start === start);
    if (!model) {
      const have = [...cat.models.values()].filter((m) => m.rig === rig).map((m) => `${m.technique}/${m.mogen}/${m.start}`);
      throw new Error(`no ${technique}/${mogen}/${start} model for ${rig}; it has ${have.join(', ')}`);
    }
    this.errorEl.hidden = true;
    this.lastError = '';
    const swapped = this.model !== model.id;
    if (swapped) {
      await view.setModels([model.id]);
      if (!view.characters().length) return; // its model did not load: the view's error event has said why
      const yaw = CAMERAS[camera];
      const cam = view.stage.camera, target = view.stage.controls.target;
      const d = cam.position.distanceTo(target);
      cam.position.set(target.x + d * Math.sin(yaw), cam.position.y, target.z + d * Math.cos(yaw));
      view.stage.controls.update();
    }
    this.labelEl.textContent = `${model.rig} · ${model.technique.toUpperCase()}-${model.mogen.toUpperCase()} · ${model.start}`;
    await view.autoplay(this.hasAttribute('autoplay') && this.getAttribute('autoplay') !== 'false');
    if (!this.loaded) {
      this.loaded = true;
      this.readyResolve();
      this.dispatchEvent(new CustomEvent('ready', { detail: { model: model.id } }));
    } else if (swapped) {
      this.dispatchEvent(new CustomEvent('model-change', { detail: { model: model.id } }));
    }
  }
}

if (!customElements.get('one-rig-reach')) customElements.define('one-rig-reach', OneRigReach);
