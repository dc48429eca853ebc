import { readdirSync, readFileSync } from 'node:fs';
import { join } from 'node:path';
import { fileURLToPath } from 'node:url';
import { describe, expect, it } from 'vitest';
import {
  KEY_ROLES, parseRig, parseRigText, pyFloat, pyRepr, RigError, SELECTED_ROLES,
} from '../web/rig';

const RIG_DIR = fileURLToPath(new URL('../training/onerig/rigs/', import.meta.url));
const RIG_FILES = readdirSync(RIG_DIR).filter((f) => /^R\d+\.json$/.test(f)).sort();

/** The rig table of the README / `python -m onerig rigs`: joints, DOF, avg bone length (m). */
const TABLE: Record<string, [number, number, number]> = {
  R1: [31, 71, 0.175],
  R2: [31, 71, 0.191],
  R3: [29, 65, 0.189],
  R4: [24, 60, 0.21],
  R5: [32, 74, 0.169],
};

type Json = any; // eslint-disable-line @typescript-eslint/no-explicit-any

function raw(file: string): Json {
  return JSON.parse(readFileSync(join(RIG_DIR, file), 'utf8'));
}

/**
 * Independent computation straight from the JSON, sharing no code with web/rig.ts: joint and
 * DOF counts, mean length of non-root offsets, and height as the highest rest position found
 * by recursion from each joint to the root.
 */
function independent(data: Json) {
  const joints: Json[] = data.joints;
  const dof = joints.reduce((n, j) => n + (j.dof ?? []).length, 0);
  const bones = joints.filter((j) => j.parent !== -1).map((j) => Math.hypot(...j.offset));
  const avg = bones.reduce((a, b) => a + b, 0) / bones.length;
  const world = (i: number): number[] => {
    const j = joints[i];
    if (j.parent === -1) return [...j.offset];
    const p = world(j.parent);
    return j.offset.map((v: number, c: number) => v + p[c]);
  };
  const positions = joints.map((_, i) => world(i));
  const height = Math.max(...positions.map((p) => p[1]));
  return { joints: joints.length, dof, avg, height, positions };
}

describe('bundled rigs', () => {
  it('are the five rigs of the table', () => {
    expect(RIG_FILES).toEqual(Object.keys(TABLE).map((n) => `${n}.json`));
  });

  for (const file of RIG_FILES) {
    const name = file.replace('.json', '');
    describe(name, () => {
      const data = raw(file);
      const rig = parseRig(data, join(RIG_DIR, file));
      const ind = independent(data);

      it('matches the table (joints, DOF, avg bone length to 3 decimals)', () => {
        const [joints, dof, avg] = TABLE[name];
        expect(rig.name).toBe(name);
        expect([rig.numJoints, rig.numDof, Number(rig.avgBoneLength.toFixed(3))]).toEqual([joints, dof, avg]);
      });

      it('agrees with an independent computation from the JSON', () => {
        expect(rig.numJoints).toBe(ind.joints);
        expect(rig.numDof).toBe(ind.dof);
        expect(rig.boneLengths.length).toBe(ind.joints - 1);
        expect(rig.avgBoneLength).toBeCloseTo(ind.avg, 12);
        expect(rig.height).toBeCloseTo(ind.height, 12);
        const rest = rig.restPositions();
        expect(rest.length).toBe(3 * ind.joints);
        ind.positions.forEach((p, j) => {
          for (let c = 0; c < 3; c++) expect(rest[3 * j + c]).toBeCloseTo(p[c], 12);
        });
        expect(rig.parents).toBeInstanceOf(Int32Array);
        expect(rig.offsets).toBeInstanceOf(Float64Array);
        expect(Array.from(rig.offsets)).toEqual(data.joints.flatMap((j: Json) => j.offset));
      });

      it('converts rotation limits to radians and keeps translations in metres', () => {
        const root = data.joints[0].dof;
        const first = rig.dofs.filter((d) => d.joint === 0);
        expect(first.map((d) => d.axis)).toEqual(root.map((d: Json) => d.axis));
        first.forEach((d, i) => {
          const scale = d.isRotation ? Math.PI / 180 : 1;
          expect(d.lo).toBeCloseTo(root[i].min * scale, 12);
          expect(d.hi).toBeCloseTo(root[i].max * scale, 12);
        });
      });

      it('has key joints: the two hands, then the two feet', () => {
        const k = rig.keyJoints;
        expect(k.map((j) => rig.jointNames[j])).toEqual(KEY_ROLES.map((r) => data.roles[r]));
        // Character's left is +X and hands hang above feet at rest: check that geometrically.
        const [lh, rh, lf, rf] = k.map((j) => ind.positions[j]);
        expect(lh[0]).toBeGreaterThan(0);
        expect(rh[0]).toBeLessThan(0);
        expect(lf[0]).toBeGreaterThan(0);
        expect(rf[0]).toBeLessThan(0);
        expect(Math.min(lh[1], rh[1])).toBeGreaterThan(Math.max(lf[1], rf[1]));
        expect(rig.selectedJoints.slice(0, 4)).toEqual(k);
        expect(rig.selectedJoints.map((j) => rig.jointNames[j])).toEqual(
          SELECTED_ROLES.map((r) => rig.roles[r]),
        );
      });
    });
  }
});

