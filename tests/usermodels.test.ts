/**
 * Adapted rigs (public/models/user/, written by `python -m onerig adapt`) join the bundled
 * catalogue: files under user/, the default view extended, name clashes left out, a malformed
 * user manifest rejected with an error naming it. The user manifest here is the bundled
 * manifest's own R3 entries under another name, which is what adapt writes for a rig.
 */
import { readFileSync } from 'node:fs';
import { describe, expect, it } from 'vitest';
import { ManifestError, parseManifest, USER_DIR, withUserManifest, type Manifest } from '../web/core/manifest';

const bundled = JSON.parse(readFileSync(new URL('../public/models/manifest.json', import.meta.url), 'utf8')) as Manifest;

function userManifest(name: string, from = 'R3-fe-moe-E3'): Manifest {
  const model = bundled.models.find((m) => m.id === from)!;
  const id = `${name}-fe-moe-E3`;
  return { ...bundled, rigs: { [name]: bundled.rigs[model.rig] }, models: [{ ...model, id, rig: name, file: `${id}.onnx` }], default_view: [id] };
}

describe('withUserManifest', () => {
  it('adds the adapted rig and model, its file under user/, to the default view', () => {
    const { manifest, skipped } = withUserManifest(bundled, userManifest('mine'));
    expect(skipped).toEqual([]);
    const cat = parseManifest(manifest);
    expect([...cat.rigs.keys()]).toEqual([...Object.keys(bundled.rigs), 'mine']);
    expect(cat.models.get('mine-fe-moe-E3')!.file).toBe(`${USER_DIR}mine-fe-moe-E3.onnx`);
    expect(manifest.default_view).toEqual([...bundled.default_view, 'mine-fe-moe-E3']);
    expect(manifest.models.slice(0, bundled.models.length)).toEqual(bundled.models); // the bundled ones untouched
  });

  it('leaves out a user rig that takes a bundled name', () => {
    const { manifest, skipped } = withUserManifest(bundled, userManifest('R2'));
    expect(skipped).toEqual(['rig R2', 'model R2-fe-moe-E3']);
    expect(manifest.models).toHaveLength(bundled.models.length);
    expect(manifest.rigs.R2).toBe(bundled.rigs.R2);
  });

  it('carries an adapted glTF rig\'s own mesh, its file under user/ too', () => {
    const u = userManifest('mine'), entry = structuredClone(u.rigs.mine);
    const rig = entry.rig as { joints: unknown[]; source?: unknown };
    rig.source = { file: 'mine.glb', format: 'gltf', metres_per_unit: 1, axes: [1, 0, 0, 0, 1, 0, 0, 0, 1], lift: 0, nodes: rig.joints.map((_, j) => j) };
    entry.mesh = { file: 'mine.glb', bytes: 1000, sha256: 'a'.repeat(64) };
    u.rigs.mine = entry;
    const { manifest } = withUserManifest(bundled, u);
    expect(manifest.rigs.mine.mesh).toEqual({ ...entry.mesh, file: `${USER_DIR}mine.glb` });
    expect(parseManifest(manifest).rigs.get('mine')!.entry.mesh!.file).toBe('user/mine.glb');

    const where = 'user/manifest.json: rigs.mine: ';
    const noNodes = structuredClone(u);
    delete (noNodes.rigs.mine.rig as { source?: { nodes?: unknown } }).source!.nodes;
    expect(() => withUserManifest(bundled, noNodes)).toThrow(`${where}mesh given, but the rig file has no glTF node mapping (source.nodes)`);
    const outside = structuredClone(u);
    outside.rigs.mine.mesh!.file = '../mine.glb';
    expect(() => withUserManifest(bundled, outside)).toThrow(`${where}mesh.file must be a plain .glb file name`);
  });

  it('rejects a malformed user manifest with an error naming it', () => {
    const bad = userManifest('mine');
    bad.models[0].inputs = bad.models[0].inputs.slice(1);
    expect(() => withUserManifest(bundled, bad)).toThrow(ManifestError);
    expect(() => withUserManifest(bundled, bad)).toThrow(/^user\/manifest\.json: models\[0\] \(mine-fe-moe-E3\): no input/);
    expect(() => withUserManifest(bundled, { format: 'x' })).toThrow(/^user\/manifest\.json: format/);
  });
});
