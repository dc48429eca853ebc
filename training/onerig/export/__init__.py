"""Export: packed checkpoints -> public/models/ (ONNX + manifest) and the parity fixtures.

`python -m onerig export [--checkpoints training/checkpoints] [--data data]
                         [--out public/models] [--fixtures tests/fixtures]`

Everything is written to temporary names first and moved into place only when every graph has
passed its onnxruntime check and the manifest validates, so a failed export changes nothing.

The manifest (schema: schemas/manifest.schema.json) is the whole contract with the browser:
the rigs (their rig file, key and selected joints, where the hands rest and how a target's
orientation is chosen, the reach cylinder, a start frame), and the models (rig, technique,
MoGen, start, file, input/output names and shapes, the feature layout as named slices, fps,
training commit and profile, headline metrics). The headline metrics are those of the packed
model the page runs, evaluated on the rig's test clips when it is exported (kept from the
previous manifest while the checkpoint, the dataset and the evaluation are unchanged).
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import torch

from onerig.data.dataset import DatasetError, dataset_path, load_dataset, split_indices
from onerig.data.features import N_COST, N_TARGETS, input_layout, layout
from onerig.data.reaching import ReachConfig, ReachingGenerator
from onerig.eval import EVAL_VERSION, evaluate
from onerig.kinematics import root_frame, to_root_space
from onerig.export.step_graph import TOLERANCE, ExportError, export_step, io_names
from onerig.models.omg import OMG, OMGConfig
from onerig.rigs import RIG_DIR, Rig, parse_rig
from onerig.rigs.importers import pack_glb
from onerig.train.checkpoint import read_packed, unpack_state
from onerig.train.pack import STEP_SETTINGS

MANIFEST_FORMAT = "onerig.manifest"
MANIFEST_VERSION = 1
SCHEMA = Path(__file__).resolve().parents[3] / "schemas" / "manifest.schema.json"
STARTS = {"E1": "reference", "E2": "cold", "E3": "warm-frozen", "E4": "warm-tuned"}
# the default demo view: all five rigs on R1's FE-MoE core, R1 itself and R2-R5 on the best warm
# method measured, E4 (the core tuned from R1's; docs/training.md, "Reaching with the hand you see"),
# and the robot imported from its glTF file, adapted the same way (docs/characters.md)
DEFAULT_VIEW = ["R1-fe-moe-E1"] + [f"R{i}-fe-moe-E4" for i in range(2, 6)] + ["robot-fe-moe-E4"]
ROLLOUT_FRAMES = 300
STEP_BATCH = 4


def model_id(train_cfg: dict) -> str:
    return f"{train_cfg['rig']}-{train_cfg['model']}-{train_cfg['experiment']}"


def test_clips(data: Path, rig_name: str) -> tuple[Rig, np.ndarray, dict, Path]:
    """-> (rig, test clips X [N, T, F], schema, file) of the rig's dataset; one-line error if it
    is missing or not a dataset."""
    path = dataset_path(data, rig_name)
    if not path.exists():
        raise ExportError(f"{path}: missing; generate it with `python -m onerig data --all`")
    try:
        d = load_dataset(path)
    except DatasetError as e:
        raise ExportError(str(e)) from None
    rig = parse_rig(d["schema"]["rig"], str(path))
    return rig, d["X"][split_indices(d, "test")], d["schema"], path


def rig_entry(rig: Rig, x_test: np.ndarray, schema: dict) -> dict:
    """What the page needs to draw, pose and drive one rig, all in root space (the generator
    works in world space with the root fixed; its root frame comes from the rest hips), with
    the settings its dataset was generated with (reach cylinder, contact radius, timing)."""
    gen = ReachingGenerator(rig, ReachConfig.from_json(schema["generator"]))
    rest = torch.tensor(rig.rest_positions())
    hips = [rig.role("left_thigh"), rig.role("right_thigh")]
    rp, rr = root_frame(rest[hips[0]], rest[hips[1]])
    arms = [rig.role("left_upper_arm"), rig.role("right_upper_arm")]
    home, home_rot = to_root_space(gen.home, gen.home_rot, rp, rr)
    sh, _ = to_root_space(torch.tensor(gen.pref_pos[arms]), None, rp, rr)
    lay = layout(rig)
    first = x_test[0, 0]
    v0 = lay["V"][0]
    return {
        "rig": rig.to_json(),
        "joints": rig.num_joints,
        "key": rig.key_joints,
        "selected": rig.selected_joints,
        "hips": hips,
        # hands at rest and the target orientation rule of the training data: R = rotation
        # taking (home hand - shoulder) onto (target - shoulder), times the home hand rotation
        "home": {"hand_pos": home.tolist(), "hand_rot": home_rot.reshape(2, 9).tolist(), "shoulder": sh.tolist(),
                 "targets": first[v0:v0 + N_TARGETS].tolist()},
        "reach": gen.reach_volume(),
        "start": {"phase": first[slice(*lay["P"])].tolist(), "pose": first[slice(*lay["S"])].tolist()},
        "fps": schema["fps"],
    }


def mesh_entry(rig: Rig, meshes: Path | None, stage: Path) -> dict | None:
    """The rig's own skinned mesh for the page: the glTF file it was imported from (found in
    meshes, e.g. the bundled rigs' folder), written beside the models as RIG.glb, one
    self-contained file (importers.pack_glb: a .gltf's separate .bin and textures go inside).
    None for a rig with no file mapping (BVH, built by hand) or whose file is not there."""
    src = rig.source
    name = src.get("file", "")
    if meshes is None or src.get("format") != "gltf" or not src.get("nodes") or not name.endswith((".glb", ".gltf")):
        return None
    path = meshes / name
    if not path.is_file():
        return None
    data = path.read_bytes() if name.endswith(".glb") else pack_glb(path)
    (stage / f"{rig.name}.glb").write_bytes(data)  # named as the rig (its model files are too)
    return {"file": f"{rig.name}.glb", "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def io_spec(model: OMG) -> tuple[list[dict], list[dict]]:
    c = model.cfg
    widths = {name: max(b for _, b in blocks.values()) for name, blocks in input_layout(c.joints).items()}
    widths.update({"next_phase": widths["phase"], "next_pose": widths["pose"], "next_cost": N_COST,
                   "gating": c.experts if c.mogen == "moe" else 1})
    ins, outs = io_names(model)
    state = [c.lstm_layers, "batch", c.hidden]

    def spec(n):
        return {"name": n, "shape": state if n in ("h", "c", "h_next", "c_next") else ["batch", widths[n]]}
    return [spec(n) for n in ins], [spec(n) for n in outs]


HEADLINE = ("contact_accuracy", "contact_accuracy_ground_truth", "reconstruction", "position_error_m",
            "rotation_error_rad", "foot_skating", "bone_length_error_m", "hand_jerk_m_s3", "closest_approach_m")


def headline(res: dict) -> dict:
    """The manifest's headline metrics of an evaluation (eval.evaluate's result): the closed
    loop on the clips' schedule, and the reactive closed loop's contact accuracy (targets that
    wait for the hand, as in the page)."""
    m = res.get("closed_loop", {})
    out = {k: m[k] for k in HEADLINE if isinstance(m.get(k), (int, float))}
    reactive = res.get("reactive", {}).get("contact_accuracy")
    if isinstance(reactive, (int, float)):
        out["reactive_contact_accuracy"] = reactive
    return out


def metrics_key(checkpoint: Path, schema: dict) -> dict:
    """What a model's headline metrics depend on: its packed checkpoint (with the source file of
    a shared core), its dataset's settings and the evaluation code's version."""
    h = hashlib.sha256(checkpoint.read_bytes())
    core = torch.load(checkpoint, map_location="cpu", weights_only=True)["core_from"]
    if core:
        h.update(checkpoint.with_name(f"{core}.pt").read_bytes())
    return {"checkpoint_sha256": h.hexdigest(), "dataset": schema["config_hash"], "eval_version": EVAL_VERSION,
            "pose": "drawn"}


def validate_manifest(manifest: dict, where: str) -> None:
    import jsonschema
    schema = json.loads(SCHEMA.read_text())
    try:
        jsonschema.validate(manifest, schema)
    except jsonschema.ValidationError as e:
        path = "/".join(str(p) for p in e.absolute_path) or "(root)"
        raise ExportError(f"{where}: manifest does not validate at {path}: {e.message}") from None


def export_all(checkpoints: Path, data: Path, out: Path, fixtures: Path | None, only: list[str] | None = None,
               workers: int = 2, meshes: Path | None = RIG_DIR, cache: Path | None = None) -> dict:
    """fixtures None: no parity fixtures (an adapted user rig: `adapt`). meshes: where the rigs'
    glTF files are (mesh_entry); None: no meshes. cache: a folder of full evaluations shared
    with `results --packed` (eval.results.packed_metrics, same key), so a model is scored once
    for both; None: evaluate without one."""
    stage_models = out.with_name(out.name + ".tmp")
    stage_fix = fixtures.with_name(fixtures.name + ".tmp") if fixtures is not None else stage_models / "fixtures"
    try:
        return _export_all(checkpoints, data, out, fixtures, only, workers, stage_models, stage_fix, meshes, cache)
    finally:  # nothing half-written: the staging folders go, whatever happened
        for d in (stage_models, stage_fix):
            shutil.rmtree(d, ignore_errors=True)


def previous_entries(manifest: Path) -> dict:
    """Model id -> entry of the manifest an export replaces ({} if there is none or it is unreadable)."""
    try:
        return {m["id"]: m for m in json.loads(manifest.read_text())["models"]}
    except (OSError, ValueError, KeyError, TypeError):
        return {}


def _evaluate_packed(job) -> dict:
    """Worker: the headline test metrics of one packed checkpoint, scored on the pose the page
    draws (eval.DrawnPose: the contacts, jerk, skating and bone lengths of the skeleton on
    screen). job = (checkpoint, dataset file, train config, cache folder or None)."""
    from onerig.train.checkpoint import load_model
    checkpoint, data_file, tcfg, cache = job
    if cache is not None:
        from onerig.eval.results import packed_metrics
        cache.mkdir(parents=True, exist_ok=True)
        return headline(packed_metrics((checkpoint, tcfg), str(Path(data_file).parent), cache))
    return headline(evaluate(load_model(checkpoint), data_file, "test", drawn=True))


def _export_all(checkpoints, data, out, fixtures, only, workers, stage_models, stage_fix, meshes, cache) -> dict:
    import multiprocessing as mp

    from onerig.export.fixtures import feature_fixture, rollout_fixture, step_fixture

    files = sorted(checkpoints.glob("*.pt"))
    if only:
        files = [f for f in files if model_id(json.loads(torch.load(f, weights_only=True)["train_config"])) in only]
    if not files:
        raise ExportError(f"{checkpoints}: no packed checkpoints (*.pt); run `python -m onerig pack`")
    for d in (stage_models, stage_fix):
        shutil.rmtree(d, ignore_errors=True)
        (d / "steps").mkdir(parents=True) if d is stage_fix else d.mkdir(parents=True)
    (stage_fix / "rollouts").mkdir()
    previous = previous_entries(out / "manifest.json")
    rigs, models, datasets, to_evaluate = {}, [], {}, []
    for i, f in enumerate(files, 1):
        p = torch.load(f, map_location="cpu", weights_only=True)
        tcfg = json.loads(p["train_config"])
        mid = model_id(tcfg)
        rig_name = tcfg["rig"]
        if rig_name not in datasets:
            datasets[rig_name] = test_clips(data, rig_name)
        rig, x_test, schema, data_file = datasets[rig_name]
        cfg, state, scales = read_packed(f)
        model = OMG(OMGConfig(**cfg))
        model.load_state_dict(unpack_state(state, scales))
        model.eval()
        try:
            onnx_bytes = export_step(model, state, scales, x_test[1, 5:8], x_test[2, 20:27])
        except ExportError as e:
            raise ExportError(f"{f}: {e}") from None
        name = f"{mid}.onnx"
        (stage_models / name).write_bytes(onnx_bytes)
        ins, outs = io_spec(model)
        if rig_name not in rigs:
            rigs[rig_name] = rig_entry(rig, x_test, schema)
            mesh = mesh_entry(rig, meshes, stage_models)
            if mesh:
                rigs[rig_name]["mesh"] = mesh
            if fixtures is not None:
                (stage_fix / f"features-{rig_name}.json").write_text(
                    json.dumps(feature_fixture(rig, x_test, rigs[rig_name]["home"])))
        if fixtures is not None:
            (stage_fix / "steps" / f"{mid}.json").write_text(json.dumps(step_fixture(model, x_test, STEP_BATCH)))
            (stage_fix / "rollouts" / f"{mid}.json").write_text(json.dumps(rollout_fixture(model, x_test, ROLLOUT_FRAMES, rigs[rig_name]["reach"])))
        key = metrics_key(f, schema)
        was = previous.get(mid, {})
        metrics = was["metrics"] if was.get("metrics_of") == key and was.get("metrics") else None
        if metrics is None:
            to_evaluate.append((len(models), f, (data_file, tcfg)))
        models.append({
            "id": mid, "rig": rig_name, "technique": cfg["technique"], "cluster": cfg["cluster"],
            "mogen": cfg["mogen"], "start": STARTS[tcfg["experiment"]], "experiment": tcfg["experiment"],
            "file": name, "bytes": len(onnx_bytes), "sha256": hashlib.sha256(onnx_bytes).hexdigest(),
            "inputs": ins, "outputs": outs, "layout": input_layout(rig.num_joints),
            "state": {"layers": cfg["lstm_layers"], "hidden": cfg["hidden"]} if cfg["mogen"] == "lstm" else None,
            "experts": cfg["experts"] if cfg["mogen"] == "moe" else 0,
            "phase_blend": cfg["phase_blend"],
            # the step settings (pack.STEP_SETTINGS), a file packed before one existed at its default
            **{k: cfg.get(k, getattr(OMGConfig, k)) for k in STEP_SETTINGS},
            "fps": schema["fps"],
            "training": {"run": f.stem, "commit": tcfg.get("commit") or p.get("commit", ""),
                         "profile": tcfg["profile"], "epochs": tcfg["epochs"], "seed": tcfg["seed"],
                         "core_from": p["core_from"] or None},
            "metrics": metrics, "metrics_of": key,
        })
        print(f"[{i}/{len(files)}] {name}: {len(onnx_bytes) / 1e6:.2f} MB, onnxruntime within {TOLERANCE:.0e}",
              file=sys.stderr, flush=True)
    if to_evaluate:  # each evaluation is a closed-loop rollout of every test clip on one core
        print(f"evaluating {len(to_evaluate)} packed models on their test clips ({workers} at a time)",
              file=sys.stderr, flush=True)
        jobs = [(f, d, tcfg, cache) for _, f, (d, tcfg) in to_evaluate]
        with contextlib.ExitStack() as stack:
            if workers > 1 and len(jobs) > 1:
                results = stack.enter_context(mp.get_context("spawn").Pool(
                    workers, initializer=torch.set_num_threads, initargs=(1,))).imap(_evaluate_packed, jobs)
            else:
                results = map(_evaluate_packed, jobs)
            for n, ((i, f, _), m) in enumerate(zip(to_evaluate, results), 1):
                models[i]["metrics"] = m
                print(f"  [{n}/{len(jobs)}] {f.stem}: reactive contact {m.get('reactive_contact_accuracy', 0):.3f}",
                      file=sys.stderr, flush=True)
    ids = {m["id"] for m in models}
    manifest = {"format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "opset": 17,
                "default_view": [m for m in DEFAULT_VIEW if m in ids] or [models[0]["id"]],
                "tolerances": {"export_onnxruntime": TOLERANCE},
                "rigs": rigs, "models": models}
    validate_manifest(manifest, str(out / "manifest.json"))
    if fixtures is None:
        shutil.rmtree(stage_fix)
    (stage_models / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    for stage, final in ((stage_models, out), (stage_fix, fixtures))[:2 if fixtures is not None else 1]:
        keep = final / ".gitkeep"
        if final.exists():
            shutil.rmtree(final)
        os.replace(stage, final)
        if final is out:
            keep.touch()
    return manifest


def export_cli(args) -> int:
    m = export_all(Path(args.checkpoints), Path(args.data), Path(args.out), Path(args.fixtures), args.only,
                   args.workers, cache=Path(args.cache) if args.cache else None)
    total = sum(x["bytes"] for x in m["models"])
    default = sum(x["bytes"] for x in m["models"] if x["id"] in m["default_view"])
    print(f"{len(m['models'])} models, {total / 1e6:.1f} MB in {args.out} (default view {default / 1e6:.1f} MB); "
          f"fixtures in {args.fixtures}")
    return 0
