/**
 * Rotations, forward kinematics and root space: the mirror of training/onerig/kinematics.py,
 * with the same names in camelCase and the same conventions.
 *
 * - Matrices are row-major 3x3 in flat arrays (m[3 * row + col]) and act on column vectors;
 *   a joint's rotation's columns are its local x, y, z axes.
 * - 6D rotations are (forward, up) = (column 2, column 1); quaternions are (x, y, z, w), w >= 0.
 * - Every function works on flat typed arrays at an offset and writes into `out` (no
 *   allocation), so the rollout can call them every frame. No DOM, no three.js.
 *
 * Written by hand (not three.js Matrix3/Quaternion): those are single objects with their own
 * conventions (column-major storage, Euler helpers); the parity tests need exactly the Python
 * formulas on strided batches.
 */

export type Arr = Float32Array | Float64Array | number[];

/** (forward, up) 6D at d[o..o+6] -> matrix out[oo..oo+9], Gram-Schmidt keeping forward exact. */
export function sixdToMatrix(d: ArrayLike<number>, o: number, out: Arr, oo = 0): void {
  let fx = d[o], fy = d[o + 1], fz = d[o + 2];
  let n = Math.max(Math.hypot(fx, fy, fz), 1e-12);
  fx /= n; fy /= n; fz /= n;
  const dot = d[o + 3] * fx + d[o + 4] * fy + d[o + 5] * fz;
  let ux = d[o + 3] - dot * fx, uy = d[o + 4] - dot * fy, uz = d[o + 5] - dot * fz;
  n = Math.max(Math.hypot(ux, uy, uz), 1e-12);
  ux /= n; uy /= n; uz /= n;
  // x = up cross forward (right-handed)
  const xx = uy * fz - uz * fy, xy = uz * fx - ux * fz, xz = ux * fy - uy * fx;
  out[oo] = xx; out[oo + 1] = ux; out[oo + 2] = fx;
  out[oo + 3] = xy; out[oo + 4] = uy; out[oo + 5] = fy;
  out[oo + 6] = xz; out[oo + 7] = uz; out[oo + 8] = fz;
}

/** matrix m[o..o+9] -> (forward, up) out[oo..oo+6]. */
export function matrixTo6d(m: ArrayLike<number>, o: number, out: Arr, oo = 0): void {
  out[oo] = m[o + 2]; out[oo + 1] = m[o + 5]; out[oo + 2] = m[o + 8];
  out[oo + 3] = m[o + 1]; out[oo + 4] = m[o + 4]; out[oo + 5] = m[o + 7];
}

/** (x, y, z, w) q[o..o+4] -> matrix out[oo..oo+9] (normalises q). */
export function quatToMatrix(q: ArrayLike<number>, o: number, out: Arr, oo = 0): void {
  const n = Math.hypot(q[o], q[o + 1], q[o + 2], q[o + 3]);
  const x = q[o] / n, y = q[o + 1] / n, z = q[o + 2] / n, w = q[o + 3] / n;
  out[oo] = 1 - 2 * (y * y + z * z); out[oo + 1] = 2 * (x * y - z * w); out[oo + 2] = 2 * (x * z + y * w);
  out[oo + 3] = 2 * (x * y + z * w); out[oo + 4] = 1 - 2 * (x * x + z * z); out[oo + 5] = 2 * (y * z - x * w);
  out[oo + 6] = 2 * (x * z - y * w); out[oo + 7] = 2 * (y * z + x * w); out[oo + 8] = 1 - 2 * (x * x + y * y);
}

