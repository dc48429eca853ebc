/**
 * OneRigView: characters on a stage, driven by the simulation worker. It is the public API of
 * the demo page (window.oneRig) and of the <one-rig-reach> widget, and the only place that
 * ties the runtime (worker protocol) to the render layer (web/render).
 *
 * Characters with the same model form one worker group (one batched run per frame). Targets
 * and positions in this API are world metres; the worker works in each character's root
 * space, and `placement` converts (a character stands at its placement, facing +Z turned by yaw).
 *
 * Faults stay with their characters: a model that fails to load takes its characters off the
 * stage, one whose run fails leaves them standing where they stopped (characters() gives them
 * an `error`); either way an `error` event names each character (`id`), and the rest run on.
 * Bad values (a target that is not 3 finite numbers within MAX_TARGET_M of the character, an
 * unknown id or hand, a step outside 0..MAX_STEP frames) are refused with an Error saying so.
 */
import { Box3, Fog, Raycaster, Vector2, Vector3, Group as ThreeGroup } from 'three';
import { inContact } from '../core/autoplay';
import { unpackBlocks } from '../core/features';
import type { Catalog, Layout, ModelEntry, RigEntry } from '../core/manifest';
import { parseManifest } from '../core/manifest';
import { fromRootSpace, toRootSpace } from '../core/kinematics';
import { PoseToBones } from '../core/pose';
import { fileSource, type Rig } from '../rig';
import { CrowdMannequins } from '../render/crowd';
import { Mannequin } from '../render/mannequin';
import { loadSkin, SkinnedCharacter } from '../render/skinned';
import { nearestCharacter, pickTarget } from '../render/picking';
import { createStage, gridPlacements, placements, type Quality, type Stage } from '../render/scene';
import { TargetGizmos } from '../render/targets';
import type { SimClient } from '../runtime/client';
import { initSim, pageMark, type SimOptions, workerClient } from './sim';
import {
  frameLayout, HANDS, isFrames, isTarget, MAX_STEP, MAX_TARGET_M, type BackendChoice, type ErrorMessage, type FrameMessage,
  type HandName, type Replies, type Stats,
} from '../runtime/protocol';

export type Vec3 = [number, number, number];

export interface Character {
  id: string;
  rig: string;
  model: string;
  /** why its model stopped running (only when it did): it stands where it stopped */
  error?: string;
}

interface Slot {
  id: string;
  model: ModelEntry;
  layout: Layout;
  rig: Rig;
  entry: RigEntry;
  group: string;
  index: number;
  yaw: number;
  rootPos: Float64Array; // [3] the placement as a root frame, for toRootSpace / fromRootSpace
  rootRot: Float64Array; // [9] its yaw
  root: ThreeGroup;
  /** its own mannequin and target gizmos (row layout), or its slot k of its rig's crowd (grid) */
  mannequin: Mannequin | null;
  /** its rig's own skinned mesh (row layout, a rig with a mesh, once loaded) */
  skin: SkinnedCharacter | null;
  gizmos: TargetGizmos | null;
  crowd: { body: CrowdMannequins; k: number } | null;
  bones: PoseToBones;
  pos: Float32Array; // [J*3] drawn joint positions, root space (bonesOf)
  rot: Float32Array; // [J*9]
  pose: Float32Array; // the model's last pose row, root space
  control: Float32Array; // the last control row: the targets (root space) and costs
  home: Float32Array; // a control row with the rig's home targets
  gating: Float32Array; // [E]
  dist: Float32Array; // [2] drawn hand to target (m), from the worker
  dirty: boolean; // new pose since the last draw
  stale: boolean; // new pose since pos/rot were computed
  error: string | null; // its group's run failed (the worker no longer steps it)
}

/** What draws a character whose rig has its own mesh: that mesh, or the capsule mannequin. */
export type Body = 'mesh' | 'mannequin';
export const BODIES: readonly Body[] = ['mesh', 'mannequin'];

export interface ViewOptions extends SimOptions {
  /** shared simulation (several views on one page use one worker) */
  client?: SimClient;
  catalog?: Catalog;
  interactive?: boolean;
  spacing?: number;
  preserveDrawingBuffer?: boolean;
  /** what draws a rig that has its own skinned mesh (default 'mesh'); setBody changes it */
  body?: Body;
  /** drawing quality (scene.ts StageOptions.quality; default 'auto': light on software WebGL) */
  quality?: Quality | 'auto';
}

