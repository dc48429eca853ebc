/**
 * Reach-target gizmos for one character, all in its root space (add `group` under the
 * character's placement group): per hand a glowing ball with a ring, a thin stem down to the
 * ground and a ground marker (to read its height), a contact highlight, an optional fading
 * hand-path trail, and dragging through TransformControls.
 *
 * Hands are 0 = left (#4fa3ff), 1 = right (#ff8a3d), the order of rig.keyJoints.
 */
import {
  AdditiveBlending, BufferAttribute, BufferGeometry, Color, type ColorRepresentation,
  type Camera, CircleGeometry, DoubleSide, Group, Line, LineBasicMaterial, Mesh,
  MeshBasicMaterial, MeshStandardMaterial, NormalBlending, type Object3D, Raycaster, RingGeometry,
  ShaderMaterial, SphereGeometry, TorusGeometry, Vector2, Vector3,
} from 'three';
import type { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { TransformControls } from 'three/addons/controls/TransformControls.js';
import { inContact } from '../core/autoplay';

export type Hand = 0 | 1;
export const HAND_COLORS: readonly [string, string] = ['#4fa3ff', '#ff8a3d'];
/** Points kept per trail. */
export const TRAIL_LENGTH = 180;

export interface TargetGizmoOptions {
  /** ball radius (m) */
  radius?: number;
  /** the rig's reach.contact_radius (m, from the manifest): what updateContact tests against */
  contactRadius?: number;
  colors?: readonly [ColorRepresentation, ColorRepresentation];
  trailLength?: number;
}

/** Called during a drag with the target's new root-space position (a scratch vector: copy it). */
export type DragCallback = (hand: Hand, rootSpacePoint: Vector3) => void;

const TRAIL_VERTEX = /* glsl */ `
  attribute float stamp;
  uniform float head;
  uniform float span;
  varying float vAlpha;
  void main() {
    vAlpha = clamp(1.0 - (head - stamp) / span, 0.0, 1.0);
    gl_Position = projectionMatrix * modelViewMatrix * vec4(position, 1.0);
  }`;
const TRAIL_FRAGMENT = /* glsl */ `
  uniform vec3 color;
  uniform float opacity;
  varying float vAlpha;
  void main() {
    gl_FragColor = vec4(color, opacity * vAlpha * vAlpha);
    #include <colorspace_fragment>
  }`;

/**
 * One hand's trail: a Line over a ring buffer of N points stored twice (2N slots). Point n goes
 * to slots n % N and n % N + N, so the newest N points, oldest first, are always the
 * contiguous slots [n % N + 1, n % N + N]: one draw range, no copying, no reordering.
 * `stamp` holds each point's push count; the shader fades by age (head - stamp) / N.
 */
class Trail {
  readonly line: Line;
  private readonly pos: Float32Array; // [2N*3]
  private readonly stamp: Float32Array; // [2N]
  private readonly geo = new BufferGeometry();
  private readonly mat: ShaderMaterial;
  private n = 0;

  constructor(readonly size: number, color: Color) {
    this.pos = new Float32Array(2 * size * 3);
    this.stamp = new Float32Array(2 * size);
    this.geo.setAttribute('position', new BufferAttribute(this.pos, 3));
    this.geo.setAttribute('stamp', new BufferAttribute(this.stamp, 1));
    this.geo.setDrawRange(0, 0);
    this.mat = new ShaderMaterial({
      uniforms: {
        head: { value: 0 }, span: { value: size }, color: { value: color }, opacity: { value: 0.9 },
      },
      vertexShader: TRAIL_VERTEX, fragmentShader: TRAIL_FRAGMENT,
      transparent: true, depthWrite: false,
    });
    this.line = new Line(this.geo, this.mat);
    this.line.frustumCulled = false; // the bounds change every push
    this.line.renderOrder = 2;
  }

  push(p: ArrayLike<number>, o = 0): void {
    const N = this.size, w = this.n % N;
    for (let k = 0, s = w; k < 2; k++, s += N) { // slots w and w + N
      this.pos[3 * s] = p[o];
      this.pos[3 * s + 1] = p[o + 1];
      this.pos[3 * s + 2] = p[o + 2];
      this.stamp[s] = this.n;
    }
    this.n++;
    if (this.n <= N) this.geo.setDrawRange(0, this.n);
    else this.geo.setDrawRange(w + 1, N);
    this.mat.uniforms.head.value = this.n - 1;
    this.geo.attributes.position.needsUpdate = true;
    this.geo.attributes.stamp.needsUpdate = true;
  }

  /** Points held, oldest first, as [x, y, z] (for tests and tools; allocates). */
  points(): number[][] {
    const { start, count } = this.geo.drawRange;
    const out: number[][] = [];
    for (let i = start; i < start + count; i++) out.push([this.pos[3 * i], this.pos[3 * i + 1], this.pos[3 * i + 2]]);
    return out;
  }

  clear(): void {
    this.n = 0;
    this.geo.setDrawRange(0, 0);
  }

  dispose(): void {
    this.geo.dispose();
    this.mat.dispose();
  }
}

interface Gizmo {
  readonly root: Group; // at the target; moved by setTarget and by dragging
  readonly ball: Mesh;
  readonly ring: Mesh;
  readonly stem: Line; // unit line (0,0,0) -> (0,-1,0), scaled to the target's height
  readonly marker: Mesh; // on the ground below the target
  readonly ballMat: MeshStandardMaterial;
  readonly ringMat: MeshBasicMaterial;
  readonly trail: Trail;
  contact: boolean;
}

const _p = new Vector3();
const _ndc = new Vector2();
const _ray = new Raycaster();

export class TargetGizmos {
  /** add under the character's placement group: everything here is in root space */
  readonly group = new Group();
  private readonly gizmos: readonly [Gizmo, Gizmo];
  private readonly trails = new Group();
  private readonly shared: { dispose(): void }[] = [];
  private drag: {
    controls: TransformControls; helper: Object3D; detach: () => void; hand: Hand;
  } | null = null;
  private readonly contactRadius: number | undefined;

  constructor(options: TargetGizmoOptions = {}) {
    const radius = options.radius ?? 0.035;
    this.contactRadius = options.contactRadius;
    const colors = options.colors ?? HAND_COLORS;
    const N = options.trailLength ?? TRAIL_LENGTH;
    this.group.name = 'targets';
    this.trails.name = 'trails';
    this.trails.visible = false;
    this.group.add(this.trails);

    const ballGeo = new SphereGeometry(radius, 24, 16);
    const ringGeo = new TorusGeometry(radius * 1.9, radius * 0.14, 8, 48);
    ringGeo.rotateX(Math.PI / 2); // flat, around the vertical
    const markerGeo = new RingGeometry(radius * 0.9, radius * 1.5, 32);
    markerGeo.rotateX(-Math.PI / 2);
    const dotGeo = new CircleGeometry(radius * 0.45, 20);
    dotGeo.rotateX(-Math.PI / 2);
    const stemGeo = new BufferGeometry();
    stemGeo.setAttribute('position', new BufferAttribute(new Float32Array([0, 0, 0, 0, -1, 0]), 3));
    this.shared.push(ballGeo, ringGeo, markerGeo, dotGeo, stemGeo);

    const make = (hand: Hand): Gizmo => {
      const color = new Color(colors[hand]);
      const ballMat = new MeshStandardMaterial({
        color, emissive: color, emissiveIntensity: 0.45, roughness: 0.35, metalness: 0,
      });
      const ringMat = new MeshBasicMaterial({ color, transparent: true, opacity: 0.85 });
      const stemMat = new LineBasicMaterial({ color, transparent: true, opacity: 0.45 });
      const markerMat = new MeshBasicMaterial({
        color, transparent: true, opacity: 0.55, depthWrite: false, side: DoubleSide,
      });
      this.shared.push(ballMat, ringMat, stemMat, markerMat);
      const root = new Group();
      root.name = hand === 0 ? 'left_target' : 'right_target';
      const ball = new Mesh(ballGeo, ballMat);
      ball.userData.hand = hand;
      const ring = new Mesh(ringGeo, ringMat);
      const stem = new Line(stemGeo, stemMat);
      const marker = new Mesh(markerGeo, markerMat);
      marker.add(new Mesh(dotGeo, markerMat));
      marker.renderOrder = 1;
      root.add(ball, ring, stem, marker);
      this.group.add(root);
      const trail = new Trail(N, color.clone());
      this.trails.add(trail.line);
      const g: Gizmo = { root, ball, ring, stem, marker, ballMat, ringMat, trail, contact: false };
      return g;
    };
    this.gizmos = [make(0), make(1)];
    this.setTarget(0, [0.3, 1.2, 0.4]);
    this.setTarget(1, [-0.3, 1.2, 0.4]);
  }

  /** Move a target to p[o..o+3] (root space). */
  setTarget(hand: Hand, p: ArrayLike<number>, o = 0): void {
    this.gizmos[hand].root.position.fromArray(p, o);
    this.layout(hand);
  }

  /** The target's root-space position, into `out`. */
  getTarget(hand: Hand, out: Vector3): Vector3 {
    return out.copy(this.gizmos[hand].root.position);
  }

  /** The target's root object (ball, ring, stem, marker), e.g. for raycasting or visibility. */
  object(hand: Hand): Group {
    return this.gizmos[hand].root;
  }

  setVisible(hand: Hand, visible: boolean): void {
    this.gizmos[hand].root.visible = visible;
  }

  /** Highlight a target whose hand has reached it (glow; the ring pulses in update()). */
  setContact(hand: Hand, contact: boolean): void {
    const g = this.gizmos[hand];
    if (g.contact === contact) return;
    g.contact = contact;
    g.ballMat.emissiveIntensity = contact ? 1.6 : 0.45;
    g.ringMat.opacity = contact ? 1 : 0.85;
    g.ringMat.blending = contact ? AdditiveBlending : NormalBlending;
    g.ringMat.needsUpdate = true;
    if (!contact) g.ring.scale.setScalar(1);
  }

  isContact(hand: Hand): boolean {
    return this.gizmos[hand].contact;
  }

  /**
   * Contact from a hand position (root space): within the contactRadius option of the target
   * (inContact). Sets the highlight and returns it.
   */
  updateContact(hand: Hand, handPos: ArrayLike<number>): boolean {
    if (this.contactRadius === undefined) throw new Error('TargetGizmos: updateContact needs the contactRadius option');
    const on = inContact(_p.fromArray(handPos).distanceTo(this.gizmos[hand].root.position), this.contactRadius);
    this.setContact(hand, on);
    return on;
  }

  /** Per-frame animation (time in seconds): contact rings pulse, idle rings turn slowly. */
  update(time: number): void {
    for (let h = 0; h < 2; h++) {
      const g = this.gizmos[h];
      g.ring.rotation.y = time * 0.6;
      if (g.contact) g.ring.scale.setScalar(1.15 + 0.2 * Math.sin(time * 9));
    }
  }

  /** Append a hand position (root space, p[o..o+3]) to that hand's trail. */
  pushTrail(hand: Hand, p: ArrayLike<number>, o = 0): void {
    this.gizmos[hand].trail.push(p, o);
  }

  /** The trail's points, oldest first (allocates; for tests and tools). */
  trailPoints(hand: Hand): number[][] {
    return this.gizmos[hand].trail.points();
  }

  clearTrail(hand?: Hand): void {
    for (const h of hand === undefined ? [0, 1] as const : [hand]) this.gizmos[h].trail.clear();
  }

  setTrailVisible(visible: boolean): void {
    this.trails.visible = visible;
  }

  get trailVisible(): boolean {
    return this.trails.visible;
  }

  /** True while a target is dragged or the pointer is over a drag handle: not a click-to-target. */
  get busy(): boolean {
    const c = this.drag?.controls;
    return !!c && (c.dragging || c.axis !== null);
  }

  /** Which hand's target the drag handles are on. */
  get selected(): Hand | null {
    return this.drag ? this.drag.hand : null;
  }

  /**
   * Drag targets with TransformControls (translate). The handles sit on one target at a time:
   * `select(hand)`, or press on the other target's ball. Orbiting is off while dragging.
   * The gizmos must already be in the scene (the helper goes on the scene root) unless
   * `sceneRoot` is given. Returns a function that detaches it all (dispose() does too).
   */
  attachDrag(
    camera: Camera, domElement: HTMLElement, orbit: OrbitControls | null, onMove: DragCallback,
    sceneRoot?: Object3D,
  ): () => void {
    this.drag?.detach();
    let root: Object3D = sceneRoot ?? this.group;
    while (!sceneRoot && root.parent) root = root.parent;
    const controls = new TransformControls(camera, domElement);
    controls.setMode('translate');
    controls.setSpace('world');
    controls.setSize(0.7);
    const helper = controls.getHelper();
    root.add(helper);

    const onDragging = (e: { value: unknown }) => {
      if (orbit) orbit.enabled = !e.value;
    };
    const onChange = () => {
      const hand = this.drag?.hand ?? 0;
      this.layout(hand);
      onMove(hand, _p.copy(this.gizmos[hand].root.position));
    };
    const balls = [this.gizmos[0].ball, this.gizmos[1].ball];
    const onPointerDown = (e: PointerEvent) => {
      if (controls.dragging || controls.axis !== null || !this.drag) return;
      const rect = domElement.getBoundingClientRect();
      _ndc.set(((e.clientX - rect.left) / rect.width) * 2 - 1, -((e.clientY - rect.top) / rect.height) * 2 + 1);
      _ray.setFromCamera(_ndc, camera);
      const hit = _ray.intersectObjects(balls, false)[0];
      if (hit) this.select(hit.object.userData.hand as Hand);
    };
    controls.addEventListener('dragging-changed', onDragging);
    controls.addEventListener('objectChange', onChange);
    domElement.addEventListener('pointerdown', onPointerDown);

    const detach = () => {
      if (this.drag?.controls !== controls) return;
      domElement.removeEventListener('pointerdown', onPointerDown);
      controls.removeEventListener('dragging-changed', onDragging);
      controls.removeEventListener('objectChange', onChange);
      controls.detach();
      controls.dispose();
      helper.removeFromParent();
      if (orbit) orbit.enabled = true;
      this.drag = null;
    };
    this.drag = { controls, helper, detach, hand: 0 };
    this.select(0);
    return detach;
  }

  /** Put the drag handles on a hand's target. */
  select(hand: Hand): void {
    if (!this.drag) return;
    this.drag.hand = hand;
    this.drag.controls.attach(this.gizmos[hand].root);
  }

  dispose(): void {
    this.drag?.detach();
    for (const g of this.gizmos) g.trail.dispose();
    for (const s of this.shared) s.dispose();
    this.group.removeFromParent();
    this.group.clear();
  }

  /** Stem and ground marker follow the target's height (root-space ground is y = 0). */
  private layout(hand: Hand): void {
    const g = this.gizmos[hand];
    const y = g.root.position.y;
    g.stem.scale.y = Math.max(y, 1e-4);
    g.stem.visible = y > 0.02;
    g.marker.position.y = -y + 0.002;
  }
}
