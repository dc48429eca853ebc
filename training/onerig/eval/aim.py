"""The hands' aim integral: the closed loop's push on a hand that has settled short of its target.

The step graph's aim (OMG.aim, a proportional gain) shows the network each hand's error
enlarged; a network can still settle with a hand a few centimetres to a few decimetres from its
target and stay there (on the robot, a resting hand stuck 0.2-0.3 m off home; docs/hardening.md).
The integral is the controller's other half: once a hand has been stalled (moving slower than
STALL_SPEED) for SETTLE / 2 seconds while off its target (further than MIN_ERROR), the target
the network is given moves on along the hand's error by `gain` of it each frame, up to LIMIT
metres and RATIO times the error now (so it cannot wind up while the network does not answer,
and fades as the hand comes in), and never out of the rig's reach volume (the pushed target is clamped into it and
the push is what is left: no wind-up against the volume's wall, where far targets strand
hands; a target outside the volume, such as a low home, keeps its push unclamped). The stall, the settling and the distance are ramps, not steps, so a hand near any
threshold gets part of the push and the loop stays continuous (the browser's loop and this one
agree). A new target starts the push and the settling from zero, so a hand that pauses as it
sets off is not pushed. Nothing is retrained: `OMGConfig.aim_integral` is the gain (0 off), a
setting of packed files like the aim's. web/core/aim.ts is the same code; every closed loop
steps with it (eval.closed_loop, reactive_loop, stability, the soak, the browser's Rollout).
"""
from __future__ import annotations

import numpy as np
import torch

from onerig.data.features import input_layout, joint_positions
from onerig.data.reaching import clamp_to_reach

STALL_SPEED = 0.1  # m/s: a hand slower than this is stalled (fully below half of it)
MIN_ERROR = 0.05  # m: a hand nearer its target than this gets no push (fully beyond twice it)
LIMIT = 0.3  # m: the push's largest length
RATIO = 2.0  # the push is at most this many times the hand's error now
SETTLE = 0.5  # s: stalled this long, a hand gets the whole push (half of it: none yet)
WITHIN = 1e-6  # m: a target this near the reach volume is in it (a float32 point on its rim)


class AimIntegral:
    """The push of B characters' two hands. Call once per step, before the costs are computed:
    goal [B, 2, 3] the hands' targets as the network is given them, hand [B, 2, 3] the hands of
    the pose it is about to be fed -> the push [B, 2, 3] to add to the goal. reach: the rig's
    reach volume (a manifest rig's "reach", clamp_to_reach) that goal + push stays in; None:
    no volume (the unit tests)."""

    def __init__(self, gain: float, fps: float, reach: dict | None = None):
        self.gain, self.step, self.reach = gain, STALL_SPEED / fps, reach  # step: m a frame
        self.settle_frames = SETTLE * fps
        self.push = self.goal = self.hand = self.settled = None
        self.trace: list | None = None  # set to a list to keep every step's push (the parity fixtures)

    @classmethod
    def of(cls, cfg, reach: dict | None = None) -> "ModelAim | None":
        """The integral a model's loops step with (OMGConfig.aim_integral), None where it is off
        (or the config has no such field: a stand-in model of the tests)."""
        return ModelAim(cfg, reach) if getattr(cfg, "aim_integral", 0) > 0 else None

    def __call__(self, goal: torch.Tensor, hand: torch.Tensor) -> torch.Tensor:
        if self.push is None:
            self.push, self.goal, self.hand = torch.zeros_like(goal), goal.clone(), hand.clone()
            self.settled = torch.zeros(goal.shape[:-1], dtype=goal.dtype)  # [B, 2] frames stalled
        new = (goal != self.goal).any(-1)  # a new target: a new push, settling from zero
        self.push[new], self.settled[new] = 0, 0
        err = goal - hand
        moved = (hand - self.hand).norm(dim=-1)
        stalled = (2 - 2 * moved / self.step).clamp(0, 1)  # 1 below half the stall speed, 0 above it
        self.settled = (self.settled + 2 * stalled - 1).clamp(0, self.settle_frames)  # up while still, down while moving
        settled = (2 * self.settled / self.settle_frames - 1).clamp(0, 1)  # 0 until SETTLE / 2, 1 at SETTLE
        off = ((err.norm(dim=-1) - MIN_ERROR) / MIN_ERROR).clamp(0, 1)  # 0 within MIN_ERROR, 1 beyond twice it
        p = self.push + self.gain * err * (settled * off)[..., None]
        # at most LIMIT and at most RATIO times the error now: no wind-up while the network does
        # not answer, and a push that fades as the hand comes onto its target
        cap = (RATIO * err.norm(dim=-1, keepdim=True)).clamp(max=LIMIT)
        p = p * (cap / p.norm(dim=-1, keepdim=True).clamp_min(1e-12)).clamp(max=1)
        if self.reach is not None:  # the pushed target inside the volume; the push is what is left of it
            g = goal.double().numpy()
            # goals outside (a low home) keep theirs; one on the rim is inside (to float32's rounding)
            within = torch.from_numpy((np.abs(clamp_to_reach(g, self.reach) - g) <= WITHIN).all(-1))
            kept = torch.from_numpy(clamp_to_reach(g + p.double().numpy(), self.reach) - g).to(p.dtype)
            p = torch.where(within[..., None], kept, p)
        self.push = p
        self.goal, self.hand = goal.clone(), hand.clone()
        if self.trace is not None:
            self.trace.append(self.push.clone())
        return self.push


class ModelAim(AimIntegral):
    """AimIntegral on a model's rows: targets(control, pose) -> the control rows [B, 15K] with the
    hands' target positions pushed, from the hands of pose [B, 12J] (the key joints 0 and 1)."""

    def __init__(self, cfg, reach: dict | None = None):
        super().__init__(cfg.aim_integral, cfg.fps, reach)
        self.j, self.hands = cfg.joints, list(cfg.key[:2])
        self.tp = input_layout(cfg.joints)["control"]["target_pos"][0]

    def targets(self, control: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
        tp = self.tp
        goal = control[..., tp:tp + 6].unflatten(-1, (2, 3))
        push = self(goal, joint_positions(pose, self.j)[..., self.hands, :])
        out = control.clone()
        out[..., tp:tp + 6] = (goal + push).flatten(-2).to(control.dtype)
        return out