type Events = {
  contact: { id: string; hand: HandName; frame: number };
  frame: { frame: number; stats: Stats };
  notice: { message: string };
  /** id: the character it stopped or kept from loading (none: not one character's) */
  error: { message: string; id?: string };
  progress: { what: string; loaded: number; total: number };
  render: { time: number };
};

let viewCounter = 0;

/** dst[0..n) = src[from..from+n) (a loop: no subarray view per call) */
function copyRow(src: Float32Array, from: number, dst: Float32Array, n: number): void {
  for (let i = 0; i < n; i++) dst[i] = src[from + i];
}

/** The stage's fog range (m, scene.ts); a crowd pushes it out to its camera distance. */
const FOG: readonly [number, number] = [9, 34];
/** Body colours of the crowd's rigs, in the catalogue's rig order. */
const CROWD_COLORS = ['#c9ced6', '#d8cbb8', '#b9cbd9', '#c6d6bd', '#d7bfcb', '#d3c7a4'];

/** after the last frame from the worker, how long the view keeps animating (ms) */
const LIVE_MS = 250;

const _ndc = new Vector2();
const _p3 = new Float64Array(3);

/** Row-major rotation about +Y by yaw (radians). */
function yawMatrix(yaw: number): Float64Array {
  const c = Math.cos(yaw), si = Math.sin(yaw);
  return Float64Array.of(c, 0, si, 0, 1, 0, -si, 0, c);
}
const _ray = new Raycaster();
const _v = new Vector3();

export class OneRigView {
  readonly stage: Stage;
  readonly client: SimClient;
  readonly ready: Promise<void>;
  catalog: Catalog | null = null;
  hand: HandName | 'auto' = 'auto';
  /** a click moves the same hand's target of every character (same root-space point) */
  linkTargets = false;
  private autoplayOn = false;
  private dragDetach: (() => void) | null = null;
  private dragSlot: Slot | null = null;
  trails = false;
  private bodyKind: Body;
  private slots: Slot[] = [];
  private readonly prefix = `v${++viewCounter}`;
  private generation = 0;
  private readonly listeners = new Map<keyof Events, Set<(e: never) => void>>();
  private readonly offs: (() => void)[] = [];
  private disposed = false;
  private frameWaiters: { frame: number; resolve: () => void }[] = [];
  /** per worker group: its characters by index in the group, and the layout of its frame data */
  /** the crowd view's instanced mannequins, one per rig (grid layout; empty otherwise) */
  private readonly crowds = new Map<string, { body: CrowdMannequins; next: number }>();
  private byGroup = new Map<string, { slots: (Slot | undefined)[]; layout: ReturnType<typeof frameLayout> | null }>();
  private lastFrame = 0;
  private lastFrameAt = -Infinity; // performance.now() of the last frame from the worker
  /** performance.now() when a pose from the worker was first drawn: ms since the page's navigation started */
  firstPoseAt: number | null = null;
  /** settled when the first pose is drawn (firstPoseAt set) */
  private firstPoseSeen!: () => void;
  private readonly firstPose = new Promise<void>((r) => (this.firstPoseSeen = r));
  /** performance.now() when the worker's first frame arrived (the pose it carries is drawn at the next animation frame) */
  firstFrameAt: number | null = null;
  private lastStats: Stats | null = null;

  constructor(readonly container: HTMLElement, readonly options: ViewOptions) {
    this.bodyKind = options.body ?? 'mesh';
    this.client = options.client ?? workerClient();
    // the worker's init (its runtime, the manifest, preloaded models) first: the stage's WebGL
    // context and first draw take the main thread for a while, the worker need not wait for it
    this.ready = this.init();
    this.stage = createStage(container, { preserveDrawingBuffer: options.preserveDrawingBuffer, renderOnDemand: true, quality: options.quality });
    pageMark('stage');
    this.offs.push(this.client.on('frame', (m) => this.onFrame(m)));
    this.offs.push(this.client.on('notice', (m) => this.emit('notice', { message: m.message })));
    this.offs.push(this.client.on('error', (m) => this.onError(m)));
    this.offs.push(this.client.on('progress', (m) => this.emit('progress', m)));
    // drawing happens once per rendered frame, however many simulation frames arrived; a page
    // that gets no frames (paused) and is not touched draws nothing (the stage renders on demand)
    this.offs.push(this.stage.onFrame((_dt, time) => {
      const slots = this.slots;
      const live = performance.now() - this.lastFrameAt < LIVE_MS; // frames are coming: animate the gizmos too
      let drew = false;
      for (let i = 0; i < slots.length; i++) {
        const s = slots[i];
        if (s.dirty) {
          this.draw(s);
          s.dirty = false;
          drew = true;
        }
        if (live) s.gizmos?.update(time);
      }
      if (drew) for (const c of this.crowds.values()) c.body.commit();
      if (drew && this.firstPoseAt === null && this.lastFrameAt > -Infinity) {
        this.firstPoseAt = performance.now();
        this.firstPoseSeen();
      }
      if (live || drew) this.stage.invalidate();
      if (this.stage.willRender) this.emit('render', { time });
    }));
    if (options.interactive !== false) this.bindPointer();
    this.stage.start();
  }

