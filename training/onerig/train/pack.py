"""Compact, committed checkpoints of the shipped models: `python -m onerig pack`.

Each shipped run becomes `<out>/<run>.pt`: weight matrices as int8 with one fp16 scale per row
(symmetric, over the last axis), other floats as fp16, the normalisation buffers as float32,
the model and training configs as JSON; nothing pickled (loads with weights_only=True). int8
is what fits the 24 shipped models in the 40 MB budget (fp16 alone would need about 48 MB);
the LSTM's gate matrices stay fp16 because the LSTM is the most sensitive to rounding.
`checkpoint.unpack_state` is the one dequantisation: loading (`checkpoint.load_run`) and the exported
ONNX graphs (which keep the int8 tensors and dequantise in-graph) use it, so both compute with the same floats. An E3 run's
frozen core is bit-identical to its source's, so it is stored once, in the source's file, and
the E3 file names it in `core_from`. Export reads these files, so it works on a fresh clone
without retraining.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import torch

from onerig.train.checkpoint import (CHECKPOINT, CONFIG_RULES, CheckpointError, deployed_state, is_packed, load_checkpoint,
                                     run_config, run_summary, shared_prefixes)

INT8_MIN_SIZE = 4096  # smaller tensors (biases, gate layers) stay fp16: int8 would save little


def pack_tensor(key: str, v: torch.Tensor):
    """-> (stored tensor, fp16 row scales or None)."""
    if not v.is_floating_point() or key in ("mean", "std"):
        return v, None
    if v.dim() >= 2 and v.numel() >= INT8_MIN_SIZE and ".lstm." not in key:
        scale = (v.abs().amax(-1, keepdim=True) / 127).clamp_min(1e-12).half()
        return torch.round(v / scale.float()).clamp(-127, 127).to(torch.int8), scale
    return v.half(), None


def pack_run(run: Path, out: Path, **settings) -> Path:
    """settings: the step's inference settings to pack with (STEP_SETTINGS; None: as trained)."""
    ck = load_checkpoint(run / CHECKPOINT)
    train_cfg = json.loads(ck["config"])
    model_cfg = json.loads(ck["model_config"])
    model_cfg.update(step_settings(**settings))
    core_from = ""
    state = deployed_state(ck)
    if train_cfg["experiment"] == "E3":
        # the source run's name (a run folder, or a packed checkpoint file named after its run)
        core_from = Path(train_cfg["warm_from"]).name.removesuffix(".pt")
        state = {k: v for k, v in state.items() if not k.startswith(shared_prefixes(model_cfg))}
    packed, scales = {}, {}
    for k, v in state.items():
        packed[k], sc = pack_tensor(k, v)
        if sc is not None:
            scales[k] = sc
    commit = (run_summary(run) or {}).get("commit", "")
    dst = out / f"{run.name}.pt"
    tmp = dst.with_name(dst.name + ".tmp")
    torch.save({"model_config": json.dumps(model_cfg), "train_config": json.dumps(train_cfg),
                "core_from": core_from, "commit": commit, "state": packed, "scales": scales}, tmp)
    os.replace(tmp, dst)
    return dst


# OMGConfig fields that change how a trained model steps, not its weights: settable on packed files
STEP_SETTINGS = ("position_blend", "aim_gain", "aim_limit", "aim_integral")


def step_settings(**settings) -> dict:
    """The inference settings of a packed model's step that are given (not None; STEP_SETTINGS),
    checked: a CheckpointError names the one out of range."""
    given = {k: v for k, v in settings.items() if v is not None}
    for k, v in given.items():
        test, what = CONFIG_RULES[k]
        if not test(v, {}):
            raise CheckpointError(f"pack: --{k.replace('_', '-')} must be {what}, got {v}")
    return given


def set_step_settings(packed: Path, **settings) -> None:
    """Rewrite a packed checkpoint's model config with the given inference settings (the weights
    are untouched). Atomic: the file is whole, old or new."""
    settings = step_settings(**settings)
    p = load_checkpoint(packed)
    if not is_packed(p):
        raise CheckpointError(f"{packed}: not a packed checkpoint (no state/scales)")
    cfg = json.loads(p["model_config"])
    cfg.update(settings)
    p["model_config"] = json.dumps(cfg)
    tmp = packed.with_name(packed.name + ".tmp")
    torch.save(p, tmp)
    os.replace(tmp, packed)


def runs_to_pack(runs: Path) -> list[str]:
    """The run folders of `runs` that pack packs: a train-set's shipped runs (its demo-set.json),
    else every finished run there but the autoencoders' E0 (which ship inside the runs that
    start from them), e.g. a folder of `train` runs."""
    summary_file = runs / "demo-set.json"
    if summary_file.exists():
        summary = json.loads(summary_file.read_text())
        return [r for r in summary["runs"] if "fc-cat" not in r or f"fc-cat-{summary['fc_cat_cluster']}-" in r]
    keep = sorted(d.name for d in runs.glob("*") if run_summary(d) is not None and run_config(d)["experiment"] != "E0")
    if not keep:
        raise CheckpointError(f"{runs}: nothing to pack (no demo-set.json, and no finished run of a trained model)")
    return keep


def pack_cli(args) -> int:
    settings = step_settings(**{k: getattr(args, k, None) for k in STEP_SETTINGS})
    if args.packed:  # only the settings, on files already packed
        if not settings:
            raise CheckpointError("pack: --packed rewrites the --position-blend, --aim-gain, --aim-limit or --aim-integral of packed "
                                  "files; give one")
        for f in args.packed:
            set_step_settings(Path(f), **settings)
            print(f"{f}: " + ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in settings.items()))
        return 0
    runs, out = Path(args.runs), Path(args.out)
    keep = runs_to_pack(runs)
    out.mkdir(parents=True, exist_ok=True)
    total = 0
    for name in keep:
        dst = pack_run(runs / name, out, **settings)
        total += dst.stat().st_size
        print(f"{dst}: {dst.stat().st_size / 1e6:.2f} MB")
    print(f"{len(keep)} models, {total / 1e6:.1f} MB in {out}")
    return 0