/** R1 with one change applied, for the malformed-rig cases. */
function mutated(change: (d: Json) => void): Json {
  const d = raw('R1.json');
  change(d);
  return d;
}

function jointIndex(d: Json, name: string): number {
  return d.joints.findIndex((j: Json) => j.name === name);
}

/** Zero every offset on the chain from `from` (exclusive) down to `to` (inclusive). */
function zeroChain(d: Json, from: string, to: string): void {
  const top = jointIndex(d, d.roles[from]);
  for (let k = jointIndex(d, d.roles[to]); k !== top; k = d.joints[k].parent) d.joints[k].offset = [0, 0, 0];
}

const WHERE = 'bad/R1.json';

// Expected messages are exactly what training/onerig/rigs parse_rig says for the same data.
const MALFORMED: [string, (d: Json) => void, string][] = [
  ['a parent cycle via a parent index', (d) => { d.joints[1].parent = 2; },
    "parent cycle through joint 'mixamorig:Spine'"],
  ['a missing role', (d) => { delete d.roles.left_hand; }, 'missing role left_hand'],
  ['two missing roles', (d) => { delete d.roles.head; delete d.roles.right_foot; },
    'missing roles head, right_foot'],
  ['inverted limits', (d) => { d.joints[1].dof = [{ axis: 'x', min: 40.0, max: 32.5 }]; },
    "joint 'mixamorig:Spine' DOF x limits inverted (min 40.0 > max 32.5)"],
  ['a zero-length chain', (d) => zeroChain(d, 'left_upper_arm', 'left_hand'),
    'zero-length chain from left_upper_arm to left_hand'],
  ['not a rig', (d) => { d.format = 'bvh'; }, '"format" must be "onerig.rig"'],
  ['a newer version', (d) => { d.version = 2; }, 'unsupported version 2 (expected 1)'],
  ['two roots', (d) => { d.joints[5].parent = -1; }, 'expected exactly one root joint, found 2'],
  ['a joint before its parent', (d) => { d.joints[7].parent = 14; },
    "joint 'mixamorig:LeftShoulder' listed before its parent 'mixamorig:LeftUpLeg'"],
  ['a parent out of range', (d) => { d.joints[3].parent = 99; },
    "joint 'mixamorig:Spine2' has invalid parent 99"],
  ['a duplicate joint name', (d) => { d.joints[2].name = d.joints[1].name; },
    "duplicate joint name 'mixamorig:Spine'"],
  ['a short offset', (d) => { d.joints[4].offset = [0, 1]; },
    "joint 'mixamorig:Neck' offset must be 3 finite numbers"],
  ['an unknown DOF axis', (d) => { d.joints[1].dof = [{ axis: 'w', min: 0, max: 1 }]; },
    "joint 'mixamorig:Spine' has unknown DOF axis 'w'"],
  ['a repeated DOF axis', (d) => { d.joints[1].dof = [{ axis: 'x', min: 0, max: 1 }, { axis: 'x', min: 0, max: 1 }]; },
    "joint 'mixamorig:Spine' repeats DOF axis 'x'"],
  ['translation off the root', (d) => { d.joints[1].dof = [{ axis: 'ty', min: 0.0, max: 0.1 }]; },
    "joint 'mixamorig:Spine': translation DOF ty only allowed on the root"],
  ['an unknown role', (d) => { d.roles.tail = 'mixamorig:Hips'; }, "unknown role 'tail'"],
  ['a role naming no joint', (d) => { d.roles.head = 'Head'; }, "role head names unknown joint 'Head'"],
  ['source axes that are not 9 numbers', (d) => { d.source = { axes: [1, 0, 0, 0, 1, 0, 0, 0] }; },
    'source.axes must be 9 numbers (a row-major 3x3 rotation)'],
  ['source axes that mirror', (d) => { d.source = { axes: [1, 0, 0, 0, 1, 0, 0, 0, -1] }; },
    'source.axes is not a rotation (orthonormal, determinant 1)'],
  ['a source lift that is not a number', (d) => { d.source = { lift: 'up' }; }, 'source.lift must be a finite number of metres'],
  ['source nodes not one per joint', (d) => { d.source = { nodes: [0, 1] }; },
    'source.nodes must list a glTF node index (or null) for each of the 31 joints'],
  ['a glTF node named twice', (d) => { d.source = { nodes: d.joints.map(() => 3) }; }, 'source.nodes names a glTF node twice'],
  ['a hand that is not below its arm', (d) => { d.roles.left_hand = d.roles.right_hand; },
    'role left_hand (mixamorig:RightHand) does not descend from left_upper_arm (mixamorig:LeftArm)'],
];