  /** Init the client unless it already was with these models (a failed init is tried again). */
  private async init(): Promise<void> {
    const { manifest } = await initSim(this.client, this.options);
    this.catalog = this.options.catalog ?? parseManifest(manifest);
    pageMark('init');
  }

  // ---- events ---------------------------------------------------------------------------
  on<K extends keyof Events>(type: K, fn: (e: Events[K]) => void): () => void {
    let set = this.listeners.get(type);
    if (!set) this.listeners.set(type, (set = new Set()));
    set.add(fn as (e: never) => void);
    return () => set!.delete(fn as (e: never) => void);
  }

  private emit<K extends keyof Events>(type: K, e: Events[K]): void {
    for (const fn of this.listeners.get(type) ?? []) (fn as (x: Events[K]) => void)(e);
  }

  // ---- characters -----------------------------------------------------------------------
  /**
   * Replace the characters: one per model id, side by side (layout "row"), or on a grid drawn
   * instanced (layout "grid": the crowd view; CrowdMannequins, one per rig, target balls
   * instead of the gizmos, no trails or drag handles).
   */
  async setModels(modelIds: string[], options: { layout?: 'row' | 'grid' } = {}): Promise<Character[]> {
    await this.ready;
    const cat = this.catalog!;
    for (const id of modelIds) if (!cat.models.has(id)) throw new Error(`unknown model ${id}`);
    await this.clear();
    const gen = ++this.generation;
    const grid = options.layout === 'grid', spacing = this.options.spacing ?? 1.6;
    const spots = grid ? gridPlacements(modelIds.length, spacing) : placements(modelIds.length, spacing).map((x): [number, number] => [x, 0]);
    const byModel = new Map<string, number>();
    if (grid) { // one instanced crowd per rig, sized to its characters
      const perRig = new Map<string, number>();
      for (const mid of modelIds) perRig.set(cat.models.get(mid)!.rig, (perRig.get(cat.models.get(mid)!.rig) ?? 0) + 1);
      const rigs = [...cat.rigs.keys()];
      for (const [name, count] of perRig) {
        const body = new CrowdMannequins(cat.rigs.get(name)!.rig, count, { color: CROWD_COLORS[rigs.indexOf(name) % CROWD_COLORS.length] });
        this.stage.scene.add(body.group);
        this.crowds.set(name, { body, next: 0 });
      }
    }
    const slots: Slot[] = modelIds.map((mid, i) => {
      const model = cat.models.get(mid)!, layout = cat.layouts.get(mid)!;
      const { rig, entry } = cat.rigs.get(model.rig)!;
      const index = byModel.get(mid) ?? 0;
      byModel.set(mid, index + 1);
      const [x, z] = spots[i];
      const root = new ThreeGroup();
      root.position.set(x, 0, z);
      let mannequin: Mannequin | null = null, gizmos: TargetGizmos | null = null, crowd: Slot['crowd'] = null;
      if (grid) {
        const c = this.crowds.get(model.rig)!;
        crowd = { body: c.body, k: c.next++ };
        root.updateMatrix(); // never in the scene: its matrix places the crowd's instances
      } else {
        mannequin = new Mannequin(rig);
        // a rig drawn as its own mesh shows nothing until the mesh is on (loadSkin), not a
        // mannequin that turns into it
        mannequin.visible = !(this.bodyKind === 'mesh' && entry.mesh && fileSource(rig));
        gizmos = new TargetGizmos({ radius: 0.035, contactRadius: entry.reach.contact_radius });
        gizmos.setTrailVisible(this.trails);
        root.add(mannequin.group, gizmos.group);
        this.stage.scene.add(root);
      }
      const j = rig.numJoints;
      const pose = new Float32Array(layout.pose.width), home = new Float32Array(layout.control.width);
      unpackBlocks(layout.order.pose, entry.start.pose, 0, pose, 0);
      unpackBlocks(layout.order.targets, entry.home.targets, 0, home, 0);
      return {
        id: `c${i}`, model, layout, rig, entry, group: `${this.prefix}-${gen}-${mid}`, index, yaw: 0, rootPos: Float64Array.of(x, 0, z), rootRot: yawMatrix(0), root, mannequin, skin: null, gizmos, crowd,
        bones: new PoseToBones(rig, layout.pose), pos: new Float32Array(3 * j), rot: new Float32Array(9 * j),
        pose, control: home.slice(), home,
        gating: new Float32Array(Math.max(1, model.experts)), dist: new Float32Array(2), dirty: true, stale: true, error: null,
      };
    });
    this.slots = slots;
    this.indexGroups();
    // The meshes load now and go on after the first drawn pose, or once every model is in
    // (a paused page draws no pose): a mesh's first draw costs a software rasteriser about a
    // second of shader work, which would hold the first pose behind it (docs/runtime.md)
    let modelsIn!: () => void;
    const later = Promise.race([this.firstPose, new Promise<void>((r) => (modelsIn = r))]);
    const skins = grid ? [] : slots.filter((s) => s.entry.mesh && fileSource(s.rig)).map((s) => this.loadSkin(s, gen, later));
    try {
      // every request goes out now, not each after the reply before it: the worker handles them
      // in order (the models fetched in parallel, each group added once its model is in), and a
      // reply would wait for this thread, whose next render (the new characters' first draw)
      // takes a software rasteriser a few hundred ms
      const preloaded = this.client.request({ type: 'preload', models: [...byModel.keys()] });
      pageMark('request');
      const added = [...byModel].map(([mid, count]) => {
        const group = `${this.prefix}-${gen}-${mid}`;
        return this.client.request({ type: 'addGroup', group, model: mid, count }).then(() => null, (e) => ({ group, e }));
      });
      const failedPreload = await preloaded.then(() => null, (e) => e as Error);
      for (const a of added) {
        const failed = await a;
        if (!failed) continue;
        // this model's characters leave the stage; the others load on
        const message = String((failed.e as Error).message ?? failed.e);
        for (const s of this.slots.filter((x) => x.group === failed.group)) {
          this.remove(s);
          this.emit('error', { message, id: s.id });
        }
      }
      if (failedPreload) throw failedPreload;
    } finally {
      modelsIn(); // a failed preload too: the meshes do not wait for a pose that may not come
    }
    await Promise.all(skins);
    if (this.autoplayOn) await this.autoplay(true);
    // a crowd casts no shadows (CrowdMannequins): the ground then skips its shadow lookups too
    this.stage.sun.castShadow = !grid;
    if (grid && spots.length) this.frameGrid(spots);
    else if (this.slots.length) this.stage.frame(this.slots.map((s) => s.root), this.slots.length === 1 ? 1.7 : 1.3); // room for the reach and the panels
    this.fitFog(grid);
    return this.characters();
  }

