"""Benchmark: the bundled rigs adapted to R1's shipped core within a time budget.

    python benchmarks/bench_adapt.py [--rigs R2 R3 R4 R5] [--minutes 5] [--data data]
                                     [--runs runs/bench-adapt] [--out results/adapt-budget.json]

What issue's line it measures: R2-R5 adapted in 5 minutes on this machine from R1's model with
the 16 % subset. Per rig, timed from the start of its first stage, on every core, one rig at a
time (the machine should be otherwise idle): the autoencoder's E0 on the subset, then the
transfer (the profile's E4 of fe-moe: the core tuned too, on the long-hold data) from R1's
shipped core, its schedule fitted to what is left of the budget (loop.fit_schedule), with the
budget's training settings (`onerig.adapt.training_recipe`, what `adapt` trains a user's rig
with). Then packed with the step settings of the rig's shipped E4 (training/checkpoints:
position blend, aim) and scored on the pose the page draws, on the validation clips (where
settings are chosen) and the test clips (what is reported), against the data's own contact on
the same clips. A rig's runs are trained from scratch (its run folders are removed first); a rig
already in --out is skipped, so an interrupted benchmark goes on where it stopped (--force
measures every rig again). Prints one table; writes --out (JSON, one row per rig, with its seed).
"""
import argparse
import dataclasses
import json
import os
import shutil
import sys
import time
from pathlib import Path

import torch

from onerig.adapt import training_recipe
from onerig.data.dataset import HOLDS_FOLDER, dataset_path
from onerig.eval import evaluate
from onerig.files import write_text_atomic
from onerig.train.checkpoint import load_run
from onerig.train.config import TrainConfig
from onerig.train.fast import effective_precision
from onerig.train.loop import train
from onerig.train.pack import STEP_SETTINGS, pack_run

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINTS = ROOT / "training" / "checkpoints"
CORE = CHECKPOINTS / "R1-fe-moe-E1-cpu-s2021.pt"
MARGIN_S = 10.0


def shipped_settings(rig: str) -> dict:
    """The step settings of the rig's shipped E4 (what the default view steps it with)."""
    cfg = json.loads(torch.load(CHECKPOINTS / f"{rig}-fe-moe-E4-cpu-s2021.pt", map_location="cpu",
                                weights_only=True)["model_config"])
    return {k: cfg[k] for k in STEP_SETTINGS if k in cfg}


def share(res: dict) -> tuple[float, float]:
    """(reactive contact, its ground truth) of an evaluation."""
    return res["reactive"]["contact_accuracy"], res["closed_loop"]["contact_accuracy_ground_truth"]