/** matrix m[o..o+9] -> (x, y, z, w) out[oo..oo+4], w >= 0 (Shepperd's method, as in Python). */
export function matrixToQuat(m: ArrayLike<number>, o: number, out: Arr, oo = 0): void {
  const m00 = m[o], m01 = m[o + 1], m02 = m[o + 2];
  const m10 = m[o + 3], m11 = m[o + 4], m12 = m[o + 5];
  const m20 = m[o + 6], m21 = m[o + 7], m22 = m[o + 8];
  const c0 = 1 + m00 - m11 - m22, c1 = 1 - m00 + m11 - m22, c2 = 1 - m00 - m11 + m22, c3 = 1 + m00 + m11 + m22;
  let i = 0, best = c0;
  if (c1 > best) { i = 1; best = c1; }
  if (c2 > best) { i = 2; best = c2; }
  if (c3 > best) { i = 3; best = c3; }
  const d = 4 * (Math.sqrt(Math.max(best, 1e-12)) * 0.5);
  let x: number, y: number, z: number, w: number;
  if (i === 0) { x = c0; y = m01 + m10; z = m02 + m20; w = m21 - m12; }
  else if (i === 1) { x = m01 + m10; y = c1; z = m12 + m21; w = m02 - m20; }
  else if (i === 2) { x = m02 + m20; y = m12 + m21; z = c2; w = m10 - m01; }
  else { x = m21 - m12; y = m02 - m20; z = m10 - m01; w = c3; }
  const s = w < 0 ? -1 / d : 1 / d;
  out[oo] = x * s; out[oo + 1] = y * s; out[oo + 2] = z * s; out[oo + 3] = w * s;
}

/** out = a^T b (or a b), 3x3 row-major at offsets. out must not alias a or b. */
export function matMul(a: ArrayLike<number>, ao: number, b: ArrayLike<number>, bo: number, out: Arr, oo = 0,
  transposeA = false): void {
  for (let r = 0; r < 3; r++) {
    for (let c = 0; c < 3; c++) {
      let s = 0;
      for (let k = 0; k < 3; k++) {
        const av = transposeA ? a[ao + 3 * k + r] : a[ao + 3 * r + k];
        s += av * b[bo + 3 * k + c];
      }
      out[oo + 3 * r + c] = s;
    }
  }
}

/** Rodrigues: unit axis (x, y, z), angle -> out matrix. */
export function axisAngleToMatrix(x: number, y: number, z: number, angle: number, out: Arr, oo = 0): void {
  const s = Math.sin(angle), c1 = 1 - Math.cos(angle);
  // I + s K + (1 - c) K^2 with K = skew(axis); K^2 = a a^T - I
  out[oo] = 1 + c1 * (x * x - 1); out[oo + 1] = -s * z + c1 * x * y; out[oo + 2] = s * y + c1 * x * z;
  out[oo + 3] = s * z + c1 * x * y; out[oo + 4] = 1 + c1 * (y * y - 1); out[oo + 5] = -s * x + c1 * y * z;
  out[oo + 6] = -s * y + c1 * x * z; out[oo + 7] = s * x + c1 * y * z; out[oo + 8] = 1 + c1 * (z * z - 1);
}

/** Minimal rotation taking direction a to direction b (a, b: 3-vectors at offsets). */
export function rotationBetween(a: ArrayLike<number>, ao: number, b: ArrayLike<number>, bo: number, out: Arr,
  oo = 0): void {
  const na = Math.max(Math.hypot(a[ao], a[ao + 1], a[ao + 2]), 1e-12);
  const nb = Math.max(Math.hypot(b[bo], b[bo + 1], b[bo + 2]), 1e-12);
  const ax = a[ao] / na, ay = a[ao + 1] / na, az = a[ao + 2] / na;
  const bx = b[bo] / nb, by = b[bo + 1] / nb, bz = b[bo + 2] / nb;
  let kx = ay * bz - az * by, ky = az * bx - ax * bz, kz = ax * by - ay * bx;
  const s = Math.hypot(kx, ky, kz), c = ax * bx + ay * by + az * bz;
  if (s > 1e-9) {
    kx /= s; ky /= s; kz /= s;
  } else {  // antiparallel (or equal): any axis perpendicular to a, as in Python
    kx = 0; ky = az; kz = -ay;  // a x (1, 0, 0)
    if (Math.hypot(ky, kz) <= 1e-6) { kx = -az; ky = 0; kz = ax; }  // a x (0, 1, 0)
    const n = Math.max(Math.hypot(kx, ky, kz), 1e-12);
    kx /= n; ky /= n; kz /= n;
  }
  axisAngleToMatrix(kx, ky, kz, Math.atan2(s, c), out, oo);
}