  /**
   * Load a character's own skinned mesh (its rig entry's mesh, beside the models) and put it
   * on the stage in place of its mannequin (per body). A mesh that fails to load leaves the
   * mannequin, with a notice; the character runs on either way.
   */
  private async loadSkin(s: Slot, gen: number, after: Promise<void>): Promise<void> {
    const url = new URL(s.entry.mesh!.file, this.options.modelsUrl).href;
    try {
      const loaded = await loadSkin(url);
      await after;
      if (gen !== this.generation || !this.slots.includes(s)) return; // replaced meanwhile
      s.skin = new SkinnedCharacter(s.rig, loaded);
      s.root.add(s.skin.group);
      this.showBody(s);
    } catch (e) {
      this.emit('notice', { message: `${s.model.rig}: its mesh did not load, drawing its mannequin (${String((e as Error).message ?? e)})` });
      if (gen === this.generation && this.slots.includes(s)) this.showBody(s);
    }
  }

  private showBody(s: Slot): void {
    const mesh = this.bodyKind === 'mesh' && s.skin !== null;
    if (s.skin) s.skin.visible = mesh;
    if (s.mannequin) s.mannequin.visible = !mesh;
    s.dirty = true;
    this.stage.invalidate();
  }

  /** What draws the characters whose rig has its own mesh: that mesh or the mannequin. */
  get body(): Body {
    return this.bodyKind;
  }

