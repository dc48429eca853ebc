"""Benchmark: training frames/s of the float32 step and of the fast (bf16, compiled) step.

    python benchmarks/bench_train.py [--data data] [--batches 5] [--repeats 3] [--threads 1] [--pair] [--models ...]

For fe-moe, fe-lstm and fc-cat-rbf-moe on R1 at the cpu profile's batch shapes (32 clips cut
into 13-frame windows; fe-moe and FC-CAT train a quarter of them, 184 windows, fe-lstm all
736), the same full training step on each path: the rollout over 12 frames at full
autoregression (the profile's from epoch 2), the autoencoder loss, backward, AdamW (fused on
the fast path, as train() uses it). fp32 is loop.rollout_window, today's step; fast is
onerig.train.fast.FastRollout. Both measured one after the other in one run, on the same
batches of R1's training clips (--data; random features of R1's size where R1.npz is
missing), alternating between the paths --repeats times; the best timing of each is printed.
The fast path's first step, which compiles it, is timed on its own ("compile"; the compiled
code is cached on disk, so a second run of the benchmark compiles much less).
--pair runs the whole measurement in two processes at once, one thread each: the layout
train-set trains in (two runs side by side on the two cores), where each run's step shares the
memory system with its neighbour's. Each process prints its lines; the final ratio is of the two
processes' summed frames/s. Without --pair the machine should be otherwise idle.
Target: fast / fp32 >= 3x for fe-moe.
"""
import argparse
import copy
import multiprocessing as mp
import time
from pathlib import Path

import torch

from onerig.models import build
from onerig.rigs import load_rig
from onerig.train.fast import FastRollout, bf16_supported
from onerig.train.loop import kept_windows, rollout_window, windows
from onerig.train.config import TrainConfig

MODELS = {"fe-moe": 0.25, "fe-lstm": 1.0, "fc-cat-rbf-moe": 0.25}  # model -> window fraction


def batches(data: Path, n: int, fraction: float, feats: int):
    """n batches of windows as train() cuts them (32 clips, 13-frame windows, `fraction` kept)
    -> (batches, where they came from, R1's (mean, std) or None)."""
    gen = torch.Generator().manual_seed(0)
    path = data / "R1.npz"
    if path.exists():
        from onerig.data.dataset import load_dataset
        d = load_dataset(path)
        x = torch.from_numpy(d["X"][d["split"] == 0])
        source = f"{path}"
    else:
        x, source = torch.randn(32 * n, 300, feats, generator=gen) * 0.5, "random features"
    out = []
    for b in range(n):
        w = windows(x[torch.randperm(len(x), generator=gen)[:32]], 13)
        out.append(w[kept_windows(len(w), TrainConfig(window_fraction=fraction), gen)])
    return out, source, (d["mean"], d["std"]) if path.exists() else None


def timed(step, ws) -> float:
    """Training frames/s of step over the batches ws."""
    t0 = time.perf_counter()
    for w in ws:
        step(w)
    return sum(w.shape[0] * (w.shape[1] - 1) for w in ws) / (time.perf_counter() - t0)


def measure(name: str, data: str, n_batches: int, repeats: int, threads: int, tag: str = "") -> dict:
    """{path: best training frames/s} of one model on both paths, printing one line per path."""
    torch.set_num_threads(threads)
    rig = load_rig("R1")
    torch.manual_seed(0)
    model = build(name, rig.num_joints, rig.selected_joints, rig.key_joints)
    ws, source, stats = batches(Path(data), n_batches, MODELS[name], model.mean.numel())
    if stats is not None:
        model.set_stats(*stats)
    steps, first = {}, {}
    for path in ("fp32", "fast"):
        m = copy.deepcopy(model)  # the same initial weights on both paths
        opt = torch.optim.AdamW(m.parameters(), lr=1e-3, fused=True if path == "fast" else None)
        fast = FastRollout(m, ae_weight=1.0) if path == "fast" else None
        gen = torch.Generator().manual_seed(0)

        def step(w, m=m, opt=opt, fast=fast, gen=gen):
            if fast is not None:
                recon, reg, _ = fast(w, 1.0, gen)
            else:
                recon, reg, _ = rollout_window(m, w, 1.0, gen, ae_weight=1.0)
            loss = recon + sum(reg.values(), torch.zeros(()))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        t0 = time.perf_counter()
        step(ws[0])  # the fast path compiles here
        first[path] = time.perf_counter() - t0
        step(ws[-1])
        steps[path] = step
    fps = dict.fromkeys(steps, 0.0)
    for _ in range(repeats):  # alternating, so both see the machine's load alike
        for path in steps:
            fps[path] = max(fps[path], timed(steps[path], ws))
    for path in steps:
        print(f"{tag}{name:>15} {path:>4}: {fps[path]:8.0f} training frames/s ({len(ws[0])} windows x 12 frames, "
              f"{threads} thread{'s' if threads > 1 else ''}, first step {first[path]:.1f} s"
              f"{' (compile)' if path == 'fast' else ''})", flush=True)
    print(f"{tag}{name:>15}       fast / fp32 = {fps['fast'] / fps['fp32']:.1f}x", flush=True)
    fps["source"] = source
    return fps


def _paired(args) -> dict:
    """measure() in one of --pair's two processes, both starting their timings together."""
    barrier, k, *rest = args
    barrier.wait()
    return measure(*rest, tag=f"[run {k}] ")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="data", help="folder with R1.npz (default: data/)")
    p.add_argument("--batches", type=int, default=5, help="timed batches per model, path and repeat")
    p.add_argument("--repeats", type=int, default=3, help="timings per path, alternating; the best is printed")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1, as train-set's runs)")
    p.add_argument("--pair", action="store_true", help="two processes at once, as train-set's two runs")
    p.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    a = p.parse_args()
    if not bf16_supported():
        print("note: no bf16 support on this CPU (or ONERIG_NO_BF16 set); train() would use fp32 here")
    res = {}
    for name in a.models:
        if a.pair:
            ctx = mp.get_context("spawn")
            with ctx.Manager() as mgr, ctx.Pool(2) as pool:
                barrier = mgr.Barrier(2)
                runs = pool.map(_paired, [(barrier, k, name, a.data, a.batches, a.repeats, a.threads) for k in (1, 2)])
            fps = {path: sum(r[path] for r in runs) for path in ("fp32", "fast")}
            fps["source"] = runs[0]["source"]
            print(f"{'both runs':>15}       fast / fp32 = {fps['fast'] / fps['fp32']:.1f}x", flush=True)
        else:
            fps = measure(name, a.data, a.batches, a.repeats, a.threads)
        res[name] = fps
    layout = "two runs at once, 1 thread each" if a.pair else f"one run, {a.threads} thread{'s' if a.threads > 1 else ''}"
    print(f"data: {res[a.models[0]]['source']}; best of {a.repeats} timings of {a.batches} batches per path; {layout}")
    if "fe-moe" in res:
        print(f"fast / fp32 = {res['fe-moe']['fast'] / res['fe-moe']['fp32']:.1f}x (fe-moe; target >= 3x)")


if __name__ == "__main__":
    main()
