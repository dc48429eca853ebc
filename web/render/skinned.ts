/**
 * A rig's own skinned mesh (the glTF binary it was imported from), posed by the model: the
 * counterpart of Mannequin for rigs whose file maps back onto a glTF (rig.ts FileSource), with
 * the same update(pos, rot) of a root-space pose.
 *
 * Spaces (4x4 matrices acting on column vectors):
 *   file   the glTF scene's own frame; the scene sits under `group` through
 *          T = translate(0, lift, 0) * rotate(axes) * scale(unit), which takes a file position
 *          to the rig's rest position (what the importer did to read the rig).
 *   rig    root space of the pose. A joint's drawn frame is M_j = [G_j | p_j - G_j r_j]: G_j its
 *          drawn rotation (forward kinematics of PoseToBones' local rotations; rest rotations
 *          are identity) and p_j its drawn position, r_j its rest position.
 * A file bone b held by joint j then has the file-space world matrix W_b = T^-1 M_j T B_b, with
 * B_b its bind-pose world matrix (C * inverse(IBM_b), C the mesh-to-file matrix of the skin,
 * as importers._bind_matrices reads the rest), and its local matrix is inverse(W_parent) W_b.
 * Nodes the rig has no joint for (IK and control bones, the armature above the hips, rigid
 * meshes) keep their local transform: they follow their parents.
 *
 * Loading is separate (loadSkin: a GLTFLoader parse per file, cached; each character gets a
 * SkeletonUtils clone). update() allocates nothing: one preallocated matrix per node it moves.
 */
import { type Bone, Group, Matrix4, type Object3D, type SkinnedMesh, type Vector3 } from 'three';
import { GLTFLoader, type GLTF } from 'three/addons/loaders/GLTFLoader.js';
import { clone as cloneSkinned } from 'three/addons/utils/SkeletonUtils.js';
import { fileSource, type FileSource, type Rig } from '../rig';

/** A parsed glTF and its node index -> object table (parser.associations). */
export interface LoadedSkin {
  readonly gltf: GLTF;
  readonly nodes: ReadonlyMap<number, Object3D>;
}

const cache = new Map<string, Promise<LoadedSkin>>();

/** Fetch and parse a .glb once per URL. Rejects with an Error naming the URL. */
export function loadSkin(url: string): Promise<LoadedSkin> {
  let p = cache.get(url);
  if (!p) {
    p = new GLTFLoader().loadAsync(url).then((gltf) => {
      const nodes = new Map<number, Object3D>();
      gltf.scene.traverse((o) => {
        const n = gltf.parser.associations.get(o)?.nodes;
        if (n !== undefined && !nodes.has(n)) nodes.set(n, o);
      });
      return { gltf, nodes };
    }, (e: unknown) => {
      cache.delete(url); // a failed load is tried again next time
      throw new Error(`${url}: not a loadable glTF binary (${String((e as Error)?.message ?? e).split('\n')[0]})`);
    });
    cache.set(url, p);
  }
  return p;
}

// ---- per-frame scratch (module level: update() allocates nothing) ----------------------
const _m = new Matrix4();
const _inv = new Matrix4();
const _local = new Matrix4();

export class SkinnedCharacter {
  /** put it under the character's placement group (root space) */
  readonly group = new Group();
  /** the file's scene, cloned for this character */
  readonly scene: Object3D;
  readonly source: FileSource;
  /** joint -> its object in the cloned scene (null: no node holds it) */
  readonly objects: readonly (Object3D | null)[];
  /** the nodes update() visits, parents first: each is a joint's node or has one below it */
  private readonly order: Object3D[];
  /** per node of order: its joint (-1: none) */
  private readonly jointOf: Int32Array;
  /** per node of order: its parent's index in order (-1: a parent update() does not move) */
  private readonly parentOf: Int32Array;
  /** per node of order: T B_b, its bind-pose world in the rig's rest space */
  private readonly restRig: Matrix4[];
  /** per node of order: its file-space world this frame (W_b), or its rest one if unmoved */
  private readonly world: Matrix4[];
  /** per node of order: the file-space world of a parent update() does not move (static) */
  private readonly parentWorld: Matrix4[];
  private readonly toFile = new Matrix4(); // T^-1
  private readonly rest: Float64Array;