  setBody(body: Body): void {
    if (!BODIES.includes(body)) throw new Error(`body must be one of ${BODIES.join(', ')}, not ${JSON.stringify(body)}`);
    this.bodyKind = body;
    for (const s of this.slots) this.showBody(s);
  }

  /**
   * World positions of the bones of a character's own mesh that its hand joints hold, [left,
   * right] (the file's bones as drawn), or null when it draws no mesh.
   */
  meshHands(id: string): [Vec3, Vec3] | null {
    const s = this.bonesOf(this.slot(id));
    if (!s.skin || !s.skin.visible) return null;
    if (s.dirty) { // drawn at the next frame: pose the bones now, as that frame will
      s.skin.update(s.pos, s.rot);
    }
    const out: Vec3[] = [];
    for (const j of s.entry.key.slice(0, 2)) {
      if (!s.skin.jointWorld(j, _v)) return null;
      out.push([_v.x, _v.y, _v.z]);
    }
    return [out[0], out[1]];
  }

  /** The camera above and in front of a grid of characters, all of it in view. */
  private frameGrid(spots: [number, number][]): void {
    const box = new Box3();
    for (const [x, z] of spots) box.expandByPoint(_v.set(x, 0, z));
    box.expandByVector(_v.set(0.8, 0, 0.8)); // reach room
    box.max.y = 1.9;
    const { camera, controls } = this.stage;
    box.getCenter(controls.target);
    camera.position.copy(controls.target).add(_v.set(0, 0.55, 1)); // looking down about 30 degrees
    this.stage.frame(box, 1.05);
  }

  /** Fog starts beyond what the camera frames (a crowd is framed from further away). */
  private fitFog(grid: boolean): void {
    const fog = this.stage.scene.fog;
    if (!(fog instanceof Fog)) return;
    const d = grid ? this.stage.camera.position.distanceTo(this.stage.controls.target) : 0;
    fog.near = Math.max(FOG[0], 1.2 * d);
    fog.far = Math.max(FOG[1], 3 * d);
  }

  /** A character off the stage and out of the list. */
  private remove(s: Slot): void {
    if (this.dragSlot === s) {
      this.dragDetach?.();
      this.dragDetach = this.dragSlot = null;
    }
    this.stage.scene.remove(s.root);
    this.stage.invalidate();
    s.mannequin?.dispose();
    s.skin?.dispose();
    s.gizmos?.dispose();
    s.crowd?.body.hide(s.crowd.k);
    this.slots = this.slots.filter((x) => x !== s);
    this.indexGroups();
  }

  /** byGroup from the slots (when they change; onFrame reads it every frame). */
  private indexGroups(): void {
    this.byGroup.clear();
    for (const s of this.slots) {
      let g = this.byGroup.get(s.group);
      if (!g) this.byGroup.set(s.group, (g = { slots: [], layout: null }));
      g.slots[s.index] = s;
    }
  }

  /** A worker error: one group's (its characters are marked, and named in the event) or everyone's. */
  private onError(m: ErrorMessage): void {
    if (m.group === undefined) {
      this.emit('error', { message: m.message });
      return;
    }
    for (const s of this.slots) {
      if (s.group !== m.group) continue;
      s.error = m.message;
      this.emit('error', { message: m.message, id: s.id });
    }
  }

  private async clear(): Promise<void> {
    const groups = new Set(this.slots.map((s) => s.group));
    for (const s of [...this.slots]) this.remove(s);
    for (const c of this.crowds.values()) c.body.dispose();
    this.crowds.clear();
    for (const g of groups) await this.client.request({ type: 'removeGroup', group: g });
  }

  characters(): Character[] {
    return this.slots.map((s) => ({ id: s.id, rig: s.model.rig, model: s.model.id, ...(s.error ? { error: s.error } : {}) }));
  }

  private slot(id: string): Slot {
    const s = this.slots.find((x) => x.id === id);
    if (!s) throw new Error(`unknown character ${JSON.stringify(id)}; characters are ${this.slots.map((x) => x.id).join(', ')}`);
    return s;
  }

  slotInfo(id: string) {
    const s = this.slot(id);
    return { model: s.model, entry: s.entry, gating: s.gating, dist: s.dist };
  }