/**
 * Global (root-space) rotations rot [J*9] -> local rotations out [J*9] (R_parent^T R; the root
 * keeps its own), what FK with the rig's own offsets needs.
 */
export function localFromGlobal(parents: ArrayLike<number>, rot: ArrayLike<number>, out: Arr, ro = 0): void {
  for (let i = 0; i < 9; i++) out[i] = rot[ro + i];
  for (let j = 1; j < parents.length; j++) matMul(rot, ro + 9 * parents[j], rot, ro + 9 * j, out, 9 * j, true);
}

/**
 * Generic FK: local rotations [J*9], offsets [J*3] (parent frame), root position (3 at rp) ->
 * positions outPos [J*3] and rotations outRot [J*9]. Parents come before children.
 */
export function forwardKinematics(parents: ArrayLike<number>, offsets: ArrayLike<number>, local: ArrayLike<number>,
  rootPos: ArrayLike<number>, rp: number, outPos: Arr, outRot: Arr): void {
  for (let i = 0; i < 9; i++) outRot[i] = local[i];
  outPos[0] = rootPos[rp]; outPos[1] = rootPos[rp + 1]; outPos[2] = rootPos[rp + 2];
  for (let j = 1; j < parents.length; j++) {
    const p = parents[j];
    const o = 3 * j, po = 9 * p;
    const x = offsets[o], y = offsets[o + 1], z = offsets[o + 2];
    outPos[o] = outPos[3 * p] + outRot[po] * x + outRot[po + 1] * y + outRot[po + 2] * z;
    outPos[o + 1] = outPos[3 * p + 1] + outRot[po + 3] * x + outRot[po + 4] * y + outRot[po + 5] * z;
    outPos[o + 2] = outPos[3 * p + 2] + outRot[po + 6] * x + outRot[po + 7] * y + outRot[po + 8] * z;
    matMul(outRot, po, local, 9 * j, outRot, 9 * j);
  }
}

/**
 * Root space from the two hip joints (3-vectors at offsets): origin on the ground under their
 * midpoint, +X toward the left hip, Y up, +Z forward. out: rootPos [3], rootRot [9] (a yaw).
 */
export function rootFrame(leftHip: ArrayLike<number>, lo: number, rightHip: ArrayLike<number>, ro: number,
  rootPos: Arr, rootRot: Arr): void {
  let x = leftHip[lo] - rightHip[ro], z = leftHip[lo + 2] - rightHip[ro + 2];
  const n = Math.max(Math.hypot(x, z), 1e-12);
  x /= n; z /= n;
  // columns: x = (x, 0, z), up = (0, 1, 0), forward = x cross up = (-z, 0, x)
  rootRot[0] = x; rootRot[1] = 0; rootRot[2] = -z;
  rootRot[3] = 0; rootRot[4] = 1; rootRot[5] = 0;
  rootRot[6] = z; rootRot[7] = 0; rootRot[8] = x;
  rootPos[0] = (leftHip[lo] + rightHip[ro]) / 2; rootPos[1] = 0; rootPos[2] = (leftHip[lo + 2] + rightHip[ro + 2]) / 2;
}

/** World -> root space for n points (pos [n*3]) and optionally n rotations (rot [n*9]). */
export function toRootSpace(pos: ArrayLike<number>, rot: ArrayLike<number> | null, n: number,
  rootPos: ArrayLike<number>, rootRot: ArrayLike<number>, outPos: Arr, outRot: Arr | null): void {
  for (let i = 0; i < n; i++) {
    const dx = pos[3 * i] - rootPos[0], dy = pos[3 * i + 1] - rootPos[1], dz = pos[3 * i + 2] - rootPos[2];
    outPos[3 * i] = rootRot[0] * dx + rootRot[3] * dy + rootRot[6] * dz;
    outPos[3 * i + 1] = rootRot[1] * dx + rootRot[4] * dy + rootRot[7] * dz;
    outPos[3 * i + 2] = rootRot[2] * dx + rootRot[5] * dy + rootRot[8] * dz;
    if (rot && outRot) matMul(rootRot, 0, rot, 9 * i, outRot, 9 * i, true);
  }
}

