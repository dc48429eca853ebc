"""`python -m onerig data`: generate the datasets of several rigs in parallel, with progress.

The driver of data/dataset.py (which defines one rig's file) and data/report.py (its quality
report): one process per rig, each writing its file atomically, so an interrupted run resumes
rig by rig (a file generated with the same settings is kept).
"""
from __future__ import annotations

import os
import queue as queues
import sys
import time
from pathlib import Path

import torch

from onerig.data.dataset import config_hash, dataset_path, existing_hash, generate_rig, save_dataset
from onerig.data.features import num_features
from onerig.data.reaching import ReachConfig
from onerig.rigs import RigError, load_rig


def _run_one(job):
    """Worker: generate, save, report one rig. job = (rig name/path, cfg, out dir, report, queue)."""
    name, cfg, out, report, force, queue = job
    torch.set_num_threads(1)  # one core per rig process
    rig = load_rig(name)
    path = dataset_path(out, rig.name)
    shape = (cfg.clips, cfg.frames, num_features(rig))
    if not force and path.exists() and existing_hash(path) == config_hash(rig, cfg):
        queue.put((rig.name, cfg.frames, "kept"))
        return rig.name, "kept", 0.0, shape
    t0 = time.time()
    last = [0]

    def progress(done, total):
        queue.put((rig.name, done - last[0], None))
        last[0] = done

    arrays = generate_rig(rig, cfg, progress)
    save_dataset(path, arrays)
    if report:
        from onerig.data.report import write_report
        write_report(path, arrays)
    return rig.name, "generated", time.time() - t0, shape


def generate_cli(args) -> int:
    import multiprocessing as mp

    from tqdm import tqdm

    from onerig.rigs import BUILTIN

    names = list(BUILTIN) if args.all else args.rig
    for n in names:
        load_rig(n)  # fail fast, one line, before any work
    if args.clips < 1:
        raise RigError(f"--clips: must be at least 1 (got {args.clips})")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if problem := ReachConfig.hold_max_problem(args.hold_max):
        raise RigError(f"--hold-max: {problem}")
    cfg = ReachConfig(clips=args.clips, seed=args.seed, spawn=args.spawn, hold_frames_max=args.hold_max)
    workers = args.workers or min(len(names), os.cpu_count() or 1)
    t0 = time.time()
    ctx = mp.get_context("spawn")
    with ctx.Manager() as mgr:
        queue = mgr.Queue()
        jobs = [(n, cfg, out, not args.no_report, args.force, queue) for n in names]
        bar = tqdm(total=len(names) * cfg.frames, unit="frame-steps", desc="generating", file=sys.stderr)
        with ctx.Pool(workers) as pool:
            res = pool.map_async(_run_one, jobs)
            while not res.ready() or not queue.empty():
                try:
                    rig, n, _ = queue.get(timeout=0.2)
                    bar.update(n)
                    bar.set_postfix_str(rig)
                except queues.Empty:
                    pass
            results = res.get()
        bar.close()
    total = time.time() - t0
    frames = 0
    for name, status, secs, (n, t, f) in results:
        frames += n * t
        print(f"{dataset_path(out, name)}: {status}, {n} clips x {t} frames x {f} features"
              + (f" in {secs:.1f} s" if status == "generated" else ""))
    print(f"total {total:.1f} s for {frames} frames: {frames / total:.0f} frames/s "
          f"({frames / 60.0 / total:.0f}x real time at 60 fps)")
    return 0
