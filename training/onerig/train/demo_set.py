"""The models the demo ships, retrained by one command: `python -m onerig train-set`.

Stage 0 (E0, autoencoders): R1 fe-moe and fs-moe on the train split.
Stage 1 (R1, E1): fe-moe, fs-moe, fe-lstm and fc-cat-moe with each clustering layer (rbf,
vae, dec), each starting its autoencoder from stage 0 (fs-moe from its own); the clustering
layer with the lowest validation reconstruction is the one shipped. Alongside: fe-moe E0 of
R2-R5 on their 16 % subsets.
Stage 2 (R2-R5): fe-moe E2, E3, E4 and fc-cat-<best>-moe E3 (autoencoders from the rig's
subset E0); fs-moe E3 (its encoder is R1's, frozen; the decoder trains from scratch);
E3/E4 warm-started from stage 1.
Study (`--studies`; R2-R5, evaluated in the results table, not shipped): fe-moe E3 with the
latent alignment loss (TrainConfig.align_weight), to test whether an unaligned latent is why
warm loses to cold.
Transfer seeds (`--transfer-seeds S ...`; evaluated, not shipped): stage 2 again with each
extra seed, on the same R1 sources and subset autoencoders, so the warm-vs-cold table can be
read across seeds (a seed changes the new rig's initialisation, batches and windows).
Each stage's runs go on Ray, as the grid's do (onerig.train.runner: one CPU a run, `--workers`
CPUs on an embedded local instance, or a cluster's with `--address`); finished runs
(metrics.json present) are skipped and interrupted ones resume from their last epoch, so the
command itself can be re-run to resume, however it was stopped: its workers end with it (even
after a `kill -9`, which it cannot catch: Ray's fate sharing), a run that fails or whose worker
dies lets the stage's other runs finish and then stops the command with the run named, and a
run folder is trained by one process at a time (loop.run_lock).
"""
from __future__ import annotations

import dataclasses
import json
import signal
import sys
from pathlib import Path

from onerig.files import write_text_atomic
from onerig.train.checkpoint import run_summary
from onerig.train.config import TrainConfig
from onerig.train.runner import Job, finished, folder, line, run_jobs, start_ray, stop_ray

TARGET_RIGS = ("R2", "R3", "R4", "R5")
CLUSTER_CHOICES = ("rbf", "vae", "dec")
ALIGN_WEIGHT = 1.0  # the study's alignment weight (the loss terms are normalised MSEs like the rest)


def autoencoder(base: TrainConfig, rig: str, model: str = "fe-moe") -> TrainConfig:
    return dataclasses.replace(base, model=model, rig=rig, experiment="E0", subset=rig != "R1")


def stage0(base: TrainConfig) -> list[TrainConfig]:
    return [autoencoder(base, "R1"), autoencoder(base, "R1", "fs-moe")]


def stage1(base: TrainConfig, clusters=CLUSTER_CHOICES) -> list[TrainConfig]:
    models = ["fe-moe", "fs-moe", "fe-lstm"] + [f"fc-cat-{c}-moe" for c in clusters]
    e1 = [dataclasses.replace(base, model=m, rig="R1", experiment="E1",
                              ae_from=folder(autoencoder(base, "R1", "fs-moe" if m == "fs-moe" else "fe-moe")))
          for m in models]
    return e1 + [autoencoder(base, rig) for rig in TARGET_RIGS]


def best_cluster(base: TrainConfig, clusters=CLUSTER_CHOICES) -> str:
    scores = {}
    for c in clusters:
        cfg = dataclasses.replace(base, model=f"fc-cat-{c}-moe", rig="R1", experiment="E1").resolved()
        m = run_summary(Path(base.runs) / cfg.run_name())
        scores[c] = m["final"]["val_recon"]
    return min(scores, key=scores.get)