/** Root space -> world; inverse of toRootSpace. */
export function fromRootSpace(pos: ArrayLike<number>, rot: ArrayLike<number> | null, n: number,
  rootPos: ArrayLike<number>, rootRot: ArrayLike<number>, outPos: Arr, outRot: Arr | null): void {
  for (let i = 0; i < n; i++) {
    const x = pos[3 * i], y = pos[3 * i + 1], z = pos[3 * i + 2];
    outPos[3 * i] = rootRot[0] * x + rootRot[1] * y + rootRot[2] * z + rootPos[0];
    outPos[3 * i + 1] = rootRot[3] * x + rootRot[4] * y + rootRot[5] * z + rootPos[1];
    outPos[3 * i + 2] = rootRot[6] * x + rootRot[7] * y + rootRot[8] * z + rootPos[2];
    if (rot && outRot) matMul(rootRot, 0, rot, 9 * i, outRot, 9 * i);
  }
}

/** The four limbs [root, middle, end] by role, as LIMB_ROLES in Python: per side, the arm then the leg. */
export const LIMB_ROLES = (['left', 'right'] as const).flatMap((s) => [
  [`${s}_upper_arm`, `${s}_forearm`, `${s}_hand`], [`${s}_thigh`, `${s}_shin`, `${s}_foot`],
] as const);
/** Where a straight limb bends (root space), per limb end: elbows down and back, knees forward. */
export const LIMB_POLES = { hand: [0, -Math.SQRT1_2, -Math.SQRT1_2], foot: [0, 0, 1] } as const;

/** The clavicle's largest turn toward a hand beyond the arm's reach (radians), CLAVICLE_CAP in Python. */
export const CLAVICLE_CAP = (25 * Math.PI) / 180;

/**
 * The clavicle's turn that brings an arm within reach of its hand's target, as clavicle_swing
 * in Python: the clavicle joint p, the arm's root a, middle b and end c (3-vectors at offsets
 * in p) and the target t -> q0 (out, about p) in the plane of (a - p) and (t - p), by the
 * smallest angle that brings a' = p + q0 (a - p) within the arm's span of t, at most
 * min(phi, cap) (phi the angle between a - p and t - p). Exactly the identity where t is
 * within the span, so a pose that reaches is left as it is.
 */
export function clavicleSwing(p: ArrayLike<number>, po: number, ao: number, bo: number, co: number,
  t: ArrayLike<number>, to: number, cap: number, out: Arr, oo = 0): void {
  const l1 = Math.hypot(p[bo] - p[ao], p[bo + 1] - p[ao + 1], p[bo + 2] - p[ao + 2]);
  const l2 = Math.hypot(p[co] - p[bo], p[co + 1] - p[bo + 1], p[co + 2] - p[bo + 2]);
  const span = (l1 + l2) * (1 - 1e-7);
  const ax = p[ao] - p[po], ay = p[ao + 1] - p[po + 1], az = p[ao + 2] - p[po + 2];
  const tx = t[to] - p[po], ty = t[to + 1] - p[po + 1], tz = t[to + 2] - p[po + 2];
  const r = Math.hypot(ax, ay, az), d = Math.hypot(tx, ty, tz);
  const nx = ay * tz - az * ty, ny = az * tx - ax * tz, nz = ax * ty - ay * tx;
  const s = Math.hypot(nx, ny, nz);
  const far = Math.hypot(t[to] - p[ao], t[to + 1] - p[ao + 1], t[to + 2] - p[ao + 2]) > span;
  if (!far || !(s > 1e-9 * r * d)) {
    axisAngleToMatrix(1, 0, 0, 0, out, oo);
    return;
  }
  const phi = Math.atan2(s, ax * tx + ay * ty + az * tz);
  const cosX = Math.min(Math.max((r * r + d * d - span * span) / Math.max(2 * r * d, 1e-12), -1), 1);
  const theta = Math.min(Math.max(phi - Math.acos(cosX), 0), Math.min(phi, cap));
  axisAngleToMatrix(nx / s, ny / s, nz / s, theta, out, oo);
}

