"""Training configuration, profiles and the transfer protocol (thesis 4.3-4.4).

Experiments:
  E0  autoencoder pretraining: Enc/Dec reconstruct single poses of the rig's train split (the
      thesis trains the autoencoders first); E1-E4 start their autoencoder from it (--ae-from)
  E1  reference: the rig's full train split, random init
  E2  cold start: the 16 % subset, random init
  E3  warm start from R1's E1 model; core (CostEnc, clustering layer, MoGen) frozen, only the
      new rig's autoencoder trains (for FS the encoder reads the same six joints on every
      rig, so it is transferred and frozen too: only the decoder trains)
  E4  like E3 with everything trainable
Profiles scale epochs and data: `paper` is the thesis (E1 51 epochs, autoregression +0.5 at
epochs 20 and 40; E2-E4 31 epochs, +0.5 at 10 and 20); `cpu` fits the demo set on 2 cores (an
entry "E1:<model>" gives one model's reference run its own budget); `grid` fits the whole
E0-E5 grid (onerig.train.grid) in about 3 hours there; `tiny` is for tests.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from dataclasses import dataclass, field

from onerig.errors import OneRigError

EXPERIMENTS = ("E0", "E1", "E2", "E3", "E4")


@dataclass(frozen=True)
class Budget:
    """One experiment group's training budget in a profile."""
    epochs: int
    ar_milestones: tuple  # epochs at which the autoregression probability rises by 0.5
    max_clips: int | None = None  # cap on the training clips (None: the whole split)
    window_fraction: float = 1.0  # share of each batch's windows that train (1: the thesis)
    lr_step: int = 80  # optimiser steps between x0.9 learning-rate decays (80: the thesis)
    window: int = 13  # frames per training window (13: the thesis)
    ema: float = 0.0  # decay of the weights' exponential moving average that is evaluated (0: none, the thesis)
    skeleton: bool = False  # the pose fed back and scored is the rig's skeleton posed by the decoded rotations
    # training arithmetic (TrainConfig.precision): bf16 where it pays for its compile time
    # (onerig.train.fast), fp32 for short runs and tests
    precision: str = "bf16"
    # weight of the loss on the costs recomputed from the decoded pose (TrainConfig.cost_weight)
    cost_weight: float = 0.0
    holds: bool = False  # trains on the rig's long-hold dataset (TrainConfig.holds)


PROFILES = {
    # experiment group (or "<group>:<model>" / "<experiment>:<model>" for one model's runs) ->
    # budget; the measurements behind each choice are in docs/training.md ("Training")
    "paper": {"E0": Budget(200, ()), "E1": Budget(51, (20, 40)), "E2": Budget(31, (10, 20), precision="fp32")},
    # cpu: fits the demo set in 90 minutes on 2 cores. Window fractions below 1 spend the same
    # compute on more optimiser steps; autoregression starts early (epochs 1 and 2)
    "cpu": {"E0": Budget(40, ()), "E1": Budget(40, (1, 2), window_fraction=0.25),
            # E2-E4: 200 steps, too few to pay for compiling the bf16 step (docs/training.md)
            "E2": Budget(40, (1, 2), window_fraction=0.5, precision="fp32"),
            # the core every demo rig runs on: four times the others' compute, a slower
            # learning-rate decay, and the moving average of its weights is what ships
            "E1:fe-moe": Budget(160, (1, 2), window_fraction=0.25, lr_step=160, ema=0.999),
            # the default view's transfer: five times the E3 steps on the bf16 path, and the
            # loss on the fed-back costs (docs/training.md, "Reaching with the hand you see")
            "E3:fe-moe": Budget(200, (1, 2), window_fraction=0.5, cost_weight=1.0),
            # the default view's R2-R5: E4 with E3's recipe (the core tuned too, from R1's), on
            # the long-hold data (docs/hardening.md: its hands come home after the page's holds)
            "E4:fe-moe": Budget(200, (1, 2), window_fraction=0.5, cost_weight=1.0, holds=True),
            # the LSTM keeps every window (fewer cost it contact accuracy)
            "E1:fe-lstm": Budget(20, (1, 2))},
    # grid: the whole E0-E5 grid (onerig.train.grid, 218 runs) in about 3 hours on 2 cores, no
    # GPU; MoE and LSTM get the same budgets (RQ1 compares them at equal epochs and data, as the
    # thesis does), small window fractions buy optimiser steps. Sizing: docs/training.md ("The
    # experiment grid")
    "grid": {"E0": Budget(10, (), precision="fp32"), "E1": Budget(12, (1, 2), window_fraction=0.125, precision="fp32"),
             "E2": Budget(10, (1, 2), window_fraction=0.25, precision="fp32")},
    "tiny": {"E0": Budget(2, (), 4, precision="fp32"), "E1": Budget(2, (1,), 4, precision="fp32"),
             "E2": Budget(2, (1,), 4, precision="fp32")},
}
# learning rate per profile: the thesis's 1e-4, or 1e-3 where the step budget is small
# (docs/training.md)
PROFILE_LR = {"paper": 1e-4, "cpu": 1e-3, "grid": 1e-3, "tiny": 1e-3}
# test clips a run of the profile is evaluated on (eval.results.run_metrics; absent: all of
# them): the grid's 208 evaluations would cost as much as its training otherwise
PROFILE_EVAL_CLIPS = {"grid": 48}