  // ---- world <-> root space (the placement is the character's root frame) -------------------
  private toRoot(s: Slot, p: ArrayLike<number>): Vec3 {
    toRootSpace(p, null, 1, s.rootPos, s.rootRot, _p3, null);
    return [_p3[0], _p3[1], _p3[2]];
  }

  /** The point at p[o..o+3], root space -> world. */
  private toWorld(s: Slot, p: Float32Array | number[], o = 0): Vec3 {
    fromRootSpace(o ? (p as Float32Array).subarray(o, o + 3) : p, null, 1, s.rootPos, s.rootRot, _p3, null);
    return [_p3[0], _p3[1], _p3[2]];
  }

  // ---- the public API -----------------------------------------------------------------------
  async setTarget(id: string, hand: HandName, p: Vec3 | null): Promise<void> {
    const s = this.slot(id);
    if (hand !== 'left' && hand !== 'right') throw new Error(`hand must be "left" or "right", not ${JSON.stringify(hand)}`);
    const bad = () => new Error(`target must be [x, y, z] in metres, within ${MAX_TARGET_M} m of character ${id} on each axis, or null; not ${String(p)}`);
    if (p !== null && !(Array.isArray(p) && p.length === 3 && p.every(Number.isFinite))) throw bad();
    const root = p ? this.toRoot(s, p) : null;
    if (root && !isTarget(root)) throw bad();
    await this.client.request({ type: 'setTarget', group: s.group, index: s.index, hand, position: root });
    // reflect it now (the worker's next frame brings the orientation too)
    const h = hand === 'left' ? 0 : 1, o = s.layout.control.targetPos.start + 3 * h;
    s.control.set(root ?? s.home.subarray(o, o + 3), o);
    s.gizmos?.setTarget(h, s.control, o);
    s.dirty = true; // a crowd's target balls move with the next draw
    this.stage.invalidate();
  }

  /**
   * World positions of the drawn hands: [[x, y, z] left, right], the hand joints of the skeleton
   * the page draws (pose().positions at the hands), not the positions in the model's pose row.
   */
  handPositions(id: string): [Vec3, Vec3] {
    const s = this.bonesOf(this.slot(id));
    const k = s.entry.key;
    return [this.toWorld(s, s.pos, 3 * k[0]), this.toWorld(s, s.pos, 3 * k[1])];
  }

  /** Where the character stands (its root on the ground), world. */
  rootPosition(id: string): Vec3 {
    const p = this.slot(id).root.position;
    return [p.x, p.y, p.z];
  }

  targets(id: string): [Vec3, Vec3] {
    const s = this.slot(id), o = s.layout.control.targetPos.start;
    return [this.toWorld(s, s.control, o), this.toWorld(s, s.control, o + 3)];
  }

  /** The drawn pose: joint names, world positions, and root-space rotations (row-major 3x3). */
  pose(id: string) {
    const s = this.bonesOf(this.slot(id));
    const j = s.rig.numJoints;
    return {
      joints: s.rig.jointNames.slice(),
      positions: Array.from({ length: j }, (_, i) => this.toWorld(s, s.pos, 3 * i)),
      rotations: Array.from({ length: j }, (_, i) => Array.from(s.rot.subarray(9 * i, 9 * i + 9))),
    };
  }

  async stats(): Promise<Stats> {
    return this.client.request({ type: 'stats' });
  }

  get latestStats(): Stats | null {
    return this.lastStats;
  }

  async pause(): Promise<void> {
    await this.client.request({ type: 'play', playing: false });
  }

  async resume(): Promise<void> {
    await this.client.request({ type: 'play', playing: true });
  }

  /** Advance the (paused) simulation exactly n frames; resolves once they are drawn. */
  async step(n = 1): Promise<number> {
    if (!isFrames(n)) throw new Error(`step(n): n must be an integer number of frames in 0..${MAX_STEP} (10 s), not ${n}`);
    const { frame } = await this.client.request({ type: 'step', frames: n });
    if (this.lastFrame < frame) await new Promise<void>((resolve) => this.frameWaiters.push({ frame, resolve }));
    return frame;
  }

  async reset(): Promise<void> {
    for (const s of this.slots) s.gizmos?.clearTrail();
    for (const g of new Set(this.slots.map((s) => s.group))) await this.client.request({ type: 'reset', group: g });
  }

