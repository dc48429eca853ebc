"""Compact, committed checkpoints of the shipped models: `python -m onerig pack`.

Each shipped run becomes `<out>/<run>.pt`: fp16 weights, float32 normalisation buffers, the
model and training configs as JSON; nothing pickled (loads with weights_only=True). An E3 run's
frozen core is bit-identical to its source's, so it is stored once, in the source's file, and
the E3 file names it in `core_from`. Export reads these files, so it works on a fresh clone
without retraining.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import torch

from onerig.models.omg import OMG, OMGConfig
from onerig.train.loop import CHECKPOINT, load_checkpoint

CORE_PREFIXES = ("cost_enc.", "cluster.", "mogen.")


def shared_prefixes(model_config: dict) -> tuple[str, ...]:
    """State-dict prefixes an E3 run shares with its source (FS also shares its encoder)."""
    return CORE_PREFIXES + (("enc.",) if model_config["technique"] == "fs" else ())


def pack_run(run: Path, out: Path) -> Path:
    ck = load_checkpoint(run / CHECKPOINT)
    train_cfg = json.loads(ck["config"])
    model_cfg = json.loads(ck["model_config"])
    core_from = ""
    state = ck["model"]
    if train_cfg["experiment"] == "E3":
        core_from = Path(train_cfg["warm_from"]).name
        state = {k: v for k, v in state.items() if not k.startswith(shared_prefixes(model_cfg))}
    packed = {k: (v.half() if v.is_floating_point() and k not in ("mean", "std") else v) for k, v in state.items()}
    dst = out / f"{run.name}.pt"
    tmp = dst.with_name(dst.name + ".tmp")
    torch.save({"model_config": json.dumps(model_cfg), "train_config": json.dumps(train_cfg),
                "core_from": core_from, "state": packed}, tmp)
    os.replace(tmp, dst)
    return dst


def load_packed(path: str | Path) -> OMG:
    """A packed model as float32 OMG in eval mode (pulling a shared core from its source file)."""
    path = Path(path)
    p = torch.load(path, map_location="cpu", weights_only=True)
    cfg = json.loads(p["model_config"])
    state = dict(p["state"])
    if p["core_from"]:
        src = torch.load(path.with_name(f"{p['core_from']}.pt"), map_location="cpu", weights_only=True)
        state.update({k: v for k, v in src["state"].items() if k.startswith(shared_prefixes(cfg))})
    model = OMG(OMGConfig(**cfg))
    model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state.items()})
    return model.eval()


def pack_cli(args) -> int:
    runs, out = Path(args.runs), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = json.loads((runs / "demo-set.json").read_text())
    keep = [r for r in summary["runs"] if "fc-cat" not in r or f"fc-cat-{summary['fc_cat_cluster']}-" in r]
    total = 0
    for name in keep:
        dst = pack_run(runs / name, out)
        total += dst.stat().st_size
        print(f"{dst}: {dst.stat().st_size / 1e6:.2f} MB")
    print(f"{len(keep)} models, {total / 1e6:.1f} MB in {out}")
    return 0