  /**
   * rig: a rig whose fileSource() is not null; skin: its file, loaded. Throws an Error naming
   * the rig when the file lacks a node the rig maps a joint to.
   */
  constructor(readonly rig: Rig, skin: LoadedSkin) {
    const src = fileSource(rig);
    if (!src) throw new Error(`${rig.name}: the rig file has no glTF node mapping (source.nodes)`);
    this.source = src;
    this.group.name = `skin:${rig.name}`;
    // clone, and map the original's nodes onto the copy's by traversal order (the same tree)
    const copy = cloneSkinned(skin.gltf.scene);
    const orig: Object3D[] = [], copies: Object3D[] = [];
    skin.gltf.scene.traverse((o) => orig.push(o));
    copy.traverse((o) => copies.push(o));
    const twin = new Map(orig.map((o, i) => [o, copies[i]]));
    this.scene = copy;
    this.objects = src.nodes.map((n, j) => {
      if (n === null) return null;
      const o = skin.nodes.get(n);
      if (!o) throw new Error(`${rig.name}: joint ${rig.jointNames[j]} maps to node ${n}, which the file's scene does not hold`);
      return twin.get(o)!;
    });

    // the holder: T takes the file's scene into the rig's rest space
    const a = src.axes, holder = new Group();
    holder.matrix.set(a[0], a[1], a[2], 0, a[3], a[4], a[5], src.lift, a[6], a[7], a[8], 0, 0, 0, 0, 1)
      .multiply(_m.makeScale(src.unit, src.unit, src.unit));
    holder.matrix.decompose(holder.position, holder.quaternion, holder.scale);
    holder.add(copy);
    this.group.add(holder);
    this.toFile.copy(holder.matrix).invert();
    copy.updateMatrixWorld(true); // file-space worlds of the rest (node) pose: the copy is at the identity
    for (const o of copies) {
      o.frustumCulled = false; // the posed mesh leaves its rest bounding sphere
      o.castShadow = o.receiveShadow = (o as SkinnedMesh).isMesh === true;
    }

    // the bind pose: C inverse(IBM_b) for skin joints (C from the skin's first root bone, as the
    // importer), a moved parent's bind times the node's local for other nodes
    const bind = new Map<Object3D, Matrix4>();
    const meshes: SkinnedMesh[] = [];
    copy.traverse((o) => { if ((o as SkinnedMesh).isSkinnedMesh) meshes.push(o as SkinnedMesh); });
    for (const mesh of meshes) {
      const { bones, boneInverses } = mesh.skeleton;
      const inSkin = new Set<Object3D>(bones);
      const top = bones.findIndex((b) => !b.parent || !inSkin.has(b.parent));
      if (top < 0) continue;
      const c = new Matrix4().multiplyMatrices(worldIn(bones[top], copy), boneInverses[top]);
      bones.forEach((b: Bone, i) => {
        if (!bind.has(b)) bind.set(b, new Matrix4().copy(boneInverses[i]).invert().premultiply(c));
      });
    }

    // the nodes to visit: every joint's node and its ancestors below the scene, parents first
    const joint = new Map<Object3D, number>();
    this.objects.forEach((o, j) => { if (o) joint.set(o, j); });
    const visit = new Set<Object3D>();
    for (const o of joint.keys()) for (let p: Object3D | null = o; p && p !== copy; p = p.parent) visit.add(p);
    const order: Object3D[] = [];
    copy.traverse((o) => { if (visit.has(o)) order.push(o); }); // traversal visits parents first
    const index = new Map(order.map((o, i) => [o, i]));
    this.order = order;
    this.jointOf = Int32Array.from(order, (o) => joint.get(o) ?? -1);
    this.parentOf = Int32Array.from(order, (o) => (o.parent && index.has(o.parent) ? index.get(o.parent)! : -1));
    const rest: Matrix4[] = [];
    order.forEach((o, i) => {
      const p = this.parentOf[i];
      const b = bind.get(o) ?? (p >= 0 ? new Matrix4().multiplyMatrices(rest[p], o.matrix) : worldIn(o, copy));
      rest.push(b);
    });
    this.restRig = rest.map((b) => new Matrix4().multiplyMatrices(holder.matrix, b));
    this.world = order.map((o) => worldIn(o, copy));
    this.parentWorld = order.map((o) => (o.parent ? worldIn(o.parent, copy) : new Matrix4()));
    this.rest = rig.restPositions();

    // rest pose until the first update()
    const pos = Float32Array.from(this.rest);
    const rot = new Float32Array(rig.numJoints * 9);
    for (let j = 0; j < rig.numJoints; j++) rot[9 * j] = rot[9 * j + 4] = rot[9 * j + 8] = 1;
    this.update(pos, rot);
  }

