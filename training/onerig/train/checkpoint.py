"""Checkpoint files and run folders: the one place that reads them.

Two forms of checkpoint exist, and `load_run` takes either (or a run folder):
  - a run's `checkpoint.pt` (train/loop.py writes it after an epoch, at most every
    CHECKPOINT_SECONDS, and after the last): the training and model
    configs as JSON, the trained weights ("model"), the moving average when the run kept one
    ("ema"), optimiser, scheduler and random states;
  - a packed checkpoint (train/pack.py, committed in training/checkpoints/, what export turns
    into the page's models): the configs, the deployed weights as int8 with fp16 row scales
    or fp16 ("state", "scales"), and for an E3 run the name of the source whose file holds its
    frozen core ("core_from").
Both hold only tensors and plain data: they load with torch.load(weights_only=True). Both are
checked before use (read_packed, load_run): a model config whose fields have the right types and
sizes, weights whose names, shapes and dtypes are those of the model it builds, finite values. A
file that fails is a CheckpointError naming it; nothing is half-loaded.

A run's checkpoint is written atomically (files.write_atomic), the one it replaces kept as
`checkpoint.prev.pt` until the run finishes; a run resumes from `checkpoint.pt` or, when that
is missing or unreadable, from the previous one (resume_checkpoint).
"""
from __future__ import annotations

import hashlib
import io
import json
import math
import os
import sys
import warnings
from pathlib import Path

import torch

from onerig.errors import OneRigError
from onerig.files import write_atomic
from onerig.models import MOGENS
from onerig.models.layers import CLUSTERS
from onerig.models.omg import OMG, TECHNIQUES, OMGConfig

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
        with warnings.catch_warnings():  # a damaged file can warn (e.g. of its pickle protocol) before failing
            warnings.simplefilter("ignore")
            ck = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such checkpoint") from None
    except Exception as e:  # torch raises many types for a file that is not a checkpoint
        raise CheckpointError(f"{path}: not a readable checkpoint ({_first_line(e)[:200]})") from None
    if not isinstance(ck, dict):
        raise CheckpointError(f"{path}: not a checkpoint dict (it holds {type(ck).__name__})")
    return ck


def _first_line(e: Exception) -> str:
    return (str(e).splitlines() or [type(e).__name__])[0]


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
    """-> (model config, packed state, row scales), with a shared core pulled from its source;
    checked: OMG(OMGConfig(**cfg)).load_state_dict(unpack_state(state, scales)) works and gives
    finite weights."""
    path = Path(path)
    p = load_checkpoint(path)
    if not is_packed(p):
        raise CheckpointError(f"{path}: not a packed checkpoint (no state/scales)")
    cfg = model_config(p, path)
    json_object(p, "train_config", path)
    state, scales = _packed_tensors(p, path)
    core = p.get("core_from", "")
    if not isinstance(core, str) or (core and not _plain_name(core)):
        raise CheckpointError(f"{path}: core_from must name a checkpoint beside it, not {_short(core)}")
    if core:
        src_path = path.with_name(f"{core}.pt")
        if not src_path.is_file():
            raise CheckpointError(f"{path}: its frozen core is stored in {src_path.name}, which is missing")
        src = load_checkpoint(src_path)
        if not is_packed(src):
            raise CheckpointError(f"{src_path}: not a packed checkpoint (no state/scales), so no core for {path.name}")
        src_state, src_scales = _packed_tensors(src, src_path)
        shared = shared_prefixes(cfg)
        state.update({k: v for k, v in src_state.items() if k.startswith(shared)})
        scales.update({k: v for k, v in src_scales.items() if k.startswith(shared)})
    check_state(cfg, state, scales, path)
    return cfg, state, scales


# ---- checks of what a checkpoint holds ----------------------------------------------------------
# Upper bounds of a model config's sizes: 16 times what the shipped models use, so that a real
# config passes while one from a corrupted file cannot make building the model run for minutes.
SIZE_LIMITS = {"joints": 1024, "latent": 4096, "hidden": 4096, "cost_hidden": 4096, "cost_out": 4096,
               "clusters": 4096, "experts": 64, "gate_hidden": 4096, "lstm_layers": 64}


