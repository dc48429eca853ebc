"""Benchmark: the wall time of `python -m onerig train-set` on this machine, predicted from a
short run of every one of its runs.

    python benchmarks/bench_set.py [--profile cpu] [--epochs 3] [--workers 2] [--studies]

Trains each run of the set for --epochs epochs in a temporary folder, stage by stage and
--workers at a time as train-set does (so every epoch is timed with other runs beside it). A
run's full time is predicted as its short run's wall time (start-up, data, checkpoints) plus the
profile's remaining epochs times its last epoch; the set's wall time by replaying train-set's
schedule (stages one after the other; within a stage each run goes to the first free worker, in
the stage's order). Prints every run and the total against the target: <= 90 minutes for cpu.
The default 3 epochs put the last one at the profile's full autoregression, like the rest.
"""
import argparse
import csv
import dataclasses
import multiprocessing as mp
import os
import sys
import tempfile
import time

from onerig.train import demo_set
from onerig.train.config import TrainConfig
from onerig.train.loop import train

TARGET_MIN = 90


def timed(args):
    cfg, epochs = args
    t0 = time.perf_counter()
    run = train(dataclasses.replace(cfg, epochs=epochs), progress=False)
    wall = time.perf_counter() - t0
    with open(run / "loss.csv") as f:
        last = float(list(csv.DictReader(f))[-1]["seconds"])
    full = cfg.resolved().epochs
    return run.name, full, last, wall + (full - epochs) * last


def replay(predicted: list[float], workers: int) -> float:
    free = [0.0] * workers
    for p in predicted:
        i = free.index(min(free))
        free[i] += p
    return max(free)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--profile", default="cpu")
    p.add_argument("--data", default="data")
    p.add_argument("--epochs", type=int, default=3)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--studies", action="store_true", help="include the latent-alignment study")
    a = p.parse_args()
    os.environ.setdefault("ONERIG_THREADS", "1")
    total, core = 0.0, 0.0
    with tempfile.TemporaryDirectory() as tmp, mp.get_context("spawn").Pool(a.workers) as pool:
        base = TrainConfig(profile=a.profile, data=a.data, runs=tmp)
        stages = [("stage 0", lambda: demo_set.stage0(base)), ("stage 1", lambda: demo_set.stage1(base)),
                  ("stage 2", lambda: demo_set.stage2(base, demo_set.best_cluster(base))
                   + (demo_set.studies(base) if a.studies else []))]
        for label, cfgs in stages:
            cfgs = cfgs()
            # one run per task, handed to whichever worker is free, as train-set's pool does
            rows = pool.map(timed, [(c, min(a.epochs, c.resolved().epochs)) for c in cfgs], chunksize=1)
            wall = replay([r[3] for r in rows], a.workers)
            total += wall
            core += sum(r[3] for r in rows)
            for name, full, last, pred in rows:
                print(f"  {name:44s} {full:4d} epochs x {last:6.1f} s -> {pred / 60:5.1f} min", file=sys.stderr)
            print(f"{label}: {len(rows)} runs, {sum(r[3] for r in rows) / 60:.1f} core-min, "
                  f"{wall / 60:.1f} min on {a.workers} workers", flush=True)
        pool.close()  # let the workers exit on their own (terminating them leaks their semaphores)
        pool.join()
    print(f"benchmark: train-set --profile {a.profile}{' --studies' if a.studies else ''} predicted "
          f"{total / 60:.1f} min on {a.workers} workers ({core / 60:.1f} core-min), target <= {TARGET_MIN} min: "
          f"{'met' if total / 60 <= TARGET_MIN else 'NOT met'}")


if __name__ == "__main__":
    main()