// scratch for twoBoneIk (module-level: no allocation per call; the runtime is single-threaded)
const ikV = new Float64Array(12);

/**
 * Analytic two-bone IK, as two_bone_ik in Python: the limb's root a, middle b and end c
 * (3-vectors at offsets) and the target t -> root-space rotations q1 (about a, the whole limb)
 * and q2 (about b, the lower segment after q1), so b' = a + q1 (b - a), c' = b' + q2 q1 (c - b).
 * Segment lengths are kept; an unreachable target is met as close as the limb allows along the
 * line from a; pole (3 at po) is the bend direction used only where the limb is straight.
 */
export function twoBoneIk(p: ArrayLike<number>, ao: number, bo: number, co: number, t: ArrayLike<number>,
  to: number, pole: ArrayLike<number>, po: number, q1: Arr, q1o: number, q2: Arr, q2o: number): void {
  const abx = p[bo] - p[ao], aby = p[bo + 1] - p[ao + 1], abz = p[bo + 2] - p[ao + 2];
  const bcx = p[co] - p[bo], bcy = p[co + 1] - p[bo + 1], bcz = p[co + 2] - p[bo + 2];
  const l1 = Math.hypot(abx, aby, abz), l2 = Math.hypot(bcx, bcy, bcz);
  const atx = t[to] - p[ao], aty = t[to + 1] - p[ao + 1], atz = t[to + 2] - p[ao + 2];
  const dRaw = Math.hypot(atx, aty, atz), un = Math.max(dRaw, 1e-12);
  const ux = atx / un, uy = aty / un, uz = atz / un;
  const d = Math.min(Math.max(dRaw, Math.abs(l1 - l2) * (1 + 1e-7) + 1e-9), (l1 + l2) * (1 - 1e-7));
  const cosA = Math.min(Math.max((l1 * l1 + d * d - l2 * l2) / Math.max(2 * l1 * d, 1e-12), -1), 1);
  const sinA = Math.sqrt(Math.max(1 - cosA * cosA, 0));
  let k = abx * ux + aby * uy + abz * uz;
  let wx = abx - k * ux, wy = aby - k * uy, wz = abz - k * uz; // the elbow's side of the line a->t
  if (!(Math.hypot(wx, wy, wz) > 1e-6 * l1)) {
    k = pole[po] * ux + pole[po + 1] * uy + pole[po + 2] * uz;
    wx = pole[po] - k * ux; wy = pole[po + 1] - k * uy; wz = pole[po + 2] - k * uz;
  }
  const wn = Math.max(Math.hypot(wx, wy, wz), 1e-12);
  const v = ikV; // [0..3) b' - a, [3..6) q1 (c - b), [6..9) c' - b', [9..12) ab
  v[0] = l1 * (cosA * ux + sinA * wx / wn); v[1] = l1 * (cosA * uy + sinA * wy / wn); v[2] = l1 * (cosA * uz + sinA * wz / wn);
  v[9] = abx; v[10] = aby; v[11] = abz;
  rotationBetween(v, 9, v, 0, q1, q1o);
  v[3] = q1[q1o] * bcx + q1[q1o + 1] * bcy + q1[q1o + 2] * bcz;
  v[4] = q1[q1o + 3] * bcx + q1[q1o + 4] * bcy + q1[q1o + 5] * bcz;
  v[5] = q1[q1o + 6] * bcx + q1[q1o + 7] * bcy + q1[q1o + 8] * bcz;
  v[6] = d * ux - v[0]; v[7] = d * uy - v[1]; v[8] = d * uz - v[2];
  rotationBetween(v, 3, v, 6, q2, q2o);
}
