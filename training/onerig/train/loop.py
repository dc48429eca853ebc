"""Autoregressive OMG training (thesis 4.3), one folder per run, resumable.

Batches of 32 clips are cut into 13-frame windows (32 x 299 frames -> 736 x 13) and processed
frame by frame; with the scheduled autoregression probability p each window's next input is
the model's own output, fed back exactly as the closed-loop rollout does (the phase and pose
from the model, the targets from the data, the costs recomputed from the decoded pose).
Loss: MSE of the normalised prediction (phase, pose, cost) plus the clustering layer's KL or
orthogonality term (and, for aligned E3/E4 runs, the latent alignment with the source rig's
paired clips, `align_loss`). An LSGAN discriminator learns real vs generated pose windows on the side;
its losses are reported only.

Run folder runs/<rig>-<model>-<experiment>-<profile>-s<seed>/: config.json, checkpoint.pt
(after an epoch once CHECKPOINT_SECONDS have passed, after the last and when stopped early;
loadable with torch.load(weights_only=True)), loss.csv (after every
epoch; its val_recon every VALIDATE_EVERY epochs and at the last), loss.png (its plot: at the end, and meanwhile at most once a minute, since a plot costs
more than a tiny run's epoch), metrics.json, every one written atomically (onerig.files), and checkpoint.prev.pt (the
checkpoint before the last, while the run trains) and train.lock (held while a process trains
the run). Starting a run whose folder has a checkpoint resumes it, from the previous checkpoint
if the last one is unreadable; a run killed at any point and started again ends with the same
weights, bit for bit, as one never interrupted.
"""
from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from onerig.data.dataset import HOLDS_FOLDER, LONG_HOLD, TRAIN, dataset_path, load_dataset, split_indices
from onerig.errors import OneRigError
from onerig.files import write_atomic, write_text_atomic
from onerig.models import build
from onerig.models.layers import Discriminator
from onerig.models.omg import OMG
from onerig.rigs import parse_rig
from onerig.train.checkpoint import (CHECKPOINT, CONFIG, METRICS, PREVIOUS, checkpoint_digest, load_model, load_run,
                                     resume_checkpoint, save_checkpoint)
from onerig.train.config import TrainConfig
from onerig.train.fast import FastRollout, autocast, effective_precision


class TrainError(OneRigError):
    """A run cannot start or resume (missing data or source run, changed config or source)."""


def _dataset_file(data: str, rig: str) -> Path:
    path = dataset_path(data, rig)
    if not path.exists():  # a long-hold folder (TrainConfig.dataset_folder) says how it is made
        how = f" --hold-max {LONG_HOLD} --out {data}" if Path(data).name == HOLDS_FOLDER else ""
        raise TrainError(f"{path}: no dataset (run `python -m onerig data --rig {rig}{how}` first)")
    return path


_LOADED: dict[tuple, dict] = {}  # (file, size, mtime) -> its dataset: the last two this process loaded


def _dataset(data: str, rig: str) -> tuple[Path, dict]:
    """The rig's dataset, loaded once per process while its file is unchanged: `adapt` trains
    the autoencoder and then the transfer on the same file, and decompressing a 480-clip file
    takes about 9 s here. Its arrays are read-only (every caller copies the clips it takes)."""
    path = _dataset_file(data, rig)
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _LOADED:
        d = load_dataset(path)
        for v in d.values():
            if isinstance(v, np.ndarray):
                v.flags.writeable = False
        _LOADED[key] = d
        while len(_LOADED) > 2:
            _LOADED.pop(next(iter(_LOADED)))
    return path, _LOADED[key]


def train_indices(cfg: TrainConfig, d: dict) -> np.ndarray:
    """The clip indices cfg trains on (the same on every rig: splits and subsets are by clip)."""
    train = np.nonzero(d["subset16"] if cfg.clips == "subset16" else d["split"] == TRAIN)[0]
    return train[:cfg.max_clips] if cfg.max_clips else train