  /** Autoplay for this view's characters (shared worker: other views keep their own). */
  async autoplay(on: boolean, seed?: number): Promise<void> {
    this.autoplayOn = on;
    for (const g of new Set(this.slots.map((s) => s.group))) await this.client.request({ type: 'autoplay', on, seed, group: g });
  }

  async speed(v: number): Promise<void> {
    await this.client.request({ type: 'speed', speed: v });
  }

  backend(b: BackendChoice): Promise<Replies['backend']> {
    return this.client.request({ type: 'backend', backend: b });
  }

  /** Stop (or restart) rendering and simulating this view's characters, e.g. off screen. */
  async hold(held: boolean): Promise<void> {
    if (held) this.stage.stop();
    else this.stage.start();
    for (const g of new Set(this.slots.map((s) => s.group))) await this.client.request({ type: 'hold', group: g, held });
  }

  setTrails(on: boolean): void {
    this.trails = on;
    for (const s of this.slots) {
      s.gizmos?.setTrailVisible(on);
      if (!on) s.gizmos?.clearTrail();
    }
    this.stage.invalidate();
  }

  async dispose(): Promise<void> {
    if (this.disposed) return;
    this.disposed = true;
    for (const off of this.offs) off();
    await this.clear().catch(() => undefined);
    this.stage.dispose();
  }

  // ---- frames from the worker --------------------------------------------------------------
  // Allocates nothing of its own per frame: the group's slots and frame layout are looked up
  // (byGroup), rows copied with plain loops (no subarray views), the waiters compacted in place.
  private onFrame(m: FrameMessage): void {
    for (let k = 0; k < m.groups.length; k++) {
      const g = m.groups[k], mine = this.byGroup.get(g.group);
      if (!mine) continue; // another view's group (shared worker)
      let lay = mine.layout;
      if (!lay || lay.size !== g.data.length) lay = mine.layout = frameLayout(g);
      const d = g.data;
      for (let i = 0; i < mine.slots.length; i++) {
        const s = mine.slots[i];
        if (!s) continue; // a character that left the stage
        copyRow(d, lay.pose + i * g.poseWidth, s.pose, g.poseWidth);
        copyRow(d, lay.control + i * g.controlWidth, s.control, g.controlWidth);
        copyRow(d, lay.gating + i * g.experts, s.gating, g.experts);
        copyRow(d, lay.dist + 2 * i, s.dist, 2);
        s.dirty = s.stale = true;
        if (this.trails) this.pushTrails(s);
      }
    }
    for (let k = 0; k < m.contacts.length; k++) {
      const c = m.contacts[k], s = this.byGroup.get(c.group)?.slots[c.index];
      if (s) this.emit('contact', { id: s.id, hand: c.hand, frame: c.frame });
    }
    this.lastFrame = m.frame;
    this.lastFrameAt = performance.now();
    if (this.firstFrameAt === null) this.firstFrameAt = this.lastFrameAt;
    this.lastStats = m.stats;
    if (this.listeners.get('frame')?.size) this.emit('frame', { frame: m.frame, stats: m.stats });
    const w = this.frameWaiters;
    if (w.length) {
      let kept = 0;
      for (let k = 0; k < w.length; k++) {
        if (w[k].frame <= m.frame) w[k].resolve();
        else w[kept++] = w[k];
      }
      w.length = kept;
    }
  }

  /**
   * pos/rot from the latest pose (forward kinematics with the rig's own bone lengths): what is
   * drawn, and what handPositions and pose report.
   */
  private bonesOf(s: Slot): Slot {
    if (s.stale) s.bones.run(s.pose, 0, s.pos, s.rot);
    s.stale = false;
    return s;
  }

  private draw(s: Slot): void {
    this.bonesOf(s);
    const radius = s.entry.reach.contact_radius, o = s.layout.control.targetPos.start;
    if (s.crowd) {
      const { body, k } = s.crowd, root = s.root.matrix;
      body.setPose(k, s.pos, s.rot, root);
      for (let h = 0 as 0 | 1; h < 2; h = (h + 1) as 0 | 1) body.setTarget(k, h, s.control, o + 3 * h, root, inContact(s.dist[h], radius));
      return;
    }
    if (s.skin?.visible) s.skin.update(s.pos, s.rot);
    else s.mannequin!.update(s.pos, s.rot);
    for (let h = 0 as 0 | 1; h < 2; h = (h + 1) as 0 | 1) {
      s.gizmos!.setTarget(h, s.control, o + 3 * h);
      s.gizmos!.setContact(h, inContact(s.dist[h], radius));
    }
  }