def adapt_rig(rig: str, minutes: float, data: str, runs: Path, seed: int) -> dict:
    cores = os.cpu_count() or 1
    ae = TrainConfig(model="fe-moe", rig=rig, experiment="E0", subset=True, data=data, runs=str(runs), seed=seed)
    tr = TrainConfig(model="fe-moe", rig=rig, experiment="E4", data=data, runs=str(runs), seed=seed, warm_from=str(CORE))
    recipe = training_recipe(minutes, ae, tr)
    ae, tr = dataclasses.replace(ae, **recipe["ae"]), dataclasses.replace(tr, **recipe["transfer"])
    for cfg in (ae, tr):
        shutil.rmtree(runs / cfg.run_name(), ignore_errors=True)
    t0 = time.monotonic()
    deadline = t0 + 60.0 * minutes
    ae_run = train(ae, progress=False, threads=cores)
    t_ae = time.monotonic() - t0
    tr = dataclasses.replace(tr, ae_from=str(ae_run))
    # the deadline a few seconds early: the last epoch ends and writes its checkpoint within the budget
    tr_run = train(tr, progress=False, deadline=deadline - MARGIN_S, threads=cores, fit=True)
    whole = time.monotonic() - t0
    ck = torch.load(tr_run / "checkpoint.pt", map_location="cpu", weights_only=True)
    fitted = json.loads(ck["config"])
    (runs / "packed").mkdir(parents=True, exist_ok=True)
    settings = shipped_settings(rig)
    packed = pack_run(tr_run, runs / "packed", **settings)
    model, train_cfg = load_run(packed)
    row = {"rig": rig, "seed": seed, "minutes": minutes, "cores": cores,
           "precision": effective_precision(tr.resolved().precision), "recipe": recipe,
           "ae_seconds": round(t_ae, 1), "seconds": round(whole, 1), "epochs": int(ck["epoch"]),
           "epochs_fitted": int(fitted["epochs"]), "epochs_planned": tr.resolved().epochs,
           "step_settings": settings}
    for split in ("val", "test"):
        res = evaluate(model, dataset_path(data, train_cfg["rig"]), split, drawn=True)
        reactive, truth = share(res)
        cl = res["closed_loop"]
        row[split] = {"reactive": round(reactive, 4), "ground_truth": round(truth, 4),
                      "share": round(reactive / truth, 4), "clip_schedule": round(cl["contact_accuracy"], 4),
                      "hand_jerk_m_s3": round(cl["hand_jerk_m_s3"], 1), "foot_skating_m": round(cl["foot_skating"], 5),
                      "bone_length_error_m": cl["bone_length_error_m"]}
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rigs", nargs="+", default=["R2", "R3", "R4", "R5"])
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--data", default="data")
    ap.add_argument("--runs", type=Path, default=Path("runs/bench-adapt"))
    ap.add_argument("--out", type=Path, default=Path("results/adapt-budget.json"))
    ap.add_argument("--seed", type=int, default=2021)
    ap.add_argument("--force", action="store_true", help="measure rigs already in --out again")
    args = ap.parse_args()
    for rig in args.rigs:  # E0 and the evaluation on the thesis's data, the transfer on the long holds
        holds = str(Path(args.data) / HOLDS_FOLDER)
        for folder, extra in ((args.data, ""), (holds, f" --hold-max 90 --out {holds}")):
            if not dataset_path(folder, rig).is_file():
                print(f"error: {dataset_path(folder, rig)}: missing; generate it with "
                      f"`python -m onerig data --rig {rig}{extra}`", file=sys.stderr)
                return 2
    rows = json.loads(args.out.read_text())["rows"] if args.out.is_file() else []
    if args.force:
        rows = [r for r in rows if r["rig"] not in args.rigs]
    for rig in args.rigs:
        if any(r["rig"] == rig and r["minutes"] == args.minutes and r["seed"] == args.seed for r in rows):
            print(f"{rig}: in {args.out} already (--force measures it again)", file=sys.stderr)
            continue
        print(f"{rig}: adapting within {args.minutes:g} minutes ...", file=sys.stderr, flush=True)
        rows.append(adapt_rig(rig, args.minutes, args.data, args.runs, args.seed))
        args.out.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(args.out, json.dumps({"command": "python benchmarks/bench_adapt.py " + " ".join(sys.argv[1:]),
                                                "rows": rows}, indent=1) + "\n")
    print("| rig | seed | budget | E0 | transfer epochs (fitted / planned) | whole | test reactive / ground truth | "
          "share | validation share | clip schedule | hand jerk | foot skating |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if r["rig"] not in args.rigs:
            continue
        t, v = r["test"], r["val"]
        print(f"| {r['rig']} | {r['seed']} | {r['minutes']:g} min | {r['ae_seconds']:.0f} s | {r['epochs']} "
              f"({r['epochs_fitted']} / {r['epochs_planned']}) | {r['seconds']:.0f} s | {t['reactive']:.3f} / "
              f"{t['ground_truth']:.3f} | {t['share']:.1%} | {v['share']:.1%} | {t['clip_schedule']:.3f} | "
              f"{t['hand_jerk_m_s3']:.0f} m/s³ | {1000 * t['foot_skating_m']:.1f} mm |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