def stage2(base: TrainConfig, cluster: str) -> list[TrainConfig]:
    def src(model):
        return folder(dataclasses.replace(base, model=model, rig="R1", experiment="E1"))
    runs = []
    for rig in TARGET_RIGS:
        ae = folder(autoencoder(base, rig))
        runs.append(dataclasses.replace(base, model="fe-moe", rig=rig, experiment="E2", ae_from=ae))
        for e in ("E3", "E4"):
            runs.append(dataclasses.replace(base, model="fe-moe", rig=rig, experiment=e, warm_from=src("fe-moe"),
                                            ae_from=ae))
        fc = f"fc-cat-{cluster}-moe"
        runs.append(dataclasses.replace(base, model=fc, rig=rig, experiment="E3", warm_from=src(fc), ae_from=ae))
        runs.append(dataclasses.replace(base, model="fs-moe", rig=rig, experiment="E3", warm_from=src("fs-moe")))
    return runs


def studies(base: TrainConfig) -> list[TrainConfig]:
    # FE-MoE's stage-2 runs do not depend on the FC-CAT clustering layer, so any one will do here
    return [dataclasses.replace(r, align_weight=ALIGN_WEIGHT) for r in stage2(base, CLUSTER_CHOICES[0])
            if r.model == "fe-moe" and r.experiment == "E3"]


def _exit_on_sigterm(signum, frame):
    raise SystemExit(f"stopped by signal {signum}")


def run_stage(cfgs: list[TrainConfig], workers: int, address: str | None = None, gpus_per_run: float = 1.0) -> None:
    """Train cfgs on Ray (runner.run_jobs: one CPU each, `workers` CPUs on the local instance,
    started on the first stage with something to train); returns when all are done. A run
    that fails, or whose worker dies, stops the command once the others have finished."""
    from onerig.train.loop import TrainError
    jobs = [Job(c) for c in cfgs]
    done = {j.name for j in jobs if finished(j.cfg)}  # TrainError for a stale finished run
    if len(done) == len(jobs):  # nothing to train: told here, without starting Ray
        for k, j in enumerate(jobs, 1):
            print(f"[{k}/{len(jobs)}] {line({'run': j.name, 'status': 'trained', 'already': True})}", file=sys.stderr, flush=True)
        return
    start_ray(address, workers, "train-set", gpus=cfgs[0].device == "cuda")
    answers = run_jobs(jobs, done, cfgs[0].runs, evaluate=False, gpus_per_run=gpus_per_run)
    bad = [a for a in answers.values() if a["status"] != "trained"]
    if bad:
        raise TrainError("; ".join(f"{Path(cfgs[0].runs) / a['run']}: {a['why']}" for a in bad)
                         + "; run train-set again to resume")


def train_set_cli(args) -> int:
    base = TrainConfig(profile=args.profile, data=args.data, runs=args.runs, seed=args.seed,
                       precision=args.precision, device=getattr(args, "device", "cpu"))
    # a `kill` of this command exits the `try`, whose `finally` stops Ray and its workers
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    try:
        return _train_set(base, args)
    finally:
        stop_ray()


def _train_set(base: TrainConfig, args) -> int:
    address = getattr(args, "address", None)
    gpus = getattr(args, "gpus_per_run", 1.0)
    run_stage(stage0(base), args.workers, address, gpus)
    clusters = tuple(args.clusters or CLUSTER_CHOICES)
    run_stage(stage1(base, clusters), args.workers, address, gpus)
    cluster = best_cluster(base, clusters)
    print(f"clustering layer for fc-cat: {cluster} (lowest validation reconstruction on R1)", file=sys.stderr)
    study = studies(base) if args.studies else []
    seeds = [s for s in dict.fromkeys(args.transfer_seeds or []) if s != base.seed]
    # the same runs with another seed, still from base's R1 sources and subset autoencoders
    study += [dataclasses.replace(r, seed=s) for s in seeds for r in stage2(base, cluster)]
    run_stage(stage2(base, cluster) + study, args.workers, address, gpus)

    def names(cfgs):
        return [c.resolved().run_name() for c in cfgs if c.experiment != "E0"]
    write_text_atomic(Path(args.runs) / "demo-set.json", json.dumps({
        "profile": args.profile, "fc_cat_cluster": cluster, "clusters_compared": list(clusters),
        "runs": names(stage1(base, clusters) + stage2(base, cluster)), "studies": names(study),
        "seed": base.seed, "transfer_seeds": seeds},
        indent=1) + "\n")
    return 0
