"""Checkpoint files and run folders: the one place that reads them.

Two forms of checkpoint exist, and `load_run` takes either (or a run folder):
  - a run's `checkpoint.pt` (train/loop.py writes it after every epoch): the training and model
    configs as JSON, the trained weights ("model"), the moving average when the run kept one
    ("ema"), optimiser, scheduler and random states;
  - a packed checkpoint (train/pack.py, committed in training/checkpoints/, what export turns
    into the page's models): the configs, the deployed weights as int8 with fp16 row scales
    or fp16 ("state", "scales"), and for an E3 run the name of the source whose file holds its
    frozen core ("core_from").
Both hold only tensors and plain data: they load with torch.load(weights_only=True).

A run's checkpoint is written atomically (files.write_atomic), the one it replaces kept as
`checkpoint.prev.pt` until the run finishes; a run resumes from `checkpoint.pt` or, when that
is missing or unreadable, from the previous one (resume_checkpoint).
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import sys
from pathlib import Path

import torch

from onerig.errors import OneRigError
from onerig.files import write_atomic
from onerig.models.omg import OMG, OMGConfig

CHECKPOINT = "checkpoint.pt"  # a run folder's checkpoint
PREVIOUS = "checkpoint.prev.pt"  # the checkpoint before it, kept while the run trains
# tests only: "<run folder name>:<epoch>" makes the process kill itself (SIGKILL) half way
# through writing that epoch's checkpoint
KILL_MID_WRITE = "ONERIG_TEST_KILL_IN_CHECKPOINT"
CONFIG = "config.json"  # a run folder's {"train": TrainConfig, "model": OMGConfig}
METRICS = "metrics.json"  # written when a run has finished: its final epoch, sources, commit
CORE_PREFIXES = ("cost_enc.", "cluster.", "mogen.")


class CheckpointError(OneRigError):
    """A path is not a run folder or a checkpoint file this project can read."""


def load_checkpoint(path: str | Path) -> dict:
    """Checkpoints hold only tensors and plain data: no pickled code runs on load."""
    path = Path(path)
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such checkpoint") from None
    except Exception as e:  # torch raises many types for a file that is not a checkpoint
        raise CheckpointError(f"{path}: not a readable checkpoint ({str(e).splitlines()[0][:200]})") from None


def save_checkpoint(folder: Path, ck: dict) -> None:
    """A run's checkpoint ck (with its "epoch") -> folder/checkpoint.pt, atomically, the one it
    replaces kept as checkpoint.prev.pt: whenever the run is killed, a whole checkpoint is left,
    and a checkpoint.pt damaged later still has the one before it."""
    buf = io.BytesIO()
    torch.save(ck, buf)
    stop = os.environ.get(KILL_MID_WRITE) == f"{folder.name}:{ck['epoch']}"
    write_atomic(folder / CHECKPOINT, buf.getvalue(), previous=folder / PREVIOUS, stop_halfway=stop)


def resume_checkpoint(folder: Path) -> dict | None:
    """The checkpoint a run folder resumes from (None: it has none, the run starts afresh):
    checkpoint.pt, or, when that is missing or unreadable (cut short, damaged), the previous
    one, put back in its place with a line on stderr (the run then redoes the epoch after it).
    CheckpointError when neither reads."""
    path, prev = folder / CHECKPOINT, folder / PREVIOUS
    if not path.exists() and not prev.exists():
        return None
    try:
        return load_checkpoint(path)
    except CheckpointError as e:
        why = str(e)
    try:
        ck = load_checkpoint(prev)
    except CheckpointError as e:
        raise CheckpointError(f"{why}; {e}; move the run folder away to retrain it") from None
    print(f"{why}; resuming from the previous checkpoint, {prev.name} (epoch {ck['epoch']})", file=sys.stderr)
    os.replace(prev, path)
    return ck


def deployed_state(ck: dict) -> dict:
    """The weights a checkpoint's run is evaluated and shipped with: the moving average when
    the run kept one (TrainConfig.ema), else the trained weights."""
    return ck["ema"] if "ema" in ck else ck["model"]


def checkpoint_digest(run: str | Path) -> str:
    """sha256 of a run folder's checkpoint file (or of a checkpoint file itself: a packed one
    that ships can be a warm start's source too)."""
    path = Path(run)
    return hashlib.sha256((path if path.is_file() else path / CHECKPOINT).read_bytes()).hexdigest()