def load_clips(cfg: TrainConfig):
    """The rig's dataset: (rig, train clips [N, T, F], val clips, mean, std, the whole dataset)."""
    path, d = _dataset(cfg.dataset_folder, cfg.rig)
    val = split_indices(d, "val")[:max(4, (cfg.max_clips or 10 ** 9) // 4)]
    x = d["X"]
    return (parse_rig(d["schema"]["rig"], str(path)), torch.from_numpy(x[train_indices(cfg, d)]),
            torch.from_numpy(x[val]), d["mean"].copy(), d["std"].copy(), d)


def source_pairs(cfg: TrainConfig, mine: dict):
    """For latent alignment: (source model, its rig's poses of cfg's training clips [N, T, 12J']).
    mine: cfg's own rig's dataset (load_dataset), whose clips the source's must pair with."""
    src, src_cfg = load_run(cfg.warm_from)  # a run folder or a packed checkpoint
    path, d = _dataset(cfg.dataset_folder, src_cfg["rig"])
    if d["X"].shape[:2] != mine["X"].shape[:2] or not np.array_equal(d["subset16"], mine["subset16"]):
        raise TrainError(f"{path}: {d['X'].shape[0]} clips of {d['X'].shape[1]} frames, {cfg.rig} has "
                         f"{mine['X'].shape[0]} of {mine['X'].shape[1]}; alignment needs datasets generated with the "
                         "same clip settings")
    x = d["X"][train_indices(cfg, d)]
    for p in src.parameters():
        p.requires_grad_(False)
    return src, torch.from_numpy(x[..., src.sl["S"]])


def align_loss(model: OMG, src: OMG, pose: torch.Tensor, src_pose: torch.Tensor) -> torch.Tensor:
    """pose [..., 12J] of this rig and src_pose [..., 12J'] of the same clip frames on the source
    rig: the encoder regresses the source latent, the decoder decodes it to this rig's pose."""
    with torch.no_grad():
        z_src = src.encode(src_pose)
    return (F.mse_loss(model.encode(pose), z_src)
            + F.mse_loss(model.dec(z_src), model.normalise(pose, "S")))


# fields that say where a run was written (a run folder moved elsewhere is the same run) or how
# its steps were computed, not what it trains
NOT_COMPARED = ("runs", "precision", "device")


def config_differences(stored: dict, cfg: TrainConfig) -> str:
    """'' if a run's stored train config is cfg (fields added since it was written take the
    dataclass's default), else the differing fields as 'name stored -> wanted'."""
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    stored = {k: v for k, v in stored.items() if k in known}
    stored.setdefault("holds", False)  # written before the field: trained on the thesis's data
    old = json.loads(json.dumps(TrainConfig(**stored).to_dict()))
    new = json.loads(json.dumps(cfg.to_dict()))
    return ", ".join(f"{k} {old[k]!r} -> {new[k]!r}" for k in new if old[k] != new[k] and k not in NOT_COMPARED)


def run_precision(cfg: TrainConfig, stored: dict | None) -> str:
    """The precision a run trains in: an interrupted run's own (stored: its checkpoint's config;
    a run written before the field existed trained in fp32), so that it continues exactly as it
    would have without the interruption; else cfg's where this CPU supports it."""
    if stored is not None:
        return stored.get("precision") or "fp32"
    return effective_precision(cfg.precision, cfg.device)


def device_of(cfg: TrainConfig) -> torch.device:
    """The torch device cfg trains on; TrainError where it is CUDA and torch sees none."""
    if cfg.device == "cuda" and not torch.cuda.is_available():
        why = "built without CUDA" if torch.version.cuda is None else f"CUDA {torch.version.cuda}, no device visible"
        raise TrainError(f"{cfg.run_name()}: --device cuda, but torch {torch.__version__} sees no CUDA device here ({why})")
    return torch.device(cfg.device)


def model_for(cfg: TrainConfig, rig, mean, std, fps: float) -> OMG:
    skeleton = {"skeleton": True, "parents": rig.parents.tolist(), "offsets": rig.offsets.tolist(),
                "fps": fps} if cfg.skeleton else {}
    model = build(cfg.model, rig.num_joints, rig.selected_joints, rig.key_joints, phase_blend=cfg.phase_blend,
                  **skeleton, **cfg.model_overrides)
    model.set_stats(mean, std)
    return model


def warm_start(model: OMG, source: str | Path, freeze: bool) -> None:
    """Copy the source run's core (and for FS its encoder) into model; freeze it for E3."""
    src = load_model(source)
    if parse_name_of(src) != parse_name_of(model):
        raise TrainError(f"{source}: warm start from a different architecture")
    shared = model.core_modules() + ([model.enc] if model.cfg.technique == "fs" else [])
    src_shared = src.core_modules() + ([src.enc] if src.cfg.technique == "fs" else [])
    for dst, s in zip(shared, src_shared):
        dst.load_state_dict(s.state_dict())
        if freeze:
            for p in dst.parameters():
                p.requires_grad_(False)


def parse_name_of(model: OMG) -> tuple:
    c = model.cfg
    return c.technique, c.cluster, c.mogen, c.latent, c.hidden, c.clusters, c.experts


def windows(clips: torch.Tensor, length: int) -> torch.Tensor:
    """[B, T, F] -> [B * (T-1) // length, length, F] (the thesis's 32 x 299 -> 736 x 13)."""
    n = (clips.shape[1] - 1) // length
    return clips[:, :n * length].reshape(-1, length, clips.shape[-1])


def batch_windows(clips: torch.Tensor, idx: torch.Tensor, length: int, keep: torch.Tensor | slice) -> torch.Tensor:
    """windows(clips[idx], length)[keep], gathered without copying the batch's whole clips first."""
    per = (clips.shape[1] - 1) // length
    j = torch.arange(len(idx) * per)[keep]
    start = (j % per) * length
    return clips[idx[j // per][:, None], start[:, None] + torch.arange(length)]


def kept_windows(n: int, cfg: TrainConfig, gen: torch.Generator) -> torch.Tensor | slice:
    """Indices of a batch's n windows that train: all of them, or a random cfg.window_fraction
    of them (drawn from gen, so a resumed run draws the same)."""
    if cfg.window_fraction is None or cfg.window_fraction >= 1:
        return slice(None)
    return torch.randperm(n, generator=gen)[:max(1, round(cfg.window_fraction * n))]


def rollout_window(model: OMG, w: torch.Tensor, p_ar: float, gen: torch.Generator | None, ae_weight: float = 0.0,
                   cost_weight: float = 0.0):
    """Frame-by-frame over windows w [W, L, F]; returns (recon loss, reg losses, fake poses).
    cost_weight > 0 adds the MSE of the costs recomputed from the decoded pose (what the closed
    loop feeds back) against the data's next costs: a loss on where the hands and feet end up
    relative to their targets, which the pose MSE spreads over every joint."""
    sl = model.sl
    phase, pose, control = w[:, 0, sl["P"]], w[:, 0, sl["S"]], w[:, 0, sl["V"]]
    state, recon, reg, fakes = None, 0.0, {}, []
    steps = w.shape[1] - 1
    for t in range(steps):
        out = model.step(phase, pose, control, state)
        state = out["state"]
        tgt = w[:, t + 1]
        recon = recon + (F.mse_loss(model.normalise(out["phase"], "P"), model.normalise(tgt[:, sl["P"]], "P"))
                         + F.mse_loss(model.normalise(out["pose"], "S"), model.normalise(tgt[:, sl["S"]], "S"))
                         + F.mse_loss(model.normalise(out["cost"], "cost"), model.normalise(tgt[:, sl["cost"]], "cost"))) / 3
        for k, v in out["reg"].items():
            reg[k] = reg.get(k, 0.0) + v / steps
        if ae_weight:
            ae = F.mse_loss(model.dec(out["z"]), model.normalise(pose, "S"))
            reg["ae"] = reg.get("ae", 0.0) + ae_weight * ae / steps
        fakes.append(out["pose"])
        ctrl = tgt[:, sl["V"]]
        last = t + 1 == steps  # nothing is fed back after the window's last frame
        fed = model.control_for(out["pose"], ctrl) if cost_weight or (p_ar > 0 and not last) else None
        if cost_weight:
            c = sl["cost"].start - sl["V"].start  # the costs' offset inside X^V
            reg["cost"] = reg.get("cost", 0.0) + cost_weight * F.mse_loss(
                model.normalise(fed[:, c:], "cost"), model.normalise(tgt[:, sl["cost"]], "cost")) / steps
        if not last:
            if p_ar > 0:
                # drawn on the CPU's generator whatever the device: the same draws everywhere
                m = (torch.rand(len(w), 1, generator=gen) < p_ar).to(w.device, w.dtype)
                phase = m * out["phase"] + (1 - m) * tgt[:, sl["P"]]
                pose = m * out["pose"] + (1 - m) * tgt[:, sl["S"]]
                control = m * fed + (1 - m) * ctrl
            else:
                phase, pose, control = tgt[:, sl["P"]], tgt[:, sl["S"]], ctrl
    return recon / steps, reg, torch.stack(fakes, 1)


@dataclasses.dataclass
class Run:
    """One run's training state: what train() sets up, resumes, steps and checkpoints."""
    cfg: TrainConfig
    folder: Path
    model: OMG
    params: list
    ema: AveragedModel | None
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.LRScheduler
    disc: Discriminator | None
    dopt: torch.optim.Optimizer | None
    gen: torch.Generator
    sources: dict
    train_x: torch.Tensor
    val_x: torch.Tensor
    src: OMG | None = None  # aligned E3/E4: the source model and its rig's poses of the clips
    src_poses: torch.Tensor | None = None
    fast: FastRollout | None = None  # the bf16 rollout (cfg.precision "bf16", E1-E4)
    epoch: int = 0
    history: list = dataclasses.field(default_factory=list)

    @property
    def shipped(self) -> OMG:
        """The weights that validate, evaluate and ship: the moving average when kept."""
        return self.ema.module if self.ema else self.model


def setup(cfg: TrainConfig, ck: dict | None, device: torch.device | str | None = None) -> Run:
    """A resolved config -> its run at epoch 0: data, model (autoencoder and warm start loaded,
    what does not train frozen), optimisers, random generator, the sources' digests, all of it
    on cfg's device (device: another, for tests; the random generator stays on the CPU, so a
    run draws the same batches and windows on any device). The precision is the one the run
    trains in here (run_precision; ck: the run's checkpoint, if it has one)."""
    dev = torch.device(device) if device is not None else device_of(cfg)
    rig, train_x, val_x, mean, std, dataset = load_clips(cfg)
    train_x, val_x = train_x.to(dev), val_x.to(dev)
    folder = Path(cfg.runs) / cfg.run_name()
    folder.mkdir(parents=True, exist_ok=True)
    precision = run_precision(cfg, json.loads(ck["config"]) if ck is not None else None)
    if precision != cfg.precision:
        why = "the precision the run started with" if ck is not None else "no bf16 support on this CPU"
        print(f"{cfg.run_name()}: training in {precision}, not {cfg.precision} ({why})", file=sys.stderr)
        cfg = dataclasses.replace(cfg, precision=precision)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    model = model_for(cfg, rig, mean, std, dataset["schema"]["fps"]).to(dev)  # loads below copy onto it
    sources = source_digests(cfg)  # what this run starts from, before anything is loaded
    if cfg.ae_from:
        ae = load_model(cfg.ae_from)
        model.enc.load_state_dict(ae.enc.state_dict())
        model.dec.load_state_dict(ae.dec.state_dict())
    if cfg.warm:
        if not cfg.warm_from:
            raise TrainError(f"{cfg.experiment} needs --warm-from (the R1 E1 run folder)")
        warm_start(model, cfg.warm_from, freeze=cfg.freeze_core)
    src, src_poses = source_pairs(cfg, dataset) if cfg.aligned else (None, None)
    if src is not None:
        src, src_poses = src.to(dev), src_poses.to(dev)
    if cfg.experiment == "E0":  # only the autoencoder trains
        for p in model.parameters():
            p.requires_grad_(False)
        for m in model.adapter_modules():
            for p in m.parameters():
                p.requires_grad_(True)
    params = [p for p in model.parameters() if p.requires_grad]
    # the average is the weights after the first optimiser step, then follows every later one;
    # use_buffers keeps the frozen normalisation buffers in it
    ema = AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(cfg.ema), use_buffers=True) if cfg.ema else None
    bf16 = cfg.precision == "bf16"
    # bf16: the fused AdamW kernel (one pass over each parameter instead of a dozen ops)
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay, betas=tuple(cfg.betas),
                            fused=True if bf16 else None)
    sched = torch.optim.lr_scheduler.StepLR(opt, cfg.lr_step, cfg.lr_gamma)
    use_disc = cfg.discriminator and cfg.experiment != "E0"
    disc = Discriminator(cfg.window - 1, model.sl["S"].stop - model.sl["S"].start).to(dev) if use_disc else None
    if disc and bf16:  # channels-last: its 8- and 16-channel convolutions and poolings run about twice as fast
        disc.to(memory_format=torch.channels_last)
    dopt = torch.optim.AdamW(disc.parameters(), lr=1e-4) if disc else None
    fast = FastRollout(model, cfg.ae_weight, cfg.cost_weight) if bf16 and cfg.experiment != "E0" else None
    return Run(cfg, folder, model, params, ema, opt, sched, disc, dopt, gen, sources, train_x, val_x, src, src_poses,
               fast)


def resume(r: Run, ck: dict | None) -> None:
    """Continue r from its folder's checkpoint ck, if there is one: refused if the run was
    started with another config or its sources were retrained since."""
    if ck is None:
        return
    path = r.folder / CHECKPOINT
    diff = config_differences(json.loads(ck["config"]), r.cfg)
    if diff:
        raise TrainError(f"{path}: existing run has a different config ({diff}); use another --runs folder")
    changed = changed_sources(json.loads(ck["sources"]), r.sources)
    if changed:
        raise TrainError(f"{path}: its {' and '.join(changed)} run was retrained since this run started; "
                         "move it away to retrain it, or use another --runs folder")
    r.model.load_state_dict(ck["model"])
    if r.ema:
        r.ema.module.load_state_dict(ck["ema"])
        r.ema.n_averaged.fill_(int(ck["ema_updates"]))
    r.opt.load_state_dict(ck["optim"])
    r.sched.load_state_dict(ck["sched"])
    if r.disc:
        r.disc.load_state_dict(ck["disc"])
        r.dopt.load_state_dict(ck["dopt"])
    r.gen.set_state(ck["gen"])
    torch.set_rng_state(ck["torch_rng"])
    if "cuda_rng" in ck and r.model.mean.is_cuda:  # dropout and the VAE's sample draw on the GPU's generator there
        torch.cuda.set_rng_state(ck["cuda_rng"])
    r.epoch, r.history = ck["epoch"], json.loads(ck["history"])


def batch_loss(r: Run, idx: torch.Tensor, p_ar: float, poses: torch.Tensor | None):
    """The loss of one batch (clip indices idx; E0: pose indices into poses) -> (loss, recon,
    reg losses, the windows and the model's poses for the discriminator, frames trained)."""
    model, cfg = r.model, r.cfg
    if poses is not None:  # E0: reconstruct single poses
        target = model.normalise(poses[idx], "S")
        with autocast(cfg.precision, poses.device.type):  # mse_loss runs in float32 under autocast
            recon = F.mse_loss(model.dec(model.encode(poses[idx])), target)
        return recon, recon, {}, None, None, len(idx)
    keep = kept_windows(len(idx) * ((r.train_x.shape[1] - 1) // cfg.window), cfg, r.gen)
    w = batch_windows(r.train_x, idx, cfg.window, keep)
    if r.fast is not None:
        recon, reg, fakes = r.fast(w, p_ar, r.gen)
    else:
        recon, reg, fakes = rollout_window(model, w, p_ar, r.gen, cfg.ae_weight, cfg.cost_weight)
    if r.src is not None:
        with autocast(cfg.precision, w.device.type):
            reg["align"] = cfg.align_weight * align_loss(model, r.src, w[..., model.sl["S"]],
                                                         batch_windows(r.src_poses, idx, cfg.window, keep))
    return recon + sum(reg.values(), torch.zeros((), device=w.device)), recon, reg, w, fakes, w.shape[0] * (w.shape[1] - 1)


def train_epoch(r: Run, bar, validate_now: bool = True) -> dict:
    """One epoch of optimiser steps -> its history row (losses, speed and, with validate_now,
    the validation loss; None without: see VALIDATE_EVERY)."""
    cfg, model = r.cfg, r.model
    poses = r.train_x.reshape(-1, r.train_x.shape[-1])[:, model.sl["S"]] if cfg.experiment == "E0" else None
    n = len(r.train_x) if poses is None else len(poses)
    per = cfg.batch_clips if poses is None else cfg.ae_batch
    batches = (n + per - 1) // per
    model.train()
    p_ar = cfg.ar_probability(r.epoch)
    perm = torch.randperm(n, generator=r.gen)
    t0, sums, frames = time.time(), {}, 0
    for b in range(batches):
        loss, recon, reg, w, fakes, size = batch_loss(r, perm[b * per:(b + 1) * per], p_ar, poses)
        r.opt.zero_grad(set_to_none=True)
        loss.backward()
        r.opt.step()
        r.sched.step()
        if r.ema:
            r.ema.update_parameters(model)
        frames += size
        logs = {"loss": loss.item(), "recon": recon.item(), **{k: float(v.detach()) for k, v in reg.items()}}
        if r.disc:
            logs.update({k: v.item() for k, v in
                         _disc_step(model, r.disc, r.dopt, w, fakes.detach(), r.gen, precision=cfg.precision).items()})
        for k, v in logs.items():
            sums[k] = sums.get(k, 0.0) + v
        bar.update(1)
        bar.set_postfix(epoch=r.epoch + 1, loss=f"{logs['loss']:.4f}", p_ar=p_ar)
    secs = time.time() - t0
    val = None
    if validate_now:
        val = validate_ae(r.shipped, r.val_x) if poses is not None else validate(r.shipped, r.val_x, cfg.window)
    return {"epoch": r.epoch + 1, "p_ar": p_ar, "lr": r.sched.get_last_lr()[0], "seconds": round(secs, 2),
            "frames_per_s": round(frames / secs, 1), **{k: v / batches for k, v in sums.items()}, "val_recon": val}


def batches_per_epoch(cfg: TrainConfig, train_x: torch.Tensor) -> int:
    n, per = (len(train_x) * train_x.shape[1], cfg.ae_batch) if cfg.experiment == "E0" else (len(train_x), cfg.batch_clips)
    return (n + per - 1) // per


# A time-budgeted run (`adapt`: train(..., deadline, fit=True)) fits its schedule to its deadline,
# once, after FIT_AFTER epochs, from the mean time of the epochs this call trained after its
# first (which carries the warm-up): where fewer epochs than its budget's fit, the run is
# shortened to them and its learning-rate decay and autoregression milestones are scaled with it, so it ends its schedule (the learning rate
# decayed as far as the full run's) instead of being cut in its middle at a high learning rate.
# Measured on R3's E4 from R1's core, 40 of 200 epochs (docs/training.md, "Adapting on a
# budget"): reactive contact of the drawn hand on the validation clips 0.587 fitted, 0.475 cut.
# The fitted schedule is the run's config from then on: it is checkpointed with it and resumes
# with it (train(..., fit=True) takes a stored shorter schedule over the profile's).
FIT_AFTER = 3
# ... and refitted once, at REFIT_AT of the fitted epochs, from the mean time of the epochs since
# the first fit: three epochs are a short measure on a shared machine (R2 and R3 ended 34-44 s
# early in 5-minute runs whose first epochs were slow; a run that slows down instead ends its
# schedule rather than being stopped at its deadline). Refitted from the profile's schedule, the
# milestones passed kept, the decay from then on at the new interval.
REFIT_AT = 0.5
# an epoch is reckoned this much longer than measured. 1: epochs vary by +-15 % here, so an
# estimate from two of them is as often long as short; a short one leaves time unused (R3 on two
# threads: 5.0 s measured, then 4.4 s on average, 37 s of a 5-minute budget left over with 1.05),
# a long one has the deadline stop the run a few epochs before its end, at a learning rate already
# decayed, which costs little
FIT_MARGIN = 1.0


def fit_schedule(cfg: TrainConfig, done: int, seconds_per_epoch: float, seconds_left: float) -> TrainConfig:
    """cfg shortened to the epochs that fit in seconds_left after `done` epochs (at least one
    more, which validates), its lr_step and its milestones not yet passed scaled by the same
    factor; cfg itself where every epoch fits."""
    fit = done + max(1, int(seconds_left // (seconds_per_epoch * FIT_MARGIN)))
    if fit >= cfg.epochs:
        return cfg
    k = fit / cfg.epochs
    return dataclasses.replace(
        cfg, epochs=fit, lr_step=max(1, round(cfg.lr_step * k)),
        ar_milestones=tuple(m if m <= done else min(fit, max(done + 1, round(m * k))) for m in cfg.ar_milestones))


SCHEDULE = ("epochs", "lr_step", "ar_milestones")  # what fit_schedule changes


LOCK = "train.lock"  # in a run folder: locked by the process training it
# The validation loss is computed every VALIDATE_EVERY epochs and at the last one: a teacher-
# forced pass over the 96 validation clips costs about 1 s here, as much as an E4 epoch's five
# optimiser steps, and nothing reads it during training (the final row's is what a run reports
# and what `train-set` ranks clustering layers by). Validation draws no random numbers, so the
# weights are the same with any interval; epochs are counted, not timed, so a resumed run's
# history is the same as an uninterrupted one's.
VALIDATE_EVERY = 25
PLOT_SECONDS = 60  # loss.png is redrawn at most this often while a run trains (and at its end)
# A checkpoint is written after an epoch once CHECKPOINT_SECONDS have passed since the last one,
# and always after the last epoch and when a run stops early (stop_after_epoch, a deadline). An
# E4 epoch takes about a second in bf16 on AMX and its checkpoint (17.6 MB) about 0.05 s: written after
# every epoch, 200 of them took 10 s of a 5-minute adaptation. A run killed in between redoes
# the epochs since its last checkpoint, at most this many seconds of training, and still ends
# bit for bit as an uninterrupted one (resuming from any epoch replays the same batches). The
# environment variable (seconds; 0: after every epoch) is for the tests that kill runs at a
# chosen epoch.
CHECKPOINT_SECONDS = float(os.environ.get("ONERIG_CHECKPOINT_SECONDS", "30"))


@contextlib.contextmanager
def run_lock(folder: Path):
    """Held while a process trains the run in `folder`: a second one (a train-set started again
    while a worker of the first still runs, a `train` of the same run by hand) is refused at
    once instead of racing it on the same checkpoint. An flock, which the system drops when
    the process ends however it ends; where there is none (Windows) runs are not guarded."""
    try:
        import fcntl
    except ImportError:
        yield
        return
    with open(folder / LOCK, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            raise TrainError(f"{folder}: being trained by another process (pid {f.read().strip() or '?'}); "
                             "wait for it to finish or stop it") from None
        f.truncate(0)  # append mode: the pid is the file's only line
        f.write(f"{os.getpid()}\n")
        f.flush()
        yield


def train(cfg: TrainConfig, progress: bool = True, stop_after_epoch: int | None = None,
          deadline: float | None = None, threads: int | None = None, fit: bool = False) -> Path:
    """Train (or resume) one run; returns its folder. stop_after_epoch simulates an interruption;
    deadline (a time.monotonic() value) stops after the epoch in which it passes, checkpointed
    like an interruption (a time-budgeted run: `adapt`); with fit, the schedule is first fitted
    to it (fit_schedule). threads: torch's threads for it (None: ONERIG_THREADS, else 1)."""
    cfg = cfg.resolved()
    _dataset_file(cfg.dataset_folder, cfg.rig)  # before the run folder is made: a missing dataset leaves none
    device_of(cfg)  # and a missing GPU
    folder = Path(cfg.runs) / cfg.run_name()
    folder.mkdir(parents=True, exist_ok=True)
    with run_lock(folder):
        return _train(cfg, progress, stop_after_epoch, deadline, threads, fit)


def _write_config(r: Run) -> None:
    """The run folder's config.json: the train config it trains on (its schedule fitted, if it was) and the model's."""
    write_text_atomic(r.folder / CONFIG, json.dumps({"train": r.cfg.to_dict(), "model": r.model.cfg.to_dict()}, indent=1))


def _train(cfg: TrainConfig, progress: bool, stop_after_epoch: int | None, deadline: float | None,
           threads: int | None, fit: bool = False) -> Path:
    from tqdm import tqdm

    # torch's threads: one by default, as `train-set` and `grid` run several runs side by side
    torch.set_num_threads(threads or int(os.environ.get("ONERIG_THREADS", "1")))
    ck = resume_checkpoint(Path(cfg.runs) / cfg.run_name())  # loaded once: its precision, then its state
    profile = cfg  # the schedule a budget is fitted from
    if fit and ck is not None:  # a run fitted to an earlier budget resumes on the schedule it was fitted to
        stored = json.loads(ck["config"])
        if stored.get("epochs", cfg.epochs) < cfg.epochs:
            cfg = dataclasses.replace(cfg, **{k: tuple(stored[k]) if k == "ar_milestones" else stored[k] for k in SCHEDULE})
    r = setup(cfg, ck)
    cfg = r.cfg  # in the precision it trains in here
    resume(r, ck)
    del ck
    _write_config(r)
    batches = batches_per_epoch(cfg, r.train_x)
    plotted = saved = time.monotonic()  # when loss.png was last drawn, the checkpoint last written
    last = False  # this call trained the final epoch and wrote its curves (else, resumed at its end, it writes them)
    took: list[float] = []  # seconds of each epoch this call trained (fit_schedule's measure)
    refit = None  # the epoch at which the schedule is fitted again (set by the first fit)
    with tqdm(total=cfg.epochs * batches, initial=r.epoch * batches, disable=not progress, desc=cfg.run_name(),
              unit="batch") as bar:
        while r.epoch < cfg.epochs:
            validate_now = r.epoch + 1 == cfg.epochs or (r.epoch + 1) % VALIDATE_EVERY == 0
            began = time.monotonic()
            r.history.append(train_epoch(r, bar, validate_now))
            r.epoch += 1
            took.append(time.monotonic() - began)
            first = r.epoch == FIT_AFTER < cfg.epochs
            if fit and deadline is not None and (first or r.epoch == refit < cfg.epochs):
                # the epochs after this call's first (which carries the warm-up); at the refit, those since the first fit
                measured = (took[1:] or took) if first else took[-(r.epoch - FIT_AFTER):]
                base = dataclasses.replace(cfg, **{k: getattr(profile, k) for k in SCHEDULE})
                fitted = fit_schedule(base, r.epoch, sum(measured) / len(measured), deadline - time.monotonic())
                if first:
                    refit = max(r.epoch + 1, round(REFIT_AT * fitted.epochs))
                if (fitted.epochs, fitted.lr_step, fitted.ar_milestones) != (cfg.epochs, cfg.lr_step, cfg.ar_milestones):
                    print(f"{cfg.run_name()}: {fitted.epochs} of its {base.epochs} epochs fit in the time left; its "
                          f"schedule is {'fitted' if first else 'refitted'} to them (learning rate x{cfg.lr_gamma} "
                          f"every {fitted.lr_step} steps{'' if fitted.lr_step == cfg.lr_step else f', not {cfg.lr_step}'})",
                          file=sys.stderr)
                    cfg = r.cfg = fitted
                    r.sched.step_size = cfg.lr_step
                    _write_config(r)
                    bar.total = cfg.epochs * batches
            last = r.epoch == cfg.epochs
            stop = ((stop_after_epoch is not None and r.epoch >= stop_after_epoch)
                    or (deadline is not None and time.monotonic() >= deadline and not last))
            if last or stop or time.monotonic() - saved >= CHECKPOINT_SECONDS:
                _save(r.folder, cfg, r.model, r.ema, r.opt, r.sched, r.disc, r.dopt, r.gen, r.epoch, r.history,
                      r.sources)
                saved = time.monotonic()
            plot = last or stop or time.monotonic() - plotted >= PLOT_SECONDS
            _write_curves(r.folder, r.history, plot)
            plotted = time.monotonic() if plot else plotted
            if stop:
                return r.folder
    if not last:
        _write_curves(r.folder, r.history, True)
    write_text_atomic(r.folder / METRICS, json.dumps({
        "run": cfg.run_name(), "commit": source_commit(), "sources": r.sources,
        "final": r.history[-1] if r.history else {}, "parameters": sum(p.numel() for p in r.model.parameters()),
        "trainable": sum(p.numel() for p in r.params)}, indent=1))
    (r.folder / PREVIOUS).unlink(missing_ok=True)  # finished: its last checkpoint is the one that counts
    return r.folder


def source_digests(cfg: TrainConfig) -> dict:
    """Digests of the checkpoints a run starts from ({"ae_from": ..., "warm_from": ...}), so a
    run whose source was retrained since can be told apart from one trained on today's."""
    return {k: checkpoint_digest(getattr(cfg, k)) for k in ("ae_from", "warm_from") if getattr(cfg, k)}


def changed_sources(was: dict, now: dict) -> list[str]:
    """The sources whose checkpoint differs now (`now`: source_digests(cfg)) from the digests
    recorded in `was` when the run started."""
    return [k for k, v in now.items() if was.get(k) != v]


def source_commit() -> str:
    """The git commit of the training code ("" outside a checkout)."""
    import subprocess
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return ""


def _disc_step(model, disc, dopt, w, fakes, gen, n: int = 64, precision: str = "fp32"):
    """One LSGAN step on n random windows: real next poses vs the model's (bf16: the
    discriminator's layers under autocast, its scores and losses in float32) -> its losses
    (0-d tensors on the device)."""
    idx = torch.randperm(len(w), generator=gen)[:n]
    real = model.normalise(w[idx, 1:, model.sl["S"]], "S")
    fake = model.normalise(fakes[idx], "S")

    def score(x):
        with autocast(precision, x.device.type):
            return disc(x).float()
    d_loss = 0.5 * ((score(real) - 1) ** 2).mean() + 0.5 * (score(fake) ** 2).mean()
    dopt.zero_grad(set_to_none=True)
    d_loss.backward()
    dopt.step()
    with torch.no_grad():
        adv = 0.5 * ((score(fake) - 1) ** 2).mean()
    return {"disc": d_loss.detach(), "adv": adv}


@torch.no_grad()
def validate(model: OMG, val_x: torch.Tensor, length: int) -> float:
    """Teacher-forced one-step reconstruction loss on the validation clips (dropout off)."""
    was = model.training
    model.eval()
    recon, _, _ = rollout_window(model, windows(val_x, length), 0.0, None)
    model.train(was)
    return float(recon)


@torch.no_grad()
def validate_ae(model: OMG, val_x: torch.Tensor) -> float:
    """Autoencoder reconstruction error (normalised MSE) of the validation poses."""
    was = model.training
    model.eval()
    pose = val_x.reshape(-1, val_x.shape[-1])[:, model.sl["S"]]
    err = F.mse_loss(model.dec(model.encode(pose)), model.normalise(pose, "S"))
    model.train(was)
    return float(err)


def _save(folder, cfg, model, ema, opt, sched, disc, dopt, gen, epoch, history, sources):
    ck = {"config": json.dumps(cfg.to_dict()), "model_config": json.dumps(model.cfg.to_dict()),
          "model": model.state_dict(), "optim": opt.state_dict(), "sched": sched.state_dict(),
          "gen": gen.get_state(), "torch_rng": torch.get_rng_state(), "epoch": epoch,
          "history": json.dumps(history), "sources": json.dumps(sources)}
    if ema:  # "model" stays the trained weights, so a resume continues them
        ck["ema"], ck["ema_updates"] = ema.module.state_dict(), int(ema.n_averaged)
    if disc:
        ck["disc"], ck["dopt"] = disc.state_dict(), dopt.state_dict()
    if model.mean.is_cuda:
        ck["cuda_rng"] = torch.cuda.get_rng_state()
    save_checkpoint(folder, on_cpu(ck))


def on_cpu(x):
    """x (a checkpoint: dicts, lists and tensors) with every tensor on the CPU, so a checkpoint
    written on a GPU loads anywhere; on the CPU the same objects, nothing copied."""
    if isinstance(x, torch.Tensor):
        return x.cpu()
    if isinstance(x, dict):
        return {k: on_cpu(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(on_cpu(v) for v in x)
    return x


def _write_curves(run: Path, history: list[dict], plot: bool) -> None:
    """loss.csv of the history, and with plot its loss.png."""
    keys = sorted({k for h in history for k in h})
    f = io.StringIO(newline="")
    wr = csv.DictWriter(f, fieldnames=keys)
    wr.writeheader()
    wr.writerows(history)
    write_text_atomic(run / "loss.csv", f.getvalue())
    if not plot:
        return
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for k in ("recon", "val_recon", "adv"):  # val_recon: the epochs that validated
        pts = [(h["epoch"], h[k]) for h in history if h.get(k) is not None]
        if pts:
            ax.plot(*zip(*pts), label=k, marker="o", ms=3)
    ax.set_xlabel("epoch")
    ax.set_yscale("log")
    ax.legend()
    ax.set_title(run.name, fontsize=8)
    fig.tight_layout()
    png = io.BytesIO()
    fig.savefig(png, format="png", dpi=90)
    plt.close(fig)
    write_atomic(run / "loss.png", png.getvalue())
