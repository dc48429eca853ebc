"""Benchmark: training frames/s of the summed-expert MoE vs per-sample weight blending.

    python benchmarks/bench_moe.py [--rig R1] [--batches 3] [--threads 2]

Same model (fe-moe, thesis config), same batch (32 clips -> 736 windows of 13 frames, random
features of the rig's size), same full training step (forward over 12 frames, backward, AdamW),
measured one after the other in one run. Target: summed >= 5x faster.
"""
import argparse
import time

import torch

from onerig.models import build
from onerig.rigs import load_rig
from onerig.train.loop import rollout_window


def frames_per_s(model, w, batches):
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    rollout_window(model, w[:64], 0.0, None)  # warm-up
    t0 = time.perf_counter()
    for _ in range(batches):
        recon, _, _ = rollout_window(model, w, 0.5, torch.Generator().manual_seed(0))
        opt.zero_grad()
        recon.backward()
        opt.step()
    return batches * w.shape[0] * (w.shape[1] - 1) / (time.perf_counter() - t0)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rig", default="R1")
    p.add_argument("--batches", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    rig = load_rig(a.rig)
    torch.manual_seed(0)
    model = build("fe-moe", rig.num_joints, rig.selected_joints, rig.key_joints)
    f = model.mean.numel()
    w = torch.randn(736, 13, f) * 0.1
    res = {}
    for form in ("summed", "blended"):
        model.mogen.blend_weights = form == "blended"
        res[form] = frames_per_s(model, w, a.batches)
        print(f"{form:>8}: {res[form]:8.0f} training frames/s ({a.rig}, 736 windows x 12 steps, {a.threads} threads)")
    print(f"summed / blended = {res['summed'] / res['blended']:.1f}x (target >= 5x)")


if __name__ == "__main__":
    main()
