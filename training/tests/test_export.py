"""Export: ONNX step graphs, the manifest and the parity fixtures, on a tiny packed model."""
import json

import numpy as np
import onnxruntime as ort
import pytest
import torch

from onerig.data.dataset import save_dataset
from onerig.data.reaching import rig_scale
from onerig.export import ExportError, export_all, validate_manifest
from onerig.export.fixtures import rollout_fixture, step_fixture
from onerig.export.step_graph import export_step
from onerig.models import build
from onerig.rigs import load_rig
from onerig.train.checkpoint import unpack_state
from onerig.train.pack import pack_tensor


@pytest.fixture(scope="module")
def data_dir(datasets):
    return datasets(("R4",), clips=40, frames=300)


def packed_model(name="fe-moe", rig="R4", seed=0):
    """A random model, packed and unpacked the way shipped checkpoints are ("+skeleton": the
    model returns its rig's skeleton posed by the decoded rotations)."""
    torch.manual_seed(seed)
    r = load_rig(rig)
    name, _, opt = name.partition("+")
    sk = {"skeleton": True, "parents": r.parents.tolist(), "offsets": r.offsets.tolist()} if opt == "skeleton" else {}
    if opt == "blend":  # the velocity-integrated position blend, inside the step graph
        sk = {"position_blend": 0.7}
    m = build(name, r.num_joints, r.selected_joints, r.key_joints, **sk).eval()
    state, scales = {}, {}
    for k, v in m.state_dict().items():
        state[k], s = pack_tensor(k, v)
        if s is not None:
            scales[k] = s
    m.load_state_dict(unpack_state(state, scales))
    return m, state, scales


def test_int8_packing_is_close_and_exactly_what_the_model_uses():
    m, state, scales = packed_model()
    w = m.mogen.layers[0].w
    assert state["mogen.layers.0.w"].dtype == torch.int8
    assert torch.equal(w, state["mogen.layers.0.w"].float() * scales["mogen.layers.0.w"].float())
    torch.manual_seed(0)  # the same weights before packing
    r = load_rig("R4")
    fresh = build("fe-moe", r.num_joints, r.selected_joints, r.key_joints)
    rel = (fresh.mogen.layers[0].w - w).abs().max() / fresh.mogen.layers[0].w.abs().max()
    assert 0 < rel < 1 / 200  # int8 rounding: at most half a step of 1/127 of the row maximum


@pytest.mark.parametrize("name", ["fe-moe", "fe-lstm", "fc-cat-dec-moe", "fs-moe", "fe-moe+skeleton", "fe-moe+blend"])
def test_step_fixture_matches_an_independent_onnxruntime_run(data_dir, name):
    x = np.load(data_dir / "R4.npz")
    test = x["X"][x["split"] == 2]
    m, state, scales = packed_model(name)
    graph = export_step(m, state, scales, test[0, :3], test[1, 5:10])
    fx = step_fixture(m, test, 4)
    sess = ort.InferenceSession(graph, providers=["CPUExecutionProvider"])
    feeds = {k: np.array(v["data"], dtype=np.float32).reshape(v["shape"]) for k, v in fx["inputs"].items()}
    got = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, feeds)))
    for k, v in fx["outputs"].items():
        err = np.abs(got[k].ravel() - np.array(v["data"])).max()
        assert err <= fx["tolerance"][k] / 5, (k, err)


def test_rollout_fixture_matches_a_loop_over_the_onnx_graph(data_dir):
    from onerig.data.features import K, costs_from_pose
    x = np.load(data_dir / "R4.npz")
    test = x["X"][x["split"] == 2]
    m, state, scales = packed_model("fe-moe")
    sess = ort.InferenceSession(export_step(m, state, scales, test[0, :3], test[1, 5:10]),
                                providers=["CPUExecutionProvider"])
    fx = rollout_fixture(m, test, 120, None)
    sl, j, key = m.sl, m.cfg.joints, m.cfg.key
    phase, pose = np.array([fx["phase"]], np.float32), np.array([fx["pose"]], np.float32)
    targets = np.zeros((1, 9 * K), np.float32)
    changes = {c["frame"]: c["data"] for c in fx["targets"]}
    worst = 0.0
    for t in range(fx["frames"]):
        if t in changes:
            targets[0] = changes[t]
        if t > 0:
            pos = pose[0, :3 * j].reshape(j, 3)[key].ravel()
            worst = max(worst, float(np.abs(pos - np.array(fx["key_positions"][t])).max()))
        if t + 1 < fx["frames"]:
            ctrl = np.concatenate([targets, np.zeros((1, 6 * K), np.float32)], 1)
            cost = costs_from_pose(torch.from_numpy(pose), torch.from_numpy(ctrl), j, key).numpy()
            ctrl[:, 9 * K:] = cost
            phase, pose = sess.run(["next_phase", "next_pose"], {"phase": phase, "pose": pose, "control": ctrl})
    assert worst < 1e-4, worst
    assert sl["V"].stop - sl["V"].start == 15 * K