def _int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _indices(v, n: int, low: int = 0) -> bool:
    return isinstance(v, list) and all(_int(i) and low <= i < n for i in v)


def _size(limit: int):
    return lambda v, cfg: _int(v) and 1 <= v <= limit, f"an integer in 1..{limit}"


AIM_GAIN_MAX = 4.0  # OMGConfig.aim_gain: beyond a few times the error a hand would fling past its target
AIM_LIMIT_MAX = 10.0  # OMGConfig.aim_limit (m): 0 is no limit; anything near this is as good as none
AIM_INTEGRAL_MAX = 0.5  # OMGConfig.aim_integral: a share of the error a frame; beyond this the push overshoots

# field -> (test(value, config), what it must be): every field of OMGConfig (a test holds them equal).
CONFIG_RULES = {
    "technique": (lambda v, cfg: isinstance(v, str) and v in TECHNIQUES, f"one of {', '.join(TECHNIQUES)}"),
    "cluster": (lambda v, cfg: v is None or isinstance(v, str) and v in CLUSTERS, f"null or one of {', '.join(CLUSTERS)}"),
    "mogen": (lambda v, cfg: isinstance(v, str) and v in MOGENS, f"one of {', '.join(MOGENS)}"),
    **{k: _size(n) for k, n in SIZE_LIMITS.items()},
    "selected": (lambda v, cfg: _indices(v, cfg["joints"]), "a list of joint indices"),
    "key": (lambda v, cfg: _indices(v, cfg["joints"]), "a list of joint indices"),
    "dropout": (lambda v, cfg: _num(v) and 0 <= v < 1, "a number in [0, 1)"),
    "phase_blend": (lambda v, cfg: _num(v) and 0 <= v <= 1, "a number in [0, 1]"),
    "residual": (lambda v, cfg: isinstance(v, bool), "true or false"),
    "dec_alpha": (lambda v, cfg: _num(v) and v > 0, "a positive number"),
    "skeleton": (lambda v, cfg: isinstance(v, bool), "true or false"),
    # parents listed parents-first (a cycle would never end the ancestor walk), offsets [J, 3]
    "parents": (lambda v, cfg: isinstance(v, list) and all(_int(p) and -1 <= p < j for j, p in enumerate(v)),
                "a list of parent indices, each -1 or before its joint"),
    "offsets": (lambda v, cfg: isinstance(v, list) and all(isinstance(o, list) and len(o) == 3 and all(map(_num, o))
                                                           for o in v), "a list of 3 finite numbers per joint"),
    "fps": (lambda v, cfg: _num(v) and v > 0, "a positive number"),
    "position_blend": (lambda v, cfg: _num(v) and 0 <= v < 1, "a number in [0, 1)"),
    "aim_gain": (lambda v, cfg: _num(v) and 1 <= v <= AIM_GAIN_MAX, f"a number in [1, {AIM_GAIN_MAX:g}]"),
    "aim_limit": (lambda v, cfg: _num(v) and 0 <= v <= AIM_LIMIT_MAX, f"a number of metres in [0, {AIM_LIMIT_MAX:g}]"),
    "aim_integral": (lambda v, cfg: _num(v) and 0 <= v <= AIM_INTEGRAL_MAX, f"a number in [0, {AIM_INTEGRAL_MAX:g}]"),
}


def _plain_name(name: str) -> bool:
    """A file name of this folder (no path), printable: it goes into one-line messages."""
    return Path(name).name == name and name not in (".", "..") and name.isprintable()


def _short(v) -> str:
    r = repr(v)
    return r if len(r) <= 60 else r[:57] + "..."


def json_object(ck: dict, key: str, path: Path) -> dict:
    """A checkpoint's JSON text field (a config) as a dict."""
    text = ck.get(key)
    try:
        out = json.loads(text) if isinstance(text, str) else None
    except (ValueError, RecursionError):  # bad JSON, a 5000-digit int, deep nesting
        out = None
    if not isinstance(out, dict):
        raise CheckpointError(f"{path}: {key} is not the JSON text of an object")
    return out