  /** Trails follow the drawn hands at every simulation frame, not every render. */
  private pushTrails(s: Slot): void {
    this.bonesOf(s);
    const k = s.entry.key, g = s.gizmos;
    if (!g) return; // a crowd draws no trails
    for (let h = 0 as 0 | 1; h < 2; h = (h + 1) as 0 | 1) g.pushTrail(h, s.pos, 3 * k[h]);
  }

  // ---- click / tap to place a target ----------------------------------------------------------
  private bindPointer(): void {
    const el = this.stage.renderer.domElement;
    let down: { x: number; y: number; t: number } | null = null;
    const onDown = (e: PointerEvent) => {
      down = { x: e.clientX, y: e.clientY, t: performance.now() };
    };
    const onUp = (e: PointerEvent) => {
      if (!down) return;
      const moved = Math.hypot(e.clientX - down.x, e.clientY - down.y);
      down = null;
      if (moved > 6) return; // a drag orbits the camera
      if (this.slots.some((s) => s.gizmos?.busy)) return; // or moves a target's handles
      void this.placeAt(e.clientX, e.clientY).catch((err) => this.emit('error', { message: String(err.message ?? err) }));
    };
    // a pointer over the canvas may light a drag handle or move a target: draw (on demand)
    const redraw = () => this.stage.invalidate();
    el.addEventListener('pointerdown', onDown);
    el.addEventListener('pointerup', onUp);
    el.addEventListener('pointermove', redraw);
    this.offs.push(() => {
      el.removeEventListener('pointerdown', onDown);
      el.removeEventListener('pointerup', onUp);
      el.removeEventListener('pointermove', redraw);
    });
  }

  /** Place a target where a click at client (x, y) points; returns what was set, or null. */
  async placeAt(clientX: number, clientY: number): Promise<{ id: string; hand: HandName; position: Vec3 } | null> {
    if (!Number.isFinite(clientX) || !Number.isFinite(clientY)) throw new Error(`placeAt(x, y) needs finite client coordinates, not ${clientX}, ${clientY}`);
    if (!this.slots.length) return null;
    const rect = this.stage.renderer.domElement.getBoundingClientRect();
    _ndc.set(((clientX - rect.left) / rect.width) * 2 - 1, -((clientY - rect.top) / rect.height) * 2 + 1);
    _ray.setFromCamera(_ndc, this.stage.camera);
    const places = this.slots.map((s) => ({ position: s.root.position, yaw: s.yaw }));
    const i = nearestCharacter(_ray.ray.origin, _ray.ray.direction, places);
    if (i < 0) return null;
    const s = this.slots[i];
    const pick = pickTarget(_ray.ray.origin, _ray.ray.direction, places[i], s.entry.reach, this.hand);
    if (!pick) return null;
    const world = this.toWorld(s, pick.point);
    await this.setTarget(s.id, pick.hand, world);
    if (this.linkTargets) {
      for (const o of this.slots) if (o !== s) await this.setTarget(o.id, pick.hand, this.toWorld(o, pick.point));
    }
    this.dragHandles(s, pick.hand);
    return { id: s.id, hand: pick.hand, position: world };
  }

  /** TransformControls on the target just placed, so it can be dragged (one character at a time). */
  private dragHandles(s: Slot, hand: HandName): void {
    const gizmos = s.gizmos;
    if (!gizmos) return; // a crowd's targets have no handles
    if (this.dragSlot !== s) {
      this.dragDetach?.();
      this.dragSlot = s;
      this.dragDetach = gizmos.attachDrag(this.stage.camera, this.stage.renderer.domElement, this.stage.controls,
        (h, p) => {
          void this.setTarget(s.id, h === 0 ? 'left' : 'right', this.toWorld(s, [p.x, p.y, p.z]))
            .catch((err) => this.emit('error', { message: String(err.message ?? err) }));
        });
    }
    gizmos.select(hand === 'left' ? 0 : 1);
  }

  /** Client (x, y) of a world point: for tests and tutorials. */
  screenOf(p: Vec3): [number, number] {
    _v.set(p[0], p[1], p[2]).project(this.stage.camera);
    const rect = this.stage.renderer.domElement.getBoundingClientRect();
    return [rect.left + ((_v.x + 1) / 2) * rect.width, rect.top + ((1 - _v.y) / 2) * rect.height];
  }
}

export { HANDS };
