/**
 * The stage: renderer, camera, orbit controls, a soft studio backdrop, a shadowed ground with
 * a faint grid, and the render loop. Knows nothing about rigs or models.
 *
 * Characters stand on the ground (y = 0) in a row along X, `placements(n, spacing)` apart;
 * the shadow camera covers up to 5 characters 1.6 m apart (x in [-3.2, 3.2]) with reach room.
 *
 * Rendering on demand (StageOptions.renderOnDemand): the loop still runs every animation
 * frame (callbacks, orbit damping), but draws only when something asked for it (invalidate():
 * a new pose, a moved target), the camera moved, or the canvas was resized; a paused, untouched
 * page draws nothing.
 */
import {
  ACESFilmicToneMapping, BackSide, Box3, Color, DirectionalLight, Fog, HemisphereLight, Matrix4,
  Mesh, MeshStandardMaterial, type Object3D, PCFShadowMap, PerspectiveCamera, PlaneGeometry,
  Scene, ShaderMaterial, SphereGeometry, SRGBColorSpace, Vector3, WebGLRenderer,
} from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

export type FrameCallback = (dt: number, time: number) => void;

export interface Stage {
  readonly renderer: WebGLRenderer;
  readonly scene: Scene;
  readonly camera: PerspectiveCamera;
  readonly controls: OrbitControls;
  /** the ground plane (y = 0), receiving shadows; its material draws the grid */
  readonly ground: Mesh;
  /** grid line strength, 0 (off) .. 1; default 0.22 */
  gridOpacity: number;
  readonly hemi: HemisphereLight;
  readonly sun: DirectionalLight;
  readonly fill: DirectionalLight;
  /**
   * Aim the camera at objects (their world bounding box) or a box, keeping the current
   * viewing direction, at the distance where the box's corners fit the view, widened by
   * `margin` (default 1.15).
   */
  frame(targets: readonly Object3D[] | Box3, margin?: number): void;
  /** Register a per-frame callback (dt and time in seconds); returns its remover. Callbacks run
   * every animation frame, after the orbit controls' update, before the frame is drawn (if it is). */
  onFrame(cb: FrameCallback): () => void;
  /** Draw at the next animation frame (renderOnDemand; otherwise every frame is drawn anyway). */
  invalidate(): void;
  /** Whether this animation frame will be drawn (read it in an onFrame callback). */
  readonly willRender: boolean;
  /** frames drawn so far */
  readonly rendered: number;
  start(): void;
  stop(): void;
  /** Render one frame now (callbacks not run). */
  render(): void;
  /** the drawing quality in use (StageOptions.quality; 'auto' resolved) */
  readonly quality: Quality;
  /** Match the canvas to the container (also called by the ResizeObserver). */
  resize(): void;
  dispose(): void;
}

export interface StageOptions {
  /** sky colour at the zenith */
  top?: string;
  /** backdrop, fog and ground colour at the horizon */
  horizon?: string;
  ground?: string;
  pixelRatio?: number;
  /** keep the drawing buffer for screenshots (default false) */
  preserveDrawingBuffer?: boolean;
  /** draw only when invalidated, the camera moved or the canvas resized (default false: every frame) */
  renderOnDemand?: boolean;
  /** 'full' (MSAA, a 2048² shadow map, up to 2x pixels), 'light' (no MSAA, 1024², 1x), or
   * 'auto' (the default): light where WebGL is a software rasteriser, full otherwise */
  quality?: Quality | 'auto';
}

export type Quality = 'full' | 'light';

/**
 * Whether this browser's WebGL is a software rasteriser (SwiftShader, llvmpipe, WARP), from a
 * throwaway context's renderer string. There a frame costs hundreds of milliseconds of CPU,
 * most of it multisampling and the shadow map (1280 x 720: 1.5 frames/s full, 2.0 light), and
 * the first pose waits behind those frames; a GPU draws either in a millisecond. The probe is
 * cheap once the GPU process is up (the real context's start-up is paid by either).
 */