def model_config(ck: dict, path: Path) -> dict:
    """The checkpoint's model config, every field checked (OMGConfig(**cfg) then builds); fields
    it lacks (files written before they existed) have OMGConfig's defaults."""
    stored = json_object(ck, "model_config", path)
    unknown = [k for k in stored if k not in CONFIG_RULES]
    if unknown:
        raise CheckpointError(f"{path}: model_config has an unknown field {_short(unknown[0])}")
    cfg = {**OMGConfig().to_dict(), **stored}
    for k, v in cfg.items():
        test, what = CONFIG_RULES[k]
        if not test(v, cfg):
            raise CheckpointError(f"{path}: model_config {k} must be {what}, not {_short(v)}")
    return cfg


def _tensors(d, what: str, path: Path) -> dict:
    if not isinstance(d, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor) and v.layout == torch.strided
                                          for k, v in d.items()):
        raise CheckpointError(f"{path}: {what} is not a dict of tensor names to dense tensors")
    return dict(d)


def _packed_tensors(ck: dict, path: Path) -> tuple[dict, dict]:
    """(state, scales) of a packed checkpoint: a scaled tensor is int8 with one fp16 scale per row
    ([..., 1]); the others are floats (train/pack.py)."""
    state, scales = _tensors(ck["state"], "state", path), _tensors(ck["scales"], "scales", path)
    for k, s in scales.items():
        v = state.get(k)
        if v is None or v.dtype != torch.int8 or not s.is_floating_point() or v.dim() == 0 \
                or s.shape != v.shape[:-1] + (1,):
            raise CheckpointError(f"{path}: scale {k!r} is not one float per row of an int8 tensor")
    return state, scales


def check_state(cfg: dict, state: dict, scales: dict, path: Path) -> None:
    """The weights fit the model the config builds (names, shapes; floats, or int8 with scales)
    and are finite, its std positive. The model is built on the meta device: shapes only."""
    try:
        with torch.device("meta"):
            want = OMG(OMGConfig(**cfg)).state_dict()
    except (ValueError, TypeError, KeyError, IndexError, RuntimeError) as e:
        raise CheckpointError(f"{path}: model_config does not describe a model ({_first_line(e)[:200]})") from None
    missing, extra = sorted(set(want) - set(state)), sorted(set(state) - set(want))
    if missing or extra:
        which = f"missing {missing[0]!r}" if missing else f"unexpected {extra[0]!r}"
        raise CheckpointError(f"{path}: weights do not fit its model_config ({which})")
    for k, w in want.items():
        v = state[k]
        if v.shape != w.shape or not (v.is_floating_point() or k in scales):
            raise CheckpointError(f"{path}: weight {k!r} is {v.dtype} {tuple(v.shape)}, its model_config wants "
                                  f"{w.dtype} {tuple(w.shape)}")
    for k, v in [*state.items(), *scales.items()]:
        if not _finite(v):  # int8 times an fp16 scale is then finite as float32 too
            raise CheckpointError(f"{path}: weight {k!r} is not finite")
    if not (unpack_tensor(state["std"], scales.get("std")) > 0).all():  # the features are divided by it
        raise CheckpointError(f"{path}: weight 'std' is not positive")


def _finite(v: torch.Tensor) -> bool:
    """Every value finite as the float32 it is unpacked to (amax propagates NaN; 8x faster than
    isfinite on fp16)."""
    if not v.is_floating_point() or v.numel() == 0:
        return True
    if v.dtype not in (torch.float16, torch.bfloat16, torch.float32):
        v = v.float()  # a float64 of 1e300 is inf as float32
    return bool(torch.isfinite(v.abs().amax()))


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
        return model.eval(), json_object(ck, "train_config", path)
    if "model" not in ck:
        raise CheckpointError(f"{path}: neither a run checkpoint nor a packed one")
    cfg, train_cfg = model_config(ck, path), json_object(ck, "config", path)
    state = _tensors(deployed_state(ck), "ema" if "ema" in ck else "model", path)
    check_state(cfg, state, {}, path)
    model = OMG(OMGConfig(**cfg))
    model.load_state_dict(state)
    return model.eval(), train_cfg


def load_model(path: str | Path) -> OMG:
    """The deployed float32 model of a run folder or checkpoint file of either form."""
    return load_run(path)[0]