def test_export_fails_loudly_when_onnxruntime_disagrees(data_dir, monkeypatch):
    import onerig.export.step_graph as sg
    x = np.load(data_dir / "R4.npz")
    test = x["X"][x["split"] == 2]
    m, state, scales = packed_model()
    monkeypatch.setattr(sg, "TOLERANCE", 0.0)
    with pytest.raises(ExportError, match="onnxruntime differs from PyTorch"):
        sg.export_step(m, state, scales, test[0, :3], test[1, 5:10])


def packed_checkpoint(folder, rig="R4"):
    """A packed checkpoint file of a random model, as `onerig pack` writes them."""
    folder.mkdir(parents=True, exist_ok=True)
    m, state, scales = packed_model(rig=rig)
    tcfg = {"rig": rig, "model": "fe-moe", "experiment": "E2", "profile": "tiny", "epochs": 1, "seed": 0}
    path = folder / f"{rig}-fe-moe-E2-tiny-s0.pt"
    torch.save({"model_config": json.dumps(m.cfg.to_dict()), "train_config": json.dumps(tcfg), "core_from": "",
                "commit": "abc", "state": state, "scales": scales}, path)
    return path


def test_export_all_writes_a_valid_manifest_or_nothing(data_dir, tmp_path):
    ck = packed_checkpoint(tmp_path / "ck").parent
    out, fix = tmp_path / "models", tmp_path / "fixtures"
    manifest = export_all(ck, data_dir, out, fix, workers=1)
    assert [x["id"] for x in manifest["models"]] == ["R4-fe-moe-E2"]
    assert manifest["models"][0]["start"] == "cold" and manifest["models"][0]["training"]["commit"] == "abc"
    validate_manifest(json.loads((out / "manifest.json").read_text()), "manifest.json")
    assert (out / "R4-fe-moe-E2.onnx").exists() and (fix / "rollouts" / "R4-fe-moe-E2.json").exists()
    bad = json.loads((out / "manifest.json").read_text())
    del bad["models"][0]["layout"]
    with pytest.raises(ExportError, match="does not validate"):
        validate_manifest(bad, "manifest.json")
    # a failing export leaves the previous output untouched
    before = (out / "manifest.json").read_text()
    with pytest.raises(ExportError, match="missing"):
        export_all(ck, tmp_path / "no-data", out, fix, workers=1)
    assert (out / "manifest.json").read_text() == before


def test_headline_metrics_carry_both_closed_loops():
    from onerig.export import headline
    assert headline({
        "closed_loop": {"contact_accuracy": 0.5, "reconstruction": 0.2, "per_clip_reconstruction": [0.1]},
        "reactive": {"contact_accuracy": 0.75, "per_clip_contact_accuracy": [1.0]}}) == {
            "contact_accuracy": 0.5, "reconstruction": 0.2, "reactive_contact_accuracy": 0.75}
    assert headline({"closed_loop": {"contact_accuracy": 0.5}}) == {"contact_accuracy": 0.5}


def test_manifest_headline_metrics_are_the_packed_models_and_are_kept_while_nothing_changed(data_dir, tmp_path,
                                                                                           monkeypatch):
    """The manifest reports what the page runs and draws: the packed model evaluated on the test
    clips, scored on the drawn pose (exact bone lengths)."""
    import onerig.export as ex
    from onerig.eval import evaluate
    from onerig.train.checkpoint import load_model
    path = packed_checkpoint(tmp_path / "ck")
    out, fix = tmp_path / "models", tmp_path / "fixtures"
    m = export_all(path.parent, data_dir, out, fix, workers=1)["models"][0]
    want = ex.headline(evaluate(load_model(path), data_dir / "R4.npz", "test", drawn=True))
    assert m["metrics"] == want and "reactive_contact_accuracy" in want
    assert m["metrics"]["bone_length_error_m"] < 1e-6 and m["metrics_of"]["pose"] == "drawn"
    # a second export of the same checkpoint and data keeps them without evaluating again ...
    monkeypatch.setattr(ex, "_evaluate_packed", lambda job: pytest.fail("evaluated again"))
    assert export_all(path.parent, data_dir, out, fix, workers=1)["models"][0]["metrics"] == want
    # ... and a changed checkpoint is evaluated anew
    ck = torch.load(path, weights_only=True)
    ck["state"]["dec.l3.bias"] = ck["state"]["dec.l3.bias"] + 0.5
    torch.save(ck, path)
    monkeypatch.setattr(ex, "_evaluate_packed", lambda job: {"contact_accuracy": 0.25})
    assert export_all(path.parent, data_dir, out, fix, workers=1)["models"][0]["metrics"] == {"contact_accuracy": 0.25}


