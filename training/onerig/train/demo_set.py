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
Runs go two at a time (one core each); finished runs (metrics.json present) are skipped and
interrupted ones resume from their last epoch, so the command itself can be re-run to resume,
however it was stopped: its workers end with it (even after a `kill -9`, which it cannot
catch), a worker that dies makes it stop with the run named, and a run folder is trained by
one process at a time (loop.run_lock).
"""
from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
import traceback
from multiprocessing.connection import wait
from pathlib import Path

from onerig.errors import OneRigError
from onerig.files import write_text_atomic
from onerig.train.checkpoint import run_config, run_summary
from onerig.train.config import TrainConfig

TARGET_RIGS = ("R2", "R3", "R4", "R5")
CLUSTER_CHOICES = ("rbf", "vae", "dec")
ALIGN_WEIGHT = 1.0  # the study's alignment weight (the loss terms are normalised MSEs like the rest)


def _folder(cfg: TrainConfig) -> str:
    return str(Path(cfg.runs) / cfg.resolved().run_name())


def _ae(base: TrainConfig, rig: str, model: str = "fe-moe") -> TrainConfig:
    return dataclasses.replace(base, model=model, rig=rig, experiment="E0", subset=rig != "R1")


def stage0(base: TrainConfig) -> list[TrainConfig]:
    return [_ae(base, "R1"), _ae(base, "R1", "fs-moe")]


def stage1(base: TrainConfig, clusters=CLUSTER_CHOICES) -> list[TrainConfig]:
    models = ["fe-moe", "fs-moe", "fe-lstm"] + [f"fc-cat-{c}-moe" for c in clusters]
    e1 = [dataclasses.replace(base, model=m, rig="R1", experiment="E1",
                              ae_from=_folder(_ae(base, "R1", "fs-moe" if m == "fs-moe" else "fe-moe")))
          for m in models]
    return e1 + [_ae(base, rig) for rig in TARGET_RIGS]


def best_cluster(base: TrainConfig, clusters=CLUSTER_CHOICES) -> str:
    scores = {}
    for c in clusters:
        cfg = dataclasses.replace(base, model=f"fc-cat-{c}-moe", rig="R1", experiment="E1").resolved()
        m = run_summary(Path(base.runs) / cfg.run_name())
        scores[c] = m["final"]["val_recon"]
    return min(scores, key=scores.get)


def stage2(base: TrainConfig, cluster: str) -> list[TrainConfig]:
    def src(model):
        return _folder(dataclasses.replace(base, model=model, rig="R1", experiment="E1"))
    runs = []
    for rig in TARGET_RIGS:
        ae = _folder(_ae(base, rig))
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


def _finished(cfg: TrainConfig) -> bool:
    """Whether cfg's run has finished; TrainError if it finished with another config or from
    sources retrained since (it would not be the run the protocol asks for)."""
    from onerig.train.loop import TrainError, changed_sources, config_differences, source_digests
    resolved = cfg.resolved()
    run = Path(cfg.runs) / resolved.run_name()
    done = run_summary(run)
    if done is None:
        return False
    # a finished run counts only if it was trained with today's profile and options, from
    # the sources there are today
    diff = config_differences(run_config(run), resolved)
    if diff:
        raise TrainError(f"{run}: trained with a different config ({diff}); "
                         "move it away to retrain it, or use another --runs folder")
    changed = changed_sources(done["sources"], source_digests(resolved))
    if changed:
        raise TrainError(f"{run}: its {' and '.join(changed)} run was retrained since; "
                         "move it away to retrain it, or use another --runs folder")
    return True


def _run(cfg: TrainConfig) -> str:
    from onerig.train.loop import train
    return f"{train(cfg, progress=False).name}: trained"


def _exit_on_sigterm(signum, frame):
    raise SystemExit(f"stopped by signal {signum}")


def _exit_with(parent: int) -> None:
    """A worker's watch on the command that started it: once that is gone (a `kill -9` of it
    gives it no chance to stop its workers), the worker ends too, within a fraction of a
    second, instead of training on beside the command started again."""
    while os.getppid() == parent:
        time.sleep(0.2)
    os._exit(1)


def _worker(conn, parent: int) -> None:
    """Trains the configs the command sends over conn, one at a time, answering each with
    ("ok", message) or ("error", exception, traceback); ends when the pipe closes, or on
    SIGTERM, where it stands (cleanly: what it holds is released)."""
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    threading.Thread(target=_exit_with, args=(parent,), daemon=True).start()
    while True:
        try:
            cfg = conn.recv()
        except EOFError:
            return
        try:
            conn.send(("ok", _run(cfg)))
        except Exception as e:  # sent back whole: the command reports it as its own
            conn.send(("error", e if isinstance(e, OneRigError) else None, traceback.format_exc()))


def _died(cfg: TrainConfig, proc) -> OneRigError:
    from onerig.train.loop import TrainError
    proc.join(5)
    code = proc.exitcode
    how = f"killed by signal {-code}" if code is not None and code < 0 else f"exit code {code}"
    return TrainError(f"{_folder(cfg)}: the worker training it died ({how}); run train-set again to resume it")


def run_stage(cfgs: list[TrainConfig], workers: int) -> None:
    """Train cfgs on `workers` processes (each reused for several runs), in order; returns when
    all are done. A failed run or a dead worker stops the stage with its run named; whatever
    stops it (that, SIGTERM, Ctrl-C) stops the workers first, so none trains on."""
    # a `kill` of this command exits the `try`, whose `finally` stops the workers
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    done, todo = 0, []
    for cfg in cfgs:  # finished runs are told here, without starting a worker
        if _finished(cfg):
            done += 1
            print(f"[{done}/{len(cfgs)}] {Path(_folder(cfg)).name}: already trained", file=sys.stderr, flush=True)
        else:
            todo.append(cfg)
    ctx = mp.get_context("spawn")
    procs, conns, finished = [], [], False
    try:
        for _ in range(min(workers, len(todo))):
            here, there = ctx.Pipe()
            proc = ctx.Process(target=_worker, args=(there, os.getpid()), daemon=True)
            proc.start()
            there.close()  # the worker holds that end: its death closes the pipe
            procs.append(proc)
            conns.append(here)
        busy, idle = {}, list(range(len(procs)))
        while todo or busy:
            while todo and idle:
                i = idle.pop(0)
                busy[i] = todo.pop(0)
                try:
                    conns[i].send(busy[i])
                except OSError:  # the worker is gone
                    raise _died(busy[i], procs[i]) from None
            for c in wait([conns[i] for i in busy]):
                i = conns.index(c)
                cfg = busy.pop(i)
                try:
                    answer = c.recv()
                except EOFError:
                    raise _died(cfg, procs[i]) from None
                if answer[0] == "error":
                    if answer[1] is not None:
                        raise answer[1]
                    raise RuntimeError(f"{_folder(cfg)}: training failed in its worker:\n{answer[2]}")
                done += 1
                print(f"[{done}/{len(cfgs)}] {answer[1]}", file=sys.stderr, flush=True)
                idle.append(i)
        finished = True
    finally:
        for c in conns:
            c.close()  # an idle worker sees the pipe close and ends
        for proc in procs:
            if not finished:  # one may still be training: stopped where it is, resumable
                proc.terminate()
            proc.join(30)
            if proc.is_alive():
                proc.kill()
                proc.join()


def train_set_cli(args) -> int:
    base = TrainConfig(profile=args.profile, data=args.data, runs=args.runs, seed=args.seed,
                       precision=args.precision)
    run_stage(stage0(base), args.workers)
    clusters = tuple(args.clusters or CLUSTER_CHOICES)
    run_stage(stage1(base, clusters), args.workers)
    cluster = best_cluster(base, clusters)
    print(f"clustering layer for fc-cat: {cluster} (lowest validation reconstruction on R1)", file=sys.stderr)
    study = studies(base) if args.studies else []
    seeds = [s for s in dict.fromkeys(args.transfer_seeds or []) if s != base.seed]
    # the same runs with another seed, still from base's R1 sources and subset autoencoders
    study += [dataclasses.replace(r, seed=s) for s in seeds for r in stage2(base, cluster)]
    run_stage(stage2(base, cluster) + study, args.workers)

    def names(cfgs):
        return [c.resolved().run_name() for c in cfgs if c.experiment != "E0"]
    write_text_atomic(Path(args.runs) / "demo-set.json", json.dumps({
        "profile": args.profile, "fc_cat_cluster": cluster, "clusters_compared": list(clusters),
        "runs": names(stage1(base, clusters) + stage2(base, cluster)), "studies": names(study),
        "seed": base.seed, "transfer_seeds": seeds},
        indent=1) + "\n")
    return 0