  /** Pose the file's bones from a root-space pose: pos [J*3], rot [J*9] row-major (Mannequin's). */
  update(pos: ArrayLike<number>, rot: ArrayLike<number>): void {
    const order = this.order, r = this.rest;
    for (let i = 0; i < order.length; i++) {
      const j = this.jointOf[i], p = this.parentOf[i], w = this.world[i];
      if (j < 0) { // not a joint's node: it keeps its local transform under its (moved) parent
        if (p >= 0) w.multiplyMatrices(this.world[p], order[i].matrix);
        continue;
      }
      // M_j = [G_j | p_j - G_j r_j], then W = T^-1 M_j (T B)
      const k = 9 * j, x = r[3 * j], y = r[3 * j + 1], z = r[3 * j + 2];
      _m.set(
        rot[k], rot[k + 1], rot[k + 2], pos[3 * j] - (rot[k] * x + rot[k + 1] * y + rot[k + 2] * z),
        rot[k + 3], rot[k + 4], rot[k + 5], pos[3 * j + 1] - (rot[k + 3] * x + rot[k + 4] * y + rot[k + 5] * z),
        rot[k + 6], rot[k + 7], rot[k + 8], pos[3 * j + 2] - (rot[k + 6] * x + rot[k + 7] * y + rot[k + 8] * z),
        0, 0, 0, 1,
      );
      w.multiplyMatrices(this.toFile, _m).multiply(this.restRig[i]);
      _inv.copy(p >= 0 ? this.world[p] : this.parentWorld[i]).invert();
      _local.multiplyMatrices(_inv, w);
      const o = order[i];
      _local.decompose(o.position, o.quaternion, o.scale);
    }
  }

  /** World position (the page's world) of joint j's node, into out; false if no node holds it. */
  jointWorld(j: number, out: Vector3): boolean {
    const o = this.objects[j];
    if (!o) return false;
    o.updateWorldMatrix(true, false);
    out.setFromMatrixPosition(o.matrixWorld);
    return true;
  }

  set visible(v: boolean) {
    this.group.visible = v;
  }

  get visible(): boolean {
    return this.group.visible;
  }

  /** Detach from the scene. Geometries and materials belong to the cached file (shared by clones). */
  dispose(): void {
    this.group.removeFromParent();
    this.group.clear();
  }
}

/** o's world matrix relative to an ancestor (its matrixWorld if that ancestor sits at the identity). */
function worldIn(o: Object3D, top: Object3D): Matrix4 {
  const m = new Matrix4();
  for (let p: Object3D | null = o; p && p !== top; p = p.parent) m.premultiply(p.matrix);
  return m;
}