def test_export_and_results_share_one_evaluation_of_a_packed_model(data_dir, tmp_path, monkeypatch):
    """With a cache folder, export scores a model through results' packed_metrics and leaves the
    full evaluation there, so `results --packed` does not run it again (and the reverse)."""
    import json
    import onerig.eval.results as results
    from onerig.eval import evaluate
    from onerig.train.checkpoint import load_model
    import onerig.export as ex
    path = packed_checkpoint(tmp_path / "ck")
    cache = tmp_path / "results" / "packed"
    m = export_all(path.parent, data_dir, tmp_path / "models", tmp_path / "fixtures", workers=1, cache=cache)["models"][0]
    full = json.loads((cache / f"{path.stem}.json").read_text())
    assert m["metrics"] == ex.headline(full) == ex.headline(evaluate(load_model(path), data_dir / "R4.npz", "test", drawn=True))
    assert full["metrics_of"] == m["metrics_of"] and full["reactive"]["per_clip_contact_accuracy"]
    # a cached evaluation under the model's key is what both read: results finds export's ...
    monkeypatch.setattr(results, "evaluate", lambda *a, **k: pytest.fail("evaluated again"))
    tcfg = json.loads(torch.load(path, weights_only=True)["train_config"])
    assert results.packed_metrics((path, tcfg), str(data_dir), cache) == full
    # ... and export, with its own manifest gone, reads the cache's
    full["reactive"]["contact_accuracy"] = 0.125
    (cache / f"{path.stem}.json").write_text(json.dumps(full))
    m = export_all(path.parent, data_dir, tmp_path / "models2", tmp_path / "fixtures2", workers=1, cache=cache)["models"][0]
    assert m["metrics"]["reactive_contact_accuracy"] == 0.125


def test_eval_takes_the_packed_checkpoints_that_ship(data_dir, tmp_path):
    """`onerig eval` on a packed checkpoint (what training/checkpoints holds) gives the packed
    model's metrics, as it does for a run folder."""
    from onerig.cli import main
    from onerig.eval import evaluate
    from onerig.train.checkpoint import load_model
    path = packed_checkpoint(tmp_path / "ck")
    out = tmp_path / "eval.json"
    assert main(["eval", str(path), "--data", str(data_dir), "--out", str(out)]) == 0
    got = json.loads(out.read_text())
    want = evaluate(load_model(path), data_dir / "R4.npz", "test")
    assert got["run"] == path.stem and got["reactive"]["contact_accuracy"] == want["reactive"]["contact_accuracy"]
    assert got["closed_loop"]["reconstruction"] == want["closed_loop"]["reconstruction"]
    # and a file that is no checkpoint is one line and exit 2
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    assert main(["eval", str(tmp_path / "junk.pt"), "--data", str(data_dir)]) == 2


def test_manifest_rig_entry_follows_the_datasets_generator_settings(data_dir, tmp_path):
    """A dataset made with another contact radius and reach cylinder gets a manifest that says so."""
    from onerig.data.dataset import load_dataset
    d = load_dataset(data_dir / "R4.npz")
    d["schema"]["generator"].update(contact_radius=0.07, radii=[0.6, 0.3], cylinder_height=0.5)
    d["schema"] = np.array(json.dumps(d["schema"]))
    other = tmp_path / "data"
    other.mkdir()
    save_dataset(other / "R4.npz", d)
    path = packed_checkpoint(tmp_path / "ck")
    m = export_all(path.parent, other, tmp_path / "models", tmp_path / "fixtures", workers=1)
    reach = m["rigs"]["R4"]["reach"]
    scale = rig_scale(load_rig("R4"))
    assert reach["contact_radius"] == 0.07
    assert reach["radii"] == pytest.approx([0.6 * scale, 0.3 * scale])
    assert reach["height"][1] - reach["height"][0] == pytest.approx(0.5 * scale)


def test_mesh_entry_copies_the_rigs_own_glb(tmp_path):
    """A glTF binary rig's own mesh goes beside the models as RIG.glb (the bundled robot's is
    found with its rig file); a BVH rig, or a .glb that is not there, has none."""
    import hashlib

    from onerig.export import mesh_entry
    from onerig.rigs import RIG_DIR, load_rig
    robot = load_rig("robot")
    stage = tmp_path / "stage"
    stage.mkdir()
    m = mesh_entry(robot, RIG_DIR, stage)
    data = (RIG_DIR / "robot-expressive.glb").read_bytes()
    assert m == {"file": "robot.glb", "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    assert (stage / "robot.glb").read_bytes() == data
    assert mesh_entry(robot, tmp_path / "elsewhere", stage) is None
    assert mesh_entry(robot, None, stage) is None
    assert mesh_entry(load_rig("R1"), RIG_DIR, stage) is None  # built by hand: no file mapping