DEVICES = ("cpu", "cuda")


@dataclass
class TrainConfig:
    model: str = "fe-moe"
    rig: str = "R1"
    experiment: str = "E1"
    profile: str = "cpu"
    data: str = "data"
    runs: str = "runs"
    warm_from: str | None = None  # E3/E4: run folder of the source (R1 E1) model
    ae_from: str | None = None  # E1-E4: run folder of this rig's E0 autoencoder
    subset: bool = False  # E0: train on the 16 % subset (the data a cold or warm start on the rig has)
    ae_batch: int = 4096  # E0: poses per batch
    epochs: int = 0  # 0: from the profile
    ar_milestones: tuple = ()
    max_clips: int | None = None
    batch_clips: int = 32
    window: int | None = None  # frames per training window; None: the profile's (13: the thesis)
    # share of each batch's windows that train (drawn at random per batch); 1 = the
    # thesis, every window of the 32 clips. Below 1 buys optimiser steps for the same compute.
    # None: the profile's
    window_fraction: float | None = None
    lr: float | None = None  # None: the profile's
    weight_decay: float = 0.01
    betas: tuple = (0.9, 0.999)
    lr_step: int | None = None  # None: the profile's
    lr_gamma: float = 0.9
    # decay of an exponential moving average of the weights, updated after every optimiser step;
    # the average is what validates, evaluates, warm-starts and ships, the raw weights only train
    # on. 0: none (the thesis). None: the profile's
    ema: float | None = None
    # the pose a step returns (fed back, scored, drawn) is the rig's skeleton posed by the decoded
    # rotations (OMG.skeleton_pose): exact bone lengths, and the page draws what is measured.
    # False: the decoded positions themselves (the thesis). None: the profile's
    skeleton: bool | None = None
    seed: int = 2021
    discriminator: bool = True
    phase_blend: float = 0.9
    ae_weight: float = 1.0  # autoencoder reconstruction of each input pose (the thesis's E0, folded in)
    # weight of the costs recomputed from the decoded pose against the data's (0 = the thesis's
    # loss); see loop.rollout_window
    cost_weight: float | None = None  # None: the profile's
    # E3/E4: latent alignment with the source rig (0 = the thesis's protocol). The IK data is
    # paired: clip c of every rig reaches for the same (scaled) targets on the same schedule, so
    # the new rig's encoder is pulled to where the source encoder puts the source rig's pose of
    # the same clip frame, and the new decoder learns to decode those source latents
    align_weight: float = 0.0
    # train on the rig's long-hold dataset, <data>/holds/<rig>.npz (data.dataset.HOLDS_FOLDER):
    # the same clips with every reached target held 5-90 frames instead of the thesis's 5, so
    # the long holds of the page and the returns after them are in the training data. Validation
    # is on its clips too; evaluation stays on the thesis's. None: the profile's (a run written
    # before the field existed trained on the thesis's data)
    holds: bool | None = None
    model_overrides: dict = field(default_factory=dict)
    # arithmetic of the training step: "bf16" (onerig.train.fast: bf16 matmuls on float32
    # master weights, compiled) or "fp32" (the float32 step). It says how a run computes, not
    # what it trains: a finished run counts whatever its precision, and an interrupted run
    # resumes in the precision it started with (loop.run_precision). bf16 falls back to fp32
    # on a CPU without bf16 support. Validation, evaluation and export are float32 either way.
    # None: the profile's
    precision: str | None = None
    # where the step runs: "cpu" or "cuda" (torch's first CUDA device; the run fails at its
    # start where torch sees none). Like precision, how a run computes, not what it trains: its
    # checkpoints are saved on the CPU, so a run trained on a GPU evaluates, exports and resumes
    # anywhere (bit for bit only on the device it started on)
    device: str = "cpu"

    def resolved(self) -> "TrainConfig":
        """Fill epochs/milestones/max_clips from the profile where not set."""
        if self.experiment not in EXPERIMENTS:
            raise OneRigError(f"unknown experiment {self.experiment!r}; known: {', '.join(EXPERIMENTS)}")
        if self.device not in DEVICES:
            raise OneRigError(f"unknown device {self.device!r}; known: {', '.join(DEVICES)}")
        if self.profile not in PROFILES:
            raise OneRigError(f"unknown profile {self.profile!r}; known: {', '.join(PROFILES)}")
        group = self.experiment if self.experiment in ("E0", "E1") else "E2"
        prof = PROFILES[self.profile]
        b = prof.get(f"{self.experiment}:{self.model}") or prof.get(f"{group}:{self.model}", prof[group])
        lr = self.lr if self.lr is not None else PROFILE_LR[self.profile]
        wf = self.window_fraction if self.window_fraction is not None else b.window_fraction
        return dataclasses.replace(self, epochs=self.epochs or b.epochs, lr=lr, window_fraction=wf,
                                   lr_step=self.lr_step or b.lr_step, window=self.window or b.window,
                                   ema=self.ema if self.ema is not None else b.ema,
                                   skeleton=self.skeleton if self.skeleton is not None else b.skeleton,
                                   precision=self.precision or b.precision,
                                   cost_weight=self.cost_weight if self.cost_weight is not None else b.cost_weight,
                                   holds=self.holds if self.holds is not None else b.holds,
                                   ar_milestones=tuple(self.ar_milestones or b.ar_milestones),
                                   max_clips=self.max_clips if self.max_clips is not None else b.max_clips)

    @property
    def dataset_folder(self) -> str:
        """The folder of the dataset the run trains and validates on."""
        from onerig.data.dataset import HOLDS_FOLDER
        return str(Path(self.data) / HOLDS_FOLDER) if self.holds else self.data

    @property
    def clips(self) -> str:
        return "train" if self.experiment in ("E0", "E1") and not self.subset else "subset16"

    @property
    def freeze_core(self) -> bool:
        return self.experiment == "E3"

    @property
    def warm(self) -> bool:
        return self.experiment in ("E3", "E4")

    @property
    def aligned(self) -> bool:
        return self.warm and self.align_weight > 0

    def run_name(self) -> str:
        sub = "-sub16" if self.subset and self.experiment in ("E0", "E1") else ""
        sub += "-align" if self.aligned else ""
        return f"{self.rig}-{self.model}-{self.experiment}{sub}-{self.profile}-s{self.seed}"

    def ar_probability(self, epoch: int) -> float:
        return min(1.0, 0.5 * sum(epoch >= m for m in self.ar_milestones))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)
