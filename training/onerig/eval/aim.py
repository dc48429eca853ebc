"""The hands' aim integral: the closed loop's push on a hand that has stalled short of its target.

The step graph's aim (OMG.aim, a proportional gain) shows the network each hand's error
enlarged; a network can still settle with a hand a few centimetres to a few decimetres from its
target and stay there (on the robot, a resting hand stuck 0.2-0.3 m off home; docs/hardening.md).
The integral is the controller's other half: while a hand is stalled (it moved less than
STALL_SPEED) and off its target (further than MIN_ERROR), the target the network is given moves
on along the hand's error by `gain` of it each frame, up to LIMIT metres in all; both
conditions are ramps, not steps, so a hand near either threshold gets part of the push and the
loop stays continuous (the browser's float32 loop and this one agree). A new target starts the
push from zero. Nothing is retrained: `OMGConfig.aim_integral` is the gain (0 off), a setting of
packed files like the aim's. web/core/aim.ts is the same code; every closed loop steps with it
(eval.closed_loop, reactive_loop, stability, the soak, the browser's Rollout).
"""
from __future__ import annotations

import torch

from onerig.data.features import input_layout, joint_positions

STALL_SPEED = 0.1  # m/s: a hand slower than this is stalled (fully below half of it)
MIN_ERROR = 0.05  # m: a hand nearer its target than this gets no push (fully beyond twice it)
LIMIT = 0.3  # m: the push's largest length


class AimIntegral:
    """The push of B characters' two hands. Call once per step, before the costs are computed:
    goal [B, 2, 3] the hands' targets as the network is given them, hand [B, 2, 3] the hands of
    the pose it is about to be fed -> the push [B, 2, 3] to add to the goal."""

    def __init__(self, gain: float, fps: float):
        self.gain, self.step = gain, STALL_SPEED / fps  # m a frame
        self.push = self.goal = self.hand = None
        self.trace: list | None = None  # set to a list to keep every step's push (the parity fixtures)

    @classmethod
    def of(cls, cfg) -> "ModelAim | None":
        """The integral a model's loops step with (OMGConfig.aim_integral), None where it is off
        (or the config has no such field: a stand-in model of the tests)."""
        return ModelAim(cfg) if getattr(cfg, "aim_integral", 0) > 0 else None

    def __call__(self, goal: torch.Tensor, hand: torch.Tensor) -> torch.Tensor:
        if self.push is None:
            self.push, self.goal, self.hand = torch.zeros_like(goal), goal.clone(), hand.clone()
        self.push[(goal != self.goal).any(-1)] = 0  # a new target: a new push
        err = goal - hand
        moved = (hand - self.hand).norm(dim=-1)
        stalled = (2 - 2 * moved / self.step).clamp(0, 1)  # 1 below half the stall speed, 0 above it
        off = ((err.norm(dim=-1) - MIN_ERROR) / MIN_ERROR).clamp(0, 1)  # 0 within MIN_ERROR, 1 beyond twice it
        p = self.push + self.gain * err * (stalled * off)[..., None]
        self.push = p * (LIMIT / p.norm(dim=-1, keepdim=True).clamp_min(1e-12)).clamp(max=1)
        self.goal, self.hand = goal.clone(), hand.clone()
        if self.trace is not None:
            self.trace.append(self.push.clone())
        return self.push


class ModelAim(AimIntegral):
    """AimIntegral on a model's rows: targets(control, pose) -> the control rows [B, 15K] with the
    hands' target positions pushed, from the hands of pose [B, 12J] (the key joints 0 and 1)."""

    def __init__(self, cfg):
        super().__init__(cfg.aim_integral, cfg.fps)
        self.j, self.hands = cfg.joints, list(cfg.key[:2])
        self.tp = input_layout(cfg.joints)["control"]["target_pos"][0]

    def targets(self, control: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
        tp = self.tp
        goal = control[..., tp:tp + 6].unflatten(-1, (2, 3))
        push = self(goal, joint_positions(pose, self.j)[..., self.hands, :])
        out = control.clone()
        out[..., tp:tp + 6] = (goal + push).flatten(-2).to(control.dtype)
        return out