def run_config(run: str | Path) -> dict:
    """The training config (TrainConfig.to_dict()) a run folder was started with."""
    path = Path(run) / CONFIG
    if not path.exists():
        raise CheckpointError(f"{path}: missing (not a run folder)")
    return json.loads(path.read_text())["train"]


def run_summary(run: str | Path) -> dict | None:
    """A finished run's metrics.json (None while it has not finished)."""
    path = Path(run) / METRICS
    return json.loads(path.read_text()) if path.exists() else None


# ---- the packed form ---------------------------------------------------------------------------
def shared_prefixes(model_config: dict) -> tuple[str, ...]:
    """State-dict prefixes an E3 run shares with its source (FS also shares its encoder)."""
    return CORE_PREFIXES + (("enc.",) if model_config["technique"] == "fs" else ())


def is_packed(ck: dict) -> bool:
    return "state" in ck and "scales" in ck


def unpack_tensor(v: torch.Tensor, scale: torch.Tensor | None) -> torch.Tensor:
    """One packed tensor -> float32 (traced as Cast/Mul when exporting)."""
    if scale is not None:
        return v.float() * scale.float()
    return v.float() if v.is_floating_point() else v


def unpack_state(state: dict, scales: dict) -> dict:
    """Packed state -> float32 state dict: the one dequantisation (loading here and the exported
    ONNX graphs, which dequantise in-graph, compute with the same floats)."""
    return {k: unpack_tensor(v, scales.get(k)) for k, v in state.items()}


def read_packed(path: str | Path) -> tuple[dict, dict, dict]:
    """-> (model config, packed state, row scales), with a shared core pulled from its source."""
    path = Path(path)
    p = load_checkpoint(path)
    if not is_packed(p):
        raise CheckpointError(f"{path}: not a packed checkpoint (no state/scales)")
    cfg = json.loads(p["model_config"])
    state, scales = dict(p["state"]), dict(p["scales"])
    if p["core_from"]:
        src_path = path.with_name(f"{p['core_from']}.pt")
        if not src_path.exists():
            raise CheckpointError(f"{path}: its frozen core is stored in {src_path.name}, which is missing")
        src = load_checkpoint(src_path)
        shared = shared_prefixes(cfg)
        state.update({k: v for k, v in src["state"].items() if k.startswith(shared)})
        scales.update({k: v for k, v in src["scales"].items() if k.startswith(shared)})
    return cfg, state, scales


# ---- one loader for every form -----------------------------------------------------------------
def load_run(path: str | Path) -> tuple[OMG, dict]:
    """A run folder, a run's checkpoint.pt or a packed checkpoint -> (the deployed model as
    float32 OMG in eval mode, its training config dict)."""
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT
    ck = load_checkpoint(path)
    if is_packed(ck):
        cfg, state, scales = read_packed(path)
        model = OMG(OMGConfig(**cfg))
        model.load_state_dict(unpack_state(state, scales))
        return model.eval(), json.loads(ck["train_config"])
    if "model" not in ck:
        raise CheckpointError(f"{path}: neither a run checkpoint nor a packed one")
    model = OMG(OMGConfig(**json.loads(ck["model_config"])))
    model.load_state_dict(deployed_state(ck))
    return model.eval(), json.loads(ck["config"])


def load_model(path: str | Path) -> OMG:
    """The deployed float32 model of a run folder or checkpoint file of either form."""
    return load_run(path)[0]
