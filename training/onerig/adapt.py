"""`python -m onerig adapt FILE`: bring your own character onto R1's shipped motion core.

    python -m onerig adapt FILE.(bvh|gltf|glb) [--roles ROLES.json] [--name NAME] [--scale M] [--minutes 5]
                           [--clips N] [--hold-max FRAMES] [--out public/models/user] [--work adapt]
                           [--core CHECKPOINT]

The thesis's claim as one command: a core trained once on R1 drives a rig it has never seen
after a short, cheap training: the rig's own autoencoder, then E4 (warm from R1's shipped core,
the core tuned too: the best warm method measured, ahead of E3's frozen core on every bundled
rig and on the robot, docs/characters.md). Six stages,
each writing into the work folder WORK/NAME and skipped on a rerun when its output is there,
so an interrupted adapt resumes where it stopped (a training stage mid-way resumes its run):

  1 import    the rig file (rigs.importers; its one-line errors, exit 2)     -> rig.json
  2 data      its IK reaching data (the bundled rigs' generator, --clips)   -> data/NAME.npz + report
              (new data settings make the stages after it start again)
  3 ae        its autoencoder on the 16 % subset (E0, the cpu profile)      -> runs/NAME-fe-moe-E0-sub16-...
  4 transfer  E4 from R1's core, the default view's recipe, its schedule fitted to the time left
  5 evaluate  its ONNX step graph (checked against PyTorch as `export` does) and the drawn pose
              on held-out test clips against the data's own contact: one table
  6 export    the graph and its manifest entries (rig and model) merged into OUT/manifest.json
              (the bundled manifest is never touched)

The data follow the budget unless --clips / --hold-max / --spawn say otherwise (recipe()): under
LONG_MINUTES, 480 clips with the thesis's holds on the thesis's grid; from it on, 960 clips with
long holds (--hold-max 90), which the rigs with the hardest data need to reach 80 % of their
data's contact, half of them with targets off the grid (--spawn mixed), which the robot's file
needs to reach 80 % of it where a user places targets (docs/characters.md).

--minutes is the budget of the whole command: the transfer ends early enough to leave the
evaluation and export their measured share. Where its recipe's epochs do not all fit, its
schedule is fitted to the ones that do (train.loop.fit_schedule: after three epochs, from their
time, and again at half the epochs fitted, from the time of those since; the learning-rate decay
scaled with them, so the shorter run ends its schedule instead of being cut in its middle), and
it still stops at its deadline if the machine slows down. Run it
again with a larger --minutes and a transfer that was shortened trains again, fitted to the new
budget; one its deadline stopped trains on.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import sys
import time
from pathlib import Path

from onerig.errors import OneRigError
from onerig.files import write_text_atomic

CORE = Path(__file__).resolve().parents[1] / "checkpoints" / "R1-fe-moe-E1-cpu-s2021.pt"
STAGES = ("import", "data", "ae", "transfer", "evaluate", "export")
STATE = "adapt.json"
# seconds kept for the evaluation and export after the transfer's deadline: they took 10-15 s
# on the machine alone (the whole command 235 s of 300 with 75 s kept: the fitted transfer ends
# at its deadline) and about a minute on a busy core, which the budget's one minute of slack
# covers (the line: the budget plus a minute)
RESERVE_S = 25.0
BF16_MIN_S = 240.0  # the transfer trains on the bf16 path only with at least this long left
# From this budget on, adapt's data are twice the clips, with long holds, and half of them with
# targets anywhere in the reach volume. Measured (docs/characters.md): in 5 minutes the mannequin
# and the robot reach 44 % and 55 % of their data's contact on 480 thesis clips; with 960 clips
# and long holds in an 18-minute budget 96 % and 81 %, the robot 68 % off the grid, and with
# half the clips off the grid (spawn "mixed") it reaches 85 % and 97 %. The data take ~2
# minutes then, so a short budget keeps 480.
LONG_MINUTES = 15.0
SHORT_CLIPS = 480  # under LONG_MINUTES, with the thesis's holds
# Under LONG_MINUTES the transfer's schedule is fitted to a few dozen of its 200 epochs on a CPU
# without bf16 (loop.fit_schedule), so the budget's training buys steps: the autoencoder's E0
# trains half its profile's epochs (20 of 40) and gives their time to the transfer, and the
# transfer ships the moving average of its weights (decay SHORT_EMA per step). Measured on the
# bundled R4 in 5 minutes (docs/training.md, "The 5-minute adaptation with a budget's own
# training recipe"; long-hold data either way): 63 transfer epochs and 83.5 % of the ground truth
# on the validation clips without these two, 88 and 83.8 % with them (test clips 82 and 86 %).
SHORT_AE_SHARE = 0.5
SHORT_EMA = 0.99
# ... and each of its optimiser steps trains a quarter of its batch's windows, not the profile's
# half: about 1.5x the steps in the same time (an epoch 1.7-2.0 s against 2.6-2.9 s on 2 cores).
# Measured at equal time (88 epochs of a half, 131-138 of a quarter; docs/training.md):
# validation share R2 93.4 -> 91.8, R3 85.0 -> 89.3, R4 84.4 -> 87.0, R5 89.4 -> 87.3 %, the
# worst rig 84.4 -> 87.0 %. Its schedule is the profile's over as many windows: twice the epochs,
# the decay every twice the steps, so the epochs fitted to a budget and their decay are the same
# as with the profile's schedule, and a small rig whose every epoch fits still trains the whole
# budget (the 24-joint figure: 200 epochs of a quarter in 174 s of a 300 s budget).
SHORT_WINDOWS = 0.25


def training_recipe(minutes: float, ae: TrainConfig, transfer: TrainConfig) -> dict:
    """The training settings of a budget, given the autoencoder's and the transfer's configs (their
    profile's budgets are read): TrainConfig fields of the autoencoder's run ("ae") and of the
    transfer ("transfer"); empty from LONG_MINUTES on."""
    if minutes >= LONG_MINUTES:
        return {"ae": {}, "transfer": {}}
    ae, tr = ae.resolved(), transfer.resolved()
    k = max(1.0, tr.window_fraction / SHORT_WINDOWS)  # the profile's windows over the run: k times its epochs
    return {"ae": {"epochs": max(1, round(SHORT_AE_SHARE * ae.epochs))},
            "transfer": {"ema": SHORT_EMA, "window_fraction": min(SHORT_WINDOWS, tr.window_fraction),
                         "epochs": round(k * tr.epochs), "lr_step": round(k * tr.lr_step)}}


def _started(run: Path, keys: dict) -> dict:
    """keys as a run that has started (its config.json) has them: a rerun with another budget
    goes on with the settings the run started with (its resume refuses others)."""
    try:
        stored = json.loads((run / "config.json").read_text())["train"]
    except (OSError, ValueError, KeyError, TypeError):
        return keys
    return {k: stored.get(k, v) for k, v in keys.items()}


def recipe(minutes: float, clips: int | None = None, hold_max: int | None = None, spawn: str | None = None) -> dict:
    """The data settings of a budget: --clips, --hold-max and --spawn where given, else the
    budget's (from LONG_MINUTES on the bundled rigs': ReachConfig's clips, dataset.LONG_HOLD)."""
    from onerig.data.dataset import LONG_HOLD
    from onerig.data.reaching import ReachConfig
    long = minutes >= LONG_MINUTES
    return {"clips": (ReachConfig.clips if long else SHORT_CLIPS) if clips is None else clips,
            "hold_max": (LONG_HOLD if long else 0) if hold_max is None else hold_max,
            "spawn": ("mixed" if long else "grid") if spawn is None else spawn}


class AdaptError(OneRigError):
    """A bad argument or input of `adapt`, as one line."""


@dataclasses.dataclass
class Adapt:
    file: Path
    roles: Path | None = None
    name: str | None = None
    scale: float | None = None  # metres per file unit (None: the importer's guess; glTF is metres)
    minutes: float = 5.0
    clips: int | None = None  # reaching clips to generate (None: the budget's, recipe())
    out: Path = Path("public/models/user")
    work: Path = Path("adapt")
    core: Path = CORE
    profile: str = "cpu"
    frames: int = 300  # frames per generated clip (the bundled rigs'; tests use fewer)
    experiment: str = "E4"  # the transfer method: E4 (the core tuned too) or E3 (the core frozen)
    hold_max: int | None = None  # each reached target held 5-hold_max frames (0: the thesis's 5; None: recipe())
    spawn: str | None = None  # where the data's targets spawn (reaching.SPAWNS; None: recipe())


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def _write_json(path: Path, data: dict) -> None:
    write_text_atomic(path, json.dumps(data, indent=1) + "\n")


class _Stages:
    """The work folder's record of finished stages (adapt.json), written after each stage."""

    def __init__(self, folder: Path, source: str):
        self.path = folder / STATE
        try:
            state = json.loads(self.path.read_text())
        except (OSError, ValueError):
            state = {}
        # a different input file under the same name starts again
        self.done = state.get("done", {}) if state.get("source") == source else {}
        self.source = source

    def finish(self, stage: str, info: dict) -> None:
        self.done[stage] = info
        _write_json(self.path, {"source": self.source, "done": self.done})


def _say(k: int, stage: str, text: str) -> None:
    print(f"[{k}/{len(STAGES)}] {stage}: {text}", file=sys.stderr, flush=True)


def adapt(a: Adapt) -> dict:
    """Run (or resume) every stage; returns the evaluation's headline and where things went."""
    import torch

    from onerig.data.dataset import config_hash, dataset_path, existing_hash, generate_rig, save_dataset
    from onerig.data.reaching import SPAWNS, ReachConfig
    from onerig.data.report import write_report
    from onerig.export import export_all, model_id
    from onerig.rigs.importers import import_rig
    from onerig.train.checkpoint import CheckpointError
    from onerig.train.config import TrainConfig
    from onerig.train.fast import effective_precision
    from onerig.train.loop import SCHEDULE, train
    from onerig.train.pack import STEP_SETTINGS, pack_run

    t0 = time.monotonic()
    deadline = t0 + 60.0 * a.minutes
    a = dataclasses.replace(a, **recipe(a.minutes, a.clips, a.hold_max, a.spawn))
    if a.spawn not in SPAWNS:
        raise AdaptError(f"--spawn must be one of {', '.join(SPAWNS)} (got {a.spawn!r})")
    if not a.file.is_file():
        raise AdaptError(f"{a.file}: no such file")
    if a.minutes <= 0 or a.clips < 10 or a.frames < 40:
        raise AdaptError(f"--minutes must be positive, --clips at least 10 and --frames at least 40 "
                         f"(got {a.minutes}, {a.clips}, {a.frames})")
    if problem := ReachConfig.hold_max_problem(a.hold_max):
        raise AdaptError(f"--hold-max {problem}")
    if a.scale is not None and not 0 < a.scale < float("inf"):
        raise AdaptError(f"--scale must be a positive number of metres per file unit (got {a.scale})")
    if not a.core.is_file():
        raise AdaptError(f"{a.core}: the core to adapt to is missing")

    # 1 import: the one-line importer errors (RigError) propagate to the CLI's exit 2
    rig = import_rig(a.file, roles_file=a.roles, name=a.name, scale=a.scale)
    work = a.work / rig.name
    work.mkdir(parents=True, exist_ok=True)
    stages = _Stages(work, _digest(a.file) + (_digest(a.roles) if a.roles else "") + (f"x{a.scale!r}" if a.scale else ""))
    rig.save(work / "rig.json")
    stages.finish("import", {"joints": rig.num_joints})
    _say(1, "import", f"{a.file} -> {rig.name}, {rig.num_joints} joints, {rig.num_dof} DOF, "
                      f"height {rig.height:.2f} m")

    # 2 data: kept when a file of the same rig and settings is there
    data = work / "data"
    data.mkdir(exist_ok=True)
    path = dataset_path(data, rig.name)
    cfg = ReachConfig(clips=a.clips, frames=a.frames, hold_frames_max=a.hold_max, spawn=a.spawn)
    if existing_hash(path) != config_hash(rig, cfg):
        from tqdm import tqdm
        # new data (a first run, or other --clips, --frames or --hold-max): what was trained on the
        # old data is stale, so the training and export stages start again
        shutil.rmtree(work / "runs", ignore_errors=True)
        for stage in ("ae", "transfer", "export"):
            stages.done.pop(stage, None)
        # one thread, as the data command's workers: the IK's small batched ops gain nothing from
        # a second thread, and with other work on the cores torch's thread pool made this stage
        # 10-30x slower than `python -m onerig data` (seconds per frame instead of a third of one)
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            with tqdm(total=cfg.frames, unit="frame", desc=f"[2/{len(STAGES)}] data", file=sys.stderr) as bar:
                arrays = generate_rig(rig, cfg, lambda done, total: bar.update(done - bar.n))
        finally:
            torch.set_num_threads(threads)
        save_dataset(path, arrays)
        report = write_report(path, arrays)
        stages.finish("data", {"clips": a.clips})
    else:
        report = json.loads(path.with_name(f"{rig.name}.report.json").read_text())
    tg = report["targets"]
    rate = tg.get("contact_rate_of_reachable")
    _say(2, "data", f"{path}: {a.clips} clips; the IK hand contacts "
                    f"{'n/a' if rate is None else f'{rate:.1%}'} of the reachable targets "
                    f"({tg.get('unreachable', 0)} of {tg.get('spawned', 0)} unreachable)")

    # 3-4 training: the autoencoder on the subset, then the transfer from R1's core (E4), as
    # one run on the whole machine: torch gets every core (`train-set` and `grid` give each of
    # their parallel runs one). Two threads step the bf16 transfer about 1.2x faster than one here.
    cores = os.cpu_count() or 1
    runs = work / "runs"
    ae = TrainConfig(model="fe-moe", rig=rig.name, experiment="E0", subset=True, profile=a.profile,
                     data=str(data), runs=str(runs))
    # the recipe reads the transfer's profile budget (the transfer's config itself needs the E0 run)
    budget = training_recipe(a.minutes, ae, TrainConfig(model="fe-moe", rig=rig.name, experiment=a.experiment,
                                                        profile=a.profile))
    ae = dataclasses.replace(ae, **_started(runs / ae.run_name(), budget["ae"]))
    ae_run = train(ae, threads=cores)
    stages.finish("ae", {"run": ae_run.name})
    _say(3, "ae", f"{ae_run.name} ({time.monotonic() - t0:.0f} s so far)")
    left = deadline - RESERVE_S - time.monotonic()
    # the bf16 step pays for its compile (seconds with a warm cache, minutes cold) only with
    # minutes to spend; a short budget trains in float32, which starts at once
    precision = None if left >= BF16_MIN_S else "fp32"
    # holds=False: the transfer trains on the rig's one dataset, whose holds --hold-max sets (a
    # second, long-hold dataset beside it would take a budget's worth of time again)
    tr = TrainConfig(model="fe-moe", rig=rig.name, experiment=a.experiment, profile=a.profile, data=str(data),
                     runs=str(runs), warm_from=str(a.core), ae_from=str(ae_run), precision=precision, holds=False)
    was = stages.done.get("transfer")
    # the transfer's schedule is fitted to the time left (loop.fit_schedule: fewer epochs, the
    # learning-rate decay scaled with them). A rerun with a larger budget goes on training a
    # transfer that its deadline stopped early, and trains a shortened one again from its start,
    # fitted to the new budget (a schedule that decayed its learning rate early cannot be lengthened)
    larger = was is not None and a.minutes > was.get("minutes", 0)
    shortened = was is not None and was["of"] < was.get("planned", was["of"])
    if larger and shortened:
        shutil.rmtree(runs / was["run"], ignore_errors=True)
    # the recipe's settings as the run started with them; its schedule the recipe's (a started run
    # resumes on its own fitted one, train(..., fit=True))
    kept = {k: v for k, v in budget["transfer"].items() if k not in SCHEDULE}
    tr = dataclasses.replace(tr, **{**budget["transfer"], **_started(runs / tr.run_name(), kept)})
    planned = tr.resolved().epochs
    if was is None or (larger and (shortened or was["epochs"] < was["of"])):
        stages.done.pop("export", None)
        # the precision it trains in here: bf16 falls back to fp32 on a CPU without it
        prec = effective_precision(precision or tr.resolved().precision, tr.device)
        _say(4, "transfer", f"{max(0, left):.0f} s left for it ({prec})")
        try:
            tr_run = train(tr, deadline=max(time.monotonic() + 1.0, deadline - RESERVE_S), threads=cores, fit=True)
        except CheckpointError as e:
            raise AdaptError(f"{a.core}: {e}") from None
        ck = torch.load(tr_run / "checkpoint.pt", map_location="cpu", weights_only=True)
        stages.finish("transfer", {"run": tr_run.name, "epochs": int(ck["epoch"]),
                                   "of": int(json.loads(ck["config"])["epochs"]), "planned": planned,
                                   "minutes": a.minutes})
    info = stages.done["transfer"]
    tr_run = runs / info["run"]
    fitted = f", its schedule fitted to them (the profile's: {info['planned']})" if info["of"] < info.get("planned", info["of"]) else ""
    _say(4, "transfer", f"{tr_run.name}: {info['epochs']} of {info['of']} epochs in the budget{fitted}")

    # 5 evaluate: export the packed model (as the page runs it) into a staging folder, which
    # checks its ONNX graph against PyTorch and scores its drawn pose on the test clips
    mid = model_id(dataclasses.asdict(tr))
    done = stages.done.get("export")
    if done and (a.out / f"{mid}.onnx").is_file() and mid in _user_models(a.out):
        _table(rig.name, done["metrics"])
        _say(6, "export", f"{a.out / 'manifest.json'} has {mid} already")
        return {"rig": rig.name, "model": mid, "metrics": done["metrics"], "seconds": time.monotonic() - t0}
    packed = work / "checkpoints"
    packed.mkdir(exist_ok=True)
    shutil.copy2(a.core, packed / a.core.name)  # the core a packed E3 file refers to (E4 carries its own)
    # the core's step settings (the position blend that smooths the shipped models' motion, the
    # hands' aim gain)
    core_cfg = json.loads(torch.load(a.core, map_location="cpu", weights_only=True)["model_config"])
    pack_run(tr_run, packed, **{k: core_cfg[k] for k in STEP_SETTINGS if k in core_cfg})
    stage = work / "export"
    # a .glb's own skinned mesh goes along (export.mesh_entry): the page can draw it posed
    exported = export_all(packed, data, stage, None, only=[mid], workers=1, meshes=a.file.resolve().parent)
    res = exported["models"][0]["metrics"]
    _say(5, "evaluate", f"{mid}: test clips, the drawn pose")
    _table(rig.name, res)

    # 6 export: the rig and the model into the user manifest
    merge_user_manifest(a.out, stage, exported)
    shutil.rmtree(stage, ignore_errors=True)
    stages.finish("export", {"model": mid, "out": str(a.out), "metrics": res})
    _say(6, "export", f"{a.out / (mid + '.onnx')} and {a.out / 'manifest.json'} "
                      f"(open the page with ?rig={rig.name}); {time.monotonic() - t0:.0f} s in all")
    return {"rig": rig.name, "model": mid, "metrics": res, "seconds": time.monotonic() - t0}


def _table(rig: str, res: dict) -> None:
    """The evaluation's one table: reactive contact against the data's own, and smoothness."""
    truth = res.get("contact_accuracy_ground_truth") or 0.0
    reactive = res.get("reactive_contact_accuracy", 0.0)
    print(f"{'rig':<16}{'reactive contact':>18}{'ground truth':>14}{'share':>8}{'clip schedule':>15}"
          f"{'hand jerk':>11}{'foot skating':>14}")
    print(f"{rig:<16}{reactive:>18.3f}{truth:>14.3f}{reactive / truth if truth else 0:>8.0%}"
          f"{res.get('contact_accuracy', 0):>15.3f}{res.get('hand_jerk_m_s3', 0):>9.0f}"
          f"{1000 * res.get('foot_skating', 0):>12.1f} mm", flush=True)


def _user_models(out: Path) -> set:
    try:
        return {m["id"] for m in json.loads((out / "manifest.json").read_text())["models"]}
    except (OSError, ValueError, KeyError, TypeError):
        return set()


def merge_user_manifest(out: Path, stage: Path, exported: dict) -> None:
    """Add (or replace) the exported rigs and models in out/manifest.json, moving their ONNX
    (and mesh) files in first and the manifest last, so a reader never sees an entry without its file."""
    from onerig.export import validate_manifest

    out.mkdir(parents=True, exist_ok=True)
    target = out / "manifest.json"
    try:
        manifest = json.loads(target.read_text())
        validate_manifest(manifest, str(target))
    except FileNotFoundError:
        manifest = dict(exported, rigs={}, models=[], default_view=[])
    except ValueError as e:  # an unreadable user manifest is replaced, not half-merged
        print(f"{target}: replaced ({str(e).splitlines()[0]})", file=sys.stderr)
        manifest = dict(exported, rigs={}, models=[], default_view=[])
    for m in exported["models"]:
        os.replace(stage / m["file"], out / m["file"])
    for r in exported["rigs"].values():  # the rig's own mesh (export.mesh_entry), when it has one
        if "mesh" in r:
            os.replace(stage / r["mesh"]["file"], out / r["mesh"]["file"])
    manifest["rigs"].update(exported["rigs"])
    ids = {m["id"] for m in exported["models"]}
    manifest["models"] = [m for m in manifest["models"] if m["id"] not in ids] + exported["models"]
    manifest["default_view"] = list(dict.fromkeys(manifest["default_view"] + [m["id"] for m in exported["models"]]))
    validate_manifest(manifest, str(target))
    _write_json(target, manifest)


def adapt_cli(args) -> int:
    adapt(Adapt(file=Path(args.file), roles=Path(args.roles) if args.roles else None, name=args.name, scale=args.scale,
                minutes=args.minutes, clips=args.clips, out=Path(args.out), work=Path(args.work),
                core=Path(args.core), profile=args.profile, frames=args.frames, hold_max=args.hold_max,
                spawn=args.spawn))
    return 0