describe('malformed rigs', () => {
  for (const [what, change, problem] of MALFORMED) {
    it(`reject ${what} with a one-line message naming the file`, () => {
      const data = mutated(change);
      expect(() => parseRig(data, WHERE)).toThrow(RigError);
      expect(() => parseRig(data, WHERE)).toThrow(`${WHERE}: ${problem}`);
      try {
        parseRig(data, WHERE);
      } catch (e) {
        expect((e as Error).message).toBe(`${WHERE}: ${problem}`);
        expect((e as Error).message).not.toContain('\n');
      }
    });
  }

  it('reject unreadable JSON and non-objects', () => {
    expect(() => parseRigText('{"format": ', 'x.json')).toThrow(RigError);
    expect(() => parseRigText('{"format": ', 'x.json')).toThrow(/^x\.json: not readable JSON \(/);
    expect(() => parseRig([], 'x.json')).toThrow('x.json: not a JSON object');
    expect(() => parseRig(null, 'x.json')).toThrow('x.json: not a JSON object');
  });
});

describe('Python-style formatting of values in messages', () => {
  it('matches repr()', () => {
    expect(pyRepr('a')).toBe("'a'");
    expect(pyRepr("it's")).toBe('"it\'s"');
    expect(pyRepr(null)).toBe('None');
    expect(pyRepr(true)).toBe('True');
    expect(pyRepr([1, 'x'])).toBe("[1, 'x']");
    expect(pyRepr({ a: 1 })).toBe("{'a': 1}");
    expect([30, -0.5, 33.3333, 1e-5, 1.5e16, 0.0001].map(pyFloat)).toEqual(
      ['30.0', '-0.5', '33.3333', '1e-05', '1.5e+16', '0.0001'],
    );
  });
});