export function softwareGL(): boolean {
  const gl = document.createElement('canvas').getContext('webgl2');
  if (!gl) return false;
  const info = gl.getExtension('WEBGL_debug_renderer_info');
  const name = String(gl.getParameter(info ? info.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
  gl.getExtension('WEBGL_lose_context')?.loseContext();
  return softwareRenderer(name);
}

/** Whether a WebGL renderer string (UNMASKED_RENDERER_WEBGL) names a software rasteriser. */
export function softwareRenderer(name: string): boolean {
  return /swiftshader|llvmpipe|softpipe|software|basic render|\bwarp\b/i.test(name);
}

let softwareKnown: boolean | null = null; // probed once per page

/** x offsets of n characters `spacing` apart, centred on 0 (e.g. 3, 1.6 -> [-1.6, 0, 1.6]). */
export function placements(n: number, spacing = 1.6): number[] {
  return Array.from({ length: n }, (_, i) => (i - (n - 1) / 2) * spacing);
}

/**
 * [x, z] of n characters on a grid `spacing` apart, centred on the origin: ceil(sqrt(n))
 * columns along X, rows along Z, filled row by row from the back (-Z) to the front.
 */
export function gridPlacements(n: number, spacing = 1.6): [number, number][] {
  const cols = Math.max(1, Math.ceil(Math.sqrt(n))), rows = Math.ceil(n / cols);
  return Array.from({ length: n }, (_, i) => {
    const r = Math.floor(i / cols), c = i % cols;
    return [(c - (cols - 1) / 2) * spacing, (r - (rows - 1) / 2) * spacing] as [number, number];
  });
}

const SKY_VERTEX = /* glsl */ `
  varying vec3 vDir;
  void main() {
    vDir = normalize((modelMatrix * vec4(position, 0.0)).xyz);
    vec4 p = projectionMatrix * viewMatrix * vec4((modelMatrix * vec4(position, 1.0)).xyz, 1.0);
    gl_Position = p.xyww; // on the far plane
  }`;
const SKY_FRAGMENT = /* glsl */ `
  uniform vec3 top;
  uniform vec3 horizon;
  varying vec3 vDir;
  void main() {
    float h = smoothstep(-0.02, 0.55, vDir.y);
    gl_FragColor = vec4(mix(horizon, top, h), 1.0);
    #include <colorspace_fragment>
  }`;

/** Grid lines in the ground's own shading, so they take its light, shadow and fog. */
export interface GridUniforms {
  gridColor: { value: Color };
  gridOpacity: { value: number };
  /** minor cell size (m); every 5th line is a major line */
  gridCell: { value: number };
  /** lines fade out between these distances (m) from the origin */
  gridFade: { value: [number, number] };
}

/**
 * Ground material: MeshStandardMaterial plus an anti-aliased grid (line width from fwidth, so
 * lines stay ~1 px at any distance and fade where cells shrink below a few pixels, which is
 * where a GridHelper shimmers into moire bands).
 */
function groundMaterial(color: Color, uniforms: GridUniforms): MeshStandardMaterial {
  const mat = new MeshStandardMaterial({ color, roughness: 1, metalness: 0 });
  mat.onBeforeCompile = (shader) => {
    Object.assign(shader.uniforms, uniforms);
    shader.vertexShader = shader.vertexShader
      .replace('#include <common>', '#include <common>\nvarying vec3 vGridPos;')
      .replace('#include <begin_vertex>', '#include <begin_vertex>\nvGridPos = (modelMatrix * vec4(transformed, 1.0)).xyz;');
    shader.fragmentShader = shader.fragmentShader
      .replace('#include <common>', `#include <common>
        varying vec3 vGridPos;
        uniform vec3 gridColor;
        uniform float gridOpacity;
        uniform float gridCell;
        uniform vec2 gridFade;
        float gridLines(vec2 p, float cell) {
          vec2 g = p / cell;
          vec2 w = fwidth(g);
          vec2 d = abs(fract(g - 0.5) - 0.5) / max(w, 1e-4);
          float line = 1.0 - min(min(d.x, d.y), 1.0);
          return line * (1.0 - smoothstep(0.15, 0.45, max(w.x, w.y))); // too dense: fade
        }`)
      .replace('#include <color_fragment>', `#include <color_fragment>
        float gridA = max(0.55 * gridLines(vGridPos.xz, gridCell), gridLines(vGridPos.xz, 5.0 * gridCell));
        gridA *= gridOpacity * (1.0 - smoothstep(gridFade.x, gridFade.y, length(vGridPos.xz)));
        diffuseColor.rgb = mix(diffuseColor.rgb, gridColor, gridA);`);
  };
  return mat;
}

const _box = new Box3();
const _centre = new Vector3();
const _dir = new Vector3();
const _corner = new Vector3();
const _view = new Matrix4();

export function createStage(container: HTMLElement, options: StageOptions = {}): Stage {
  const top = new Color(options.top ?? '#c9d3df');
  const horizon = new Color(options.horizon ?? '#eceae5');
  const groundColour = new Color(options.ground ?? '#e4e2dc');

  const wanted = options.quality ?? 'auto';
  const quality: Quality = wanted !== 'auto' ? wanted : (softwareKnown ??= softwareGL()) ? 'light' : 'full';
  const full = quality === 'full';
  const renderer = new WebGLRenderer({
    antialias: full, preserveDrawingBuffer: options.preserveDrawingBuffer ?? false,
  });
  renderer.setPixelRatio(options.pixelRatio ?? (full ? Math.min(window.devicePixelRatio, 2) : 1));
  renderer.outputColorSpace = SRGBColorSpace;
  renderer.toneMapping = ACESFilmicToneMapping;
  renderer.toneMappingExposure = 1.0;
  renderer.shadowMap.enabled = true;
  renderer.shadowMap.type = PCFShadowMap; // soft via shadow.radius (PCFSoft is gone in r18x)
  renderer.domElement.style.display = 'block';
  container.appendChild(renderer.domElement);

  const scene = new Scene();
  scene.background = horizon;
  scene.fog = new Fog(horizon, 9, 34);

  // backdrop: a gradient dome drawn at the far plane, horizon colour = fog colour (no seam)
  const skyGeo = new SphereGeometry(1, 32, 16);
  const skyMat = new ShaderMaterial({
    uniforms: { top: { value: top }, horizon: { value: horizon } },
    vertexShader: SKY_VERTEX, fragmentShader: SKY_FRAGMENT,
    side: BackSide, depthWrite: false, depthTest: false, fog: false,
    // not tone-mapped: three applies fog after tone mapping, so the fogged far ground shows
    // the horizon colour exactly as given, and so does the dome's horizon
    toneMapped: false,
  });
  const sky = new Mesh(skyGeo, skyMat);
  sky.name = 'sky';
  sky.renderOrder = -1;
  sky.frustumCulled = false;
  scene.add(sky);

  const camera = new PerspectiveCamera(35, 1, 0.05, 200);
  camera.position.set(0, 1.7, 7.5);

  const controls = new OrbitControls(camera, renderer.domElement);
  controls.target.set(0, 1, 0);
  controls.enableDamping = true;
  controls.dampingFactor = 0.08;
  controls.maxPolarAngle = Math.PI * 0.495; // stay above the ground
  controls.minDistance = 0.5;
  controls.maxDistance = 40;
  controls.update();

  const groundGeo = new PlaneGeometry(120, 120);
  groundGeo.rotateX(-Math.PI / 2);
  const gridUniforms: GridUniforms = {
    gridColor: { value: new Color('#8d929b') },
    gridOpacity: { value: 0.22 },
    gridCell: { value: 0.5 },
    gridFade: { value: [6, 16] },
  };
  const groundMat = groundMaterial(groundColour, gridUniforms);
  const ground = new Mesh(groundGeo, groundMat);
  ground.name = 'ground';
  ground.receiveShadow = true;
  scene.add(ground);

  const hemi = new HemisphereLight('#f4f6fb', '#a9a397', 1.7);
  scene.add(hemi);

  const sun = new DirectionalLight('#fff6ea', 2.6);
  sun.position.set(2, 8, 4);
  sun.target.position.set(0, 0.8, 0);
  sun.castShadow = true;
  sun.shadow.mapSize.setScalar(full ? 2048 : 1024);
  sun.shadow.radius = 6;
  sun.shadow.intensity = 0.85;
  sun.shadow.bias = -0.0004;
  sun.shadow.normalBias = 0.02;
  const sc = sun.shadow.camera; // light-space box around x in [-4.2, 4.2], y in [0, 2.2]
  sc.left = -5.2;
  sc.right = 5.2;
  sc.top = 3.6;
  sc.bottom = -3.2;
  sc.near = 1;
  sc.far = 20;
  sc.updateProjectionMatrix();
  scene.add(sun, sun.target);

  // a cool, shadowless fill from the back-left lifts the shaded side and outlines limbs
  const fill = new DirectionalLight('#dfe8ff', 0.7);
  fill.position.set(-4, 3, -3);
  scene.add(fill);

  const callbacks: FrameCallback[] = [];
  let last = -1;
  const onDemand = options.renderOnDemand ?? false;
  let invalid = true; // draw the first frame
  let rendered = 0;
  const invalidate = () => {
    invalid = true;
  };
  controls.addEventListener('change', invalidate); // orbiting, zooming, damping, frame()

  function render(): void {
    sky.position.copy(camera.position);
    renderer.render(scene, camera);
    rendered++;
  }

  function loop(ms: number): void {
    const t = ms / 1000;
    const dt = last < 0 ? 0 : Math.min(0.1, t - last);
    last = t;
    controls.update(dt); // a moved camera invalidates (its change event)
    if (!onDemand) invalid = true;
    for (let i = 0; i < callbacks.length; i++) callbacks[i](dt, t);
    if (!invalid) return;
    invalid = false;
    render();
  }

  function resize(): void {
    const w = Math.max(1, container.clientWidth), h = Math.max(1, container.clientHeight);
    renderer.setSize(w, h);
    camera.aspect = w / h;
    camera.updateProjectionMatrix();
    invalid = true;
  }
  const observer = new ResizeObserver(resize);
  observer.observe(container);
  resize();

  function frame(targets: readonly Object3D[] | Box3, margin = 1.15): void {
    if (targets instanceof Box3) {
      _box.copy(targets);
    } else {
      _box.makeEmpty();
      for (const o of targets) {
        o.updateWorldMatrix(true, true);
        _box.expandByObject(o, true);
      }
    }
    if (_box.isEmpty()) return;
    _box.getCenter(_centre);
    _dir.subVectors(camera.position, controls.target);
    if (_dir.lengthSq() < 1e-8) _dir.set(0, 0.25, 1);
    _dir.normalize();
    // exact fit for a camera on the ray centre + d * dir looking at the centre: a corner at
    // view-space (x, y, z) (z towards the camera) needs d >= z + |x| / tan(hfov/2), same for y
    _view.lookAt(_dir, _corner.set(0, 0, 0), camera.up).invert(); // world -> view rotation
    const tanV = Math.tan((camera.fov * Math.PI) / 360);
    const tanH = tanV * camera.aspect;
    let dist = 0;
    for (let i = 0; i < 8; i++) {
      _corner.set(
        i & 1 ? _box.max.x : _box.min.x, i & 2 ? _box.max.y : _box.min.y, i & 4 ? _box.max.z : _box.min.z,
      ).sub(_centre).applyMatrix4(_view);
      dist = Math.max(dist, _corner.z + (Math.abs(_corner.x) * margin) / tanH,
        _corner.z + (Math.abs(_corner.y) * margin) / tanV);
    }
    controls.target.copy(_centre);
    camera.position.copy(_centre).addScaledVector(_dir, dist);
    camera.near = Math.max(0.01, dist / 100);
    camera.far = Math.max(200, dist * 10);
    camera.updateProjectionMatrix();
    controls.update();
  }

  return {
    renderer, scene, camera, controls, ground, hemi, sun, fill,
    get gridOpacity() {
      return gridUniforms.gridOpacity.value;
    },
    set gridOpacity(v: number) {
      gridUniforms.gridOpacity.value = v;
    },
    frame,
    invalidate,
    quality,
    get willRender() {
      return invalid;
    },
    get rendered() {
      return rendered;
    },
    onFrame(cb) {
      callbacks.push(cb);
      return () => {
        const i = callbacks.indexOf(cb);
        if (i >= 0) callbacks.splice(i, 1);
      };
    },
    start() {
      last = -1;
      invalid = true;
      renderer.setAnimationLoop(loop);
    },
    stop() {
      renderer.setAnimationLoop(null);
    },
    render,
    resize,
    dispose() {
      renderer.setAnimationLoop(null);
      observer.disconnect();
      controls.removeEventListener('change', invalidate);
      controls.dispose();
      callbacks.length = 0;
      skyGeo.dispose();
      skyMat.dispose();
      groundGeo.dispose();
      groundMat.dispose();
      sun.shadow.dispose();
      renderer.dispose();
      renderer.domElement.remove();
    },
  };
}
