"""The thesis's experiments E0-E5 as one grid of runs on Ray: `python -m onerig grid`.

The grid (thesis 4.4), per seed:
  E0  the autoencoders: R1 on its train split, R2-R5 on their 16 % subsets, each for the
      full-pose encoder (fe-moe's, shared by FE and FC) and for FS's six-joint one
  E1  every registry model (onerig.models.REGISTRY: FE, FC-IN and FC-CAT with each clustering
      layer RBF / VAE / DEC, FS; each with MoGen MoE and LSTM: 16 models) on R1, its
      autoencoder from R1's E0
  E2  the same 16 on R2-R5, cold (autoencoder from the rig's subset E0)
  E3  warm from the model's R1 E1, core frozen; E4 the same, everything trains
  E5  is the FS rows of E1-E4 (the reduced feature set); the tables label them so.
FS's E3/E4 take R1's encoder with the core and train the decoder from scratch, as train-set
does. 10 + 16 x 13 = 218 runs a seed.

The runs go on Ray through onerig.train.runner, train-set's scheduler too: each a task of
one CPU, started once the runs it needs have trained, followed by an evaluation task on its
rig's test clips (cached in the run folder); run folders are the unit of resume; a failed run
is reported with its log's tail, the runs that need it are skipped, the rest go on. Results
(results/grid.md, .json) are rewritten as each evaluation lands; the plots are
`python -m onerig results --grid`'s.
"""
from __future__ import annotations

import dataclasses
import fnmatch
import sys
import time

from onerig.errors import OneRigError
from onerig.models import REGISTRY, parse_name
from onerig.train.config import TrainConfig
from onerig.train.demo_set import TARGET_RIGS, autoencoder
from onerig.train.runner import Job, finished, folder, run_jobs, start_ray, stop_ray


def ae_model(model: str) -> str:
    """The E0 run whose encoder/decoder `model` starts from: FS's reads six joints, the rest the
    full pose (the autoencoder does not depend on the clustering layer or the MoGen)."""
    return "fs-moe" if parse_name(model)["technique"] == "fs" else "fe-moe"


def plan(base: TrainConfig, seeds: list[int], models=REGISTRY) -> list[Job]:
    """The grid's runs in an order that puts every run after its needs."""
    jobs = []
    for seed in seeds:
        b = dataclasses.replace(base, seed=seed)
        aes = {(rig, m): autoencoder(b, rig, m) for rig in ("R1", *TARGET_RIGS) for m in sorted({ae_model(x) for x in models})}
        jobs += [Job(c) for c in aes.values()]
        e1 = {}
        for m in models:
            ae = aes[("R1", ae_model(m))]
            e1[m] = Job(dataclasses.replace(b, model=m, rig="R1", experiment="E1", ae_from=folder(ae)),
                        (ae.resolved().run_name(),))
        jobs += e1.values()
        for rig in TARGET_RIGS:
            for m in models:
                ae = aes[(rig, ae_model(m))]
                ae_need = (ae.resolved().run_name(),)
                jobs.append(Job(dataclasses.replace(b, model=m, rig=rig, experiment="E2", ae_from=folder(ae)), ae_need))
                fs = ae_model(m) == "fs-moe"  # FS: R1's encoder comes with the warm start
                for e in ("E3", "E4"):
                    cfg = dataclasses.replace(b, model=m, rig=rig, experiment=e, warm_from=folder(e1[m].cfg),
                                              ae_from=None if fs else folder(ae))
                    jobs.append(Job(cfg, (e1[m].name,) + (() if fs else ae_need)))
    return jobs


def select(jobs: list[Job], patterns: list[str] | None) -> list[Job]:
    """The jobs whose run name matches one of the shell-style patterns, with every run they need
    (transitively); all of them without patterns."""
    if not patterns:
        return jobs
    by = {j.name: j for j in jobs}
    want = {j.name for j in jobs if any(fnmatch.fnmatchcase(j.name, p) for p in patterns)}
    if not want:
        raise OneRigError(f"grid: --only {' '.join(patterns)} matches no run of the grid")
    todo = list(want)
    while todo:
        for n in by[todo.pop()].needs:
            if n not in want:
                want.add(n)
                todo.append(n)
    return [j for j in jobs if j.name in want]


def grid_cli(args) -> int:
    base = TrainConfig(profile=args.profile, data=args.data, runs=args.runs, precision=args.precision,
                       device=args.device)
    seeds = list(dict.fromkeys(args.seeds or [2021]))
    jobs = select(plan(base, seeds), args.only)
    # before anything starts: TrainError for a finished run of another config or stale sources
    done = {j.name for j in jobs if finished(j.cfg)}
    t0 = time.monotonic()
    start_ray(args.address, args.cpus, gpus=args.device == "cuda" and len(done) < len(jobs))
    try:
        answers = run_jobs(jobs, done, args.runs, args.data, args.out, args.cpus_per_run,
                           gpus_per_run=args.gpus_per_run)
    except KeyboardInterrupt:  # the workers stop with the instance; every run resumes
        print("grid: interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    finally:
        stop_ray()
    bad = {s: [n for n, a in answers.items() if a["status"] == s] for s in ("failed", "skipped")}
    print(f"grid: {len(answers) - len(bad['failed']) - len(bad['skipped'])} of {len(jobs)} runs done in "
          f"{time.monotonic() - t0:.0f} s"
          + "".join(f"; {len(v)} {s}: {', '.join(v)}" for s, v in bad.items() if v)
          + ("; run the same command again to resume them" if bad["failed"] else ""), file=sys.stderr)
    return 1 if bad["failed"] or bad["skipped"] else 0
